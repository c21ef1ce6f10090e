"""`hcrl table3`: the 3D block world's experts on Table 3's three columns, beside the paper's rows
(docs/design.md §8). Rows for learned agents join it once they exist."""
from __future__ import annotations

import json

from hcrl_ros.training import paper_results
from hcrl_ros.world3d.experts import evaluate

# Table 3's columns as the 3D world's splits.
COLUMN_SPLITS: dict[str, str] = dict(zip(paper_results.TABLE3_COLUMNS, ("train", "test1", "test2")))
COLUMN_TITLES = {"train_4": "Train (4 seen)", "seen_20": "Test #1 (20 seen)", "unseen_20": "Test #2 (20 unseen)"}
EXPERT_ROWS = {"Shortest-Path": "shortest_path", "Near-Optimal": "near_optimal"}


def main(args) -> int:
    if args.episodes < 1:
        print(f"hcrl table3: --episodes must be >= 1, got {args.episodes}")
        return 2
    rows = {name: {column: evaluate(agent, split, args.episodes, seed=args.seed)
                   for column, split in COLUMN_SPLITS.items()}
            for name, agent in EXPERT_ROWS.items()}
    if args.json:
        print(json.dumps({"table3": {"ours": rows, "paper": {
            name: {c: cell.as_dict() for c, cell in cells.items()} for name, cells in paper_results.TABLE3.items()}}}))
        return 0
    width = 22
    print(f"Table 3 (3D block world): reward (success) over {args.episodes} episodes a cell, seed {args.seed}")
    print(f"{'':<24}" + "".join(f"{COLUMN_TITLES[c]:>{width}}" for c in paper_results.TABLE3_COLUMNS))
    for name, cells in paper_results.TABLE3.items():
        print(f"{'paper: ' + name:<24}" + "".join(f"{str(cells[c]):>{width}}" for c in paper_results.TABLE3_COLUMNS))
    for name, cells in rows.items():
        print(f"{'ours: ' + name:<24}" + "".join(
            f"{cells[c]['reward']:.2f} ({100 * cells[c]['success']:.1f}%)".rjust(width)
            for c in paper_results.TABLE3_COLUMNS))
    return 0
