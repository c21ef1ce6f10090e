"""Instructions of the 3D world and its Table 3 splits (docs/design.md §8).

An instruction is (verb, colour): `Visit X`, `Pick up X`, `Transform X`, with no `all` (paper §6.5). 3 verbs
x 6 target colours = 18 instructions; 12 seen, 6 unseen, chosen as a Latin square so that every unseen
pair's verb is seen with 4 other colours and its colour with the 2 other verbs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..world.objects import NUM_VERBS, VERBS
from ..world.tasks import split_instruction, split_instruction_list
from .blocks import COLOUR_ID, COLOURS, TARGET_COLOURS

VERB_TEXT: tuple[str, ...] = ("Visit", "Pick up", "Transform")
MAX_INSTRUCTIONS = 20


@dataclass(frozen=True, order=True)
class Instruction3D:
    verb: int
    colour: int

    def __post_init__(self):
        if not 0 <= self.verb < NUM_VERBS:
            raise ValueError(f"verb id {self.verb} out of range 0..{NUM_VERBS - 1}")
        if self.colour not in TARGET_COLOURS:
            raise ValueError(f"colour id {self.colour} is no instruction target (targets: "
                             f"{', '.join(COLOURS[c] for c in TARGET_COLOURS)})")

    @property
    def text(self) -> str:
        return f"{VERB_TEXT[self.verb]} {COLOURS[self.colour]}"

    # The InstructionList message's names for the two ids (its `kinds` and `objects`), as the 2D Instruction's:
    # a 3D kind is its verb (the 2D kinds of the same verbs), a 3D object its colour.
    @property
    def kind(self) -> int:
        return self.verb

    @property
    def obj(self) -> int:
        return self.colour

    def __str__(self) -> str:
        return self.text


def parse_instruction(text: str) -> Instruction3D:
    """'Pick up red' -> Instruction3D(pick_up, red). Case and extra spaces are ignored."""
    verb, colour = split_instruction(text, VERB_TEXT, "colour", [COLOURS[c] for c in TARGET_COLOURS])
    return Instruction3D(verb, COLOUR_ID[colour])


def parse_instruction_list(text: str) -> list[Instruction3D]:
    """Instructions separated by ';' or newlines, e.g. 'Visit red; Transform blue'."""
    return [parse_instruction(p) for p in split_instruction_list(text)]


ALL_INSTRUCTIONS: tuple[Instruction3D, ...] = tuple(
    Instruction3D(v, c) for v in range(NUM_VERBS) for c in TARGET_COLOURS)
# Unseen: each verb with two colours, each colour with one verb (Latin square over verbs x colours).
UNSEEN_INSTRUCTIONS: tuple[Instruction3D, ...] = tuple(sorted(
    Instruction3D(VERBS.index(v), COLOUR_ID[c]) for v, c in (
        ("visit", "red"), ("visit", "blue"), ("pick_up", "yellow"), ("pick_up", "brown"),
        ("transform", "purple"), ("transform", "black"))))
SEEN_INSTRUCTIONS: tuple[Instruction3D, ...] = tuple(i for i in ALL_INSTRUCTIONS if i not in set(UNSEEN_INSTRUCTIONS))


@dataclass(frozen=True)
class Split3D:
    name: str
    instructions: tuple[Instruction3D, ...]
    max_instructions: int  # Table 3's "num of instructions"
    max_steps: int

    @property
    def table(self) -> np.ndarray:
        """[T, 2] int64 (verb, colour) of the split's instructions."""
        return np.array([(i.verb, i.colour) for i in self.instructions], dtype=np.int64)


# Step limits: Table 8's, since the experts here take about as many steps as the 2D experts do in the paper
# (docs/design.md §8).
SPLITS: dict[str, Split3D] = {s.name: s for s in (
    Split3D("train", SEEN_INSTRUCTIONS, 4, 60),
    Split3D("test1", SEEN_INSTRUCTIONS, 20, 250),
    Split3D("test2", UNSEEN_INSTRUCTIONS, 20, 250),
)}


def get_split(name: str) -> Split3D:
    try:
        return SPLITS[name]
    except KeyError:
        raise ValueError(f"unknown 3D split {name!r} (known: {', '.join(SPLITS)})") from None
