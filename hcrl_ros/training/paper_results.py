"""The paper's published results as data (Oh et al., Tables 1-5), copied digit for digit.

- Table 1: the subtask controller without / with analogy-making (train and unseen subtasks).
- Table 2: the meta controller, every row, Forgiving and Original worlds, Train and Test #1-#4.
- Table 3: the 3D (Minecraft) environment (`hcrl table3` prints it beside the 3D block world's experts).
- Table 4: injecting prior knowledge through analogy-making ('Interact with X' subtasks).
- Table 5: hard vs. soft architecture (Original world).

Rewards are as printed; success and accuracy are kept in percent as printed (`Cell.success` gives the
fraction). A cell the paper leaves blank (the experts' Test #2 / #4) is None. `bold` records the paper's bold
type (best in column). Splits use the project's names (train, validation, test1..test4, see tasks.py); the
paper reports no Validation column, so lookups for it return None.

Table 2's Original world lists 'Hierarchical-TA-Analogy' twice: the first row is the soft architecture
(-1.38 / 92.6% on Train), the second, bold, the hard one; here they are the rows
'Hierarchical-TA-Analogy (soft)' and 'Hierarchical-TA-Analogy (hard)'. The plain name looks up the hard row
in the Original world and the (only) row of the Forgiving world. Note the paper's Table 5 'Soft' row
(-1.27 / 95.1% on Train) does not equal Table 2's first row; its 'Hard' row equals Table 2's hard row.
"""
from __future__ import annotations

from dataclasses import dataclass

SPLIT_COLUMNS: tuple[str, ...] = ("train", "test1", "test2", "test3", "test4")
COLUMN_TITLES: dict[str, str] = {
    "train": "Train", "test1": "Test #1", "test2": "Test #2", "test3": "Test #3", "test4": "Test #4",
}
WORLDS: tuple[str, ...] = ("forgiving", "original")


@dataclass(frozen=True)
class Cell:
    """One Table 2 / 5 entry: 'reward (success%)'."""
    reward: float
    success_pct: float
    bold: bool = False

    @property
    def success(self) -> float:
        return self.success_pct / 100.0

    def as_dict(self) -> dict:
        return {"reward": self.reward, "success": self.success, "success_pct": self.success_pct, "bold": self.bold}

    def __str__(self) -> str:
        return f"{self.reward:.2f} ({self.success_pct:.1f}%)"


@dataclass(frozen=True)
class SubtaskCell:
    """One Table 1 / 4 group: reward, success and termination-prediction accuracy."""
    reward: float
    success_pct: float
    accuracy_pct: float
    bold: tuple[bool, bool, bool] = (False, False, False)  # reward, success, accuracy

    @property
    def success(self) -> float:
        return self.success_pct / 100.0

    @property
    def accuracy(self) -> float:
        return self.accuracy_pct / 100.0

    def as_dict(self) -> dict:
        return {"reward": self.reward, "success": self.success, "success_pct": self.success_pct,
                "accuracy": self.accuracy, "accuracy_pct": self.accuracy_pct}


def _c(reward, success_pct, bold=False) -> Cell:
    return Cell(reward, success_pct, bold)


def _row(*cells) -> dict[str, Cell | None]:
    assert len(cells) == len(SPLIT_COLUMNS)
    return dict(zip(SPLIT_COLUMNS, cells))


_B = True  # bold
_S = (True, True, True)

# ---------------------------------------------------------------- Table 1 (subtask controller)
# agent -> {"train": ..., "unseen": ...}
TABLE1: dict[str, dict[str, SubtaskCell]] = {
    "w/o Analogy": {"train": SubtaskCell(0.56, 99.9, 100.0, _S),
                    "unseen": SubtaskCell(-1.88, 60.8, 49.6)},
    "w/ Analogy": {"train": SubtaskCell(0.56, 99.9, 100.0, _S),
                   "unseen": SubtaskCell(0.55, 99.8, 99.6, _S)},
}

# ---------------------------------------------------------------- Table 2 (meta controller)
# world -> row -> split -> Cell | None
TABLE2: dict[str, dict[str, dict[str, Cell | None]]] = {
    "forgiving": {
        "Shortest Path": _row(_c(-1.56, 99.6), _c(-11.94, 99.1), None, _c(-9.62, 99.1), None),
        "Near-Optimal": _row(_c(-0.96, 99.6), _c(-9.99, 99.1), None, _c(-8.19, 99.1), None),
        "Flat": _row(_c(-1.64, 85.8), _c(-14.53, 65.9), _c(-17.25, 23.7), _c(-12.38, 60.4), _c(-14.18, 16.7)),
        "Hierarchical-TA-Analogy": _row(_c(-1.05, 92.4, _B), _c(-11.06, 86.2, _B), _c(-13.69, 51.2, _B),
                                        _c(-8.54, 91.9, _B), _c(-9.91, 75.2, _B)),
    },
    "original": {
        "Shortest Path": _row(_c(-1.62, 99.7), _c(-11.94, 99.4), None, _c(-8.72, 99.6), None),
        "Near-Optimal": _row(_c(-1.34, 99.5), _c(-10.30, 99.3), None, _c(-7.62, 99.4), None),
        "Flat": _row(_c(-2.38, 76.0), _c(-18.83, 0.1), _c(-18.92, 0.0), _c(-15.09, 0.0), _c(-15.17, 0.0)),
        "Hierarchical": _row(_c(-2.04, 72.8), _c(-16.85, 16.6), _c(-17.66, 6.9), _c(-10.99, 49.4),
                             _c(-11.40, 47.4)),
        "Hierarchical-Analogy": _row(_c(-1.74, 81.0), _c(-15.89, 28.0), _c(-17.23, 11.3), _c(-10.11, 61.8),
                                     _c(-10.66, 57.7)),
        "Hierarchical-TA-Analogy (soft)": _row(_c(-1.38, 92.6), _c(-12.96, 62.9), _c(-17.19, 13.0),
                                               _c(-9.11, 74.4), _c(-10.37, 61.2)),
        "Hierarchical-TA-Analogy (hard)": _row(_c(-1.26, 95.5, _B), _c(-11.30, 81.3, _B), _c(-14.75, 40.3, _B),
                                               _c(-8.24, 85.5, _B), _c(-9.51, 73.9, _B)),
    },
}
TABLE2_NUM_INSTRUCTIONS: dict[str, int] = {"train": 4, "test1": 20, "test2": 20, "test3": 20, "test4": 20}

# ---------------------------------------------------------------- Table 3 (3D environment)
# columns: number of instructions 4 (train), 20 (seen), 20 (unseen) as printed: "4 20 20"
TABLE3_COLUMNS: tuple[str, ...] = ("train_4", "seen_20", "unseen_20")
TABLE3: dict[str, dict[str, Cell]] = {
    "Flat": dict(zip(TABLE3_COLUMNS, (_c(-1.87, 92.2), _c(-22.35, 68.7), _c(-39.24, 0.0)))),
    "Ours": dict(zip(TABLE3_COLUMNS, (_c(-1.41, 95.0, _B), _c(-15.60, 92.2, _B), _c(-17.80, 84.3, _B)))),
}

# ---------------------------------------------------------------- Table 4 (prior knowledge via analogy)
TABLE4: dict[str, dict[str, SubtaskCell]] = {
    "w/o Analogy": {"train": SubtaskCell(0.55, 99.9, 99.9, _S),
                    "unseen": SubtaskCell(-3.23, 42.1, 44.1)},
    "w/ Analogy": {"train": SubtaskCell(0.55, 99.9, 99.9, _S),
                   "unseen": SubtaskCell(0.55, 99.8, 99.6, _S)},
}

# ---------------------------------------------------------------- Table 5 (hard vs. soft, Original world)
TABLE5: dict[str, dict[str, Cell]] = {
    "Soft": _row(_c(-1.27, 95.1, _B), _c(-11.80, 74.8, _B), _c(-16.24, 22.0), _c(-7.93, 88.9, _B),
                 _c(-9.53, 72.6, _B)),
    "Hard": _row(_c(-1.26, 95.5, _B), _c(-11.30, 81.3, _B), _c(-14.75, 40.3, _B), _c(-8.24, 85.5, _B),
                 _c(-9.51, 73.9, _B)),
}

# ---------------------------------------------------------------- lookups
# Agent names used on the command line -> Table 2 row names. Learned agents add theirs with
# `evaluation.register_agent(..., paper_row=...)` or by extending this table.
AGENT_ROWS: dict[str, str] = {
    "shortest-path": "Shortest Path",
    "near-optimal": "Near-Optimal",
    "flat": "Flat",
    "hierarchical": "Hierarchical-TA-Analogy",
    "hierarchical-soft": "Hierarchical-TA-Analogy (soft)",
    "hierarchical-hard": "Hierarchical-TA-Analogy (hard)",
}
_ALIASES: dict[tuple[str, str], str] = {
    ("original", "Hierarchical-TA-Analogy"): "Hierarchical-TA-Analogy (hard)",
    ("forgiving", "Hierarchical-TA-Analogy (soft)"): "Hierarchical-TA-Analogy",
}


def table2_row_name(agent_or_row: str) -> str:
    """'near-optimal' -> 'Near-Optimal'; a Table 2 row name is returned as is."""
    return AGENT_ROWS.get(agent_or_row, agent_or_row)


def table2(agent_or_row: str, world: str, split: str) -> Cell | None:
    """The Table 2 cell for an agent (CLI name or row name), world ('original' / 'forgiving') and split.

    None where the paper has no figure: a blank cell, the validation split, a row the world lacks, or an
    agent the paper does not report (e.g. 'random').
    """
    if world not in TABLE2:
        raise ValueError(f"unknown world {world!r} (known: {', '.join(WORLDS)})")
    row = table2_row_name(agent_or_row)
    row = _ALIASES.get((world, row), row)
    return TABLE2[world].get(row, {}).get(split)


def table2_gap(agent_or_row: str, world: str, split: str) -> float | None:
    """The paper's reward of a Table 2 row minus its Near-Optimal expert's in the same world and split
    (negative: the agent trails the expert); None where either figure is blank."""
    agent, expert = table2(agent_or_row, world, split), table2("near-optimal", world, split)
    return None if agent is None or expert is None else round(agent.reward - expert.reward, 2)


def table2_rows(world: str) -> tuple[str, ...]:
    return tuple(TABLE2[world])


def table5(architecture: str, split: str) -> Cell | None:
    """architecture: 'soft' or 'hard' (any case)."""
    return TABLE5.get(architecture.capitalize(), {}).get(split)


__all__ = ["AGENT_ROWS", "COLUMN_TITLES", "Cell", "SPLIT_COLUMNS", "SubtaskCell", "TABLE1", "TABLE2", "TABLE3",
           "TABLE4", "TABLE5", "TABLE2_NUM_INSTRUCTIONS", "WORLDS", "table2", "table2_gap", "table2_row_name",
           "table2_rows", "table5"]
