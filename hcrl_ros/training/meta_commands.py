"""`hcrl train-meta`, `hcrl train-flat`, `hcrl table2`, `hcrl figure4`."""
from __future__ import annotations

import json
from pathlib import Path

from hcrl_ros.options import from_args
from hcrl_ros.training import paper_results
from hcrl_ros.training.evaluation import evaluate, format_table
from hcrl_ros.training.run_options import FlatRunOptions, MetaRunOptions

SPLITS = ("train", "test1", "test2", "test3", "test4")


def train(args) -> int:
    from hcrl_ros.training.meta import MetaTrainingConfig, train_meta
    options = from_args(MetaRunOptions, args)
    best = train_meta(MetaTrainingConfig(), options)
    print(f"best checkpoint (by greedy success on the {options.select_split} split): {best}")
    return 0


def train_flat(args) -> int:
    from hcrl_ros.training.flat import train_flat as run
    from hcrl_ros.training.meta import MetaTrainingConfig
    print(f"best checkpoint (by success on 4-instruction train lists): "
          f"{run(MetaTrainingConfig(), from_args(FlatRunOptions, args))}")
    return 0


def _agent_of(path: str) -> str:
    """'flat' or 'hierarchical', from the checkpoint's kind."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.agents.flat_controller import FlatController
    return "flat" if load_checkpoint(path, None).kind == FlatController.checkpoint_kind else "hierarchical"


def _parse_named(items):
    out = {}
    for item in items or ():
        name, sep, path = item.partition("=")
        if not sep:
            raise SystemExit(f"--checkpoint expects NAME=PATH, got {item!r}")
        out[name] = path
    return out


def table2(args) -> int:
    results = []
    worlds = ("original", "forgiving") if args.world == "both" else (args.world,)
    agents = [(name, None) for name in ("shortest-path", "near-optimal")] + list(_parse_named(args.checkpoint).items())
    for world in worlds:
        for name, path in agents:
            for split in SPLITS:
                agent = _agent_of(path) if path else name
                res = evaluate(agent, split=split, episodes=args.episodes, seed=args.seed,
                               forgiving=world == "forgiving", checkpoint=path, agent_name=name,
                               progress=not args.no_progress)
                if path:  # NAME is the Table 2 row, e.g. "Hierarchical-TA-Analogy (hard)" or "Flat"
                    res.paper = paper_results.table2(name, world, split)
                    res.paper_row = name
                results.append(res)
    if args.json:
        print(json.dumps({"table2": [r.as_dict() for r in results]}))
    else:
        print(format_table(results))
    return 0


def figure4(args) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lengths = list(range(1, 21))
    curves = {}
    for split, label in (("test1", "seen"), ("test2", "unseen")):
        res = evaluate("hierarchical", split=split, episodes=args.episodes, seed=args.seed,
                       num_instructions=lengths, checkpoint=args.checkpoint, progress=not args.no_progress)
        curves[label] = res.by_num_instructions()
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    keys = (("reward", "Reward"), ("success", "Success rate"), ("steps", "#Steps"),
            ("instructions_completed", "#Instructions completed"))
    for ax, (key, title) in zip(axes, keys):
        for label, style in (("seen", "-"), ("unseen", "--")):
            xs = sorted(curves[label])
            ax.plot(xs, [curves[label][x][key] for x in xs], style, marker="o", ms=3, label=label)
        ax.set_title(title)
        ax.set_xlabel("#Instructions")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"Performance per number of instructions ({Path(args.checkpoint).name})")
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    (out.with_suffix(".json")).write_text(json.dumps(
        {label: {str(k): v for k, v in c.items()} for label, c in curves.items()}, indent=1, default=float))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
