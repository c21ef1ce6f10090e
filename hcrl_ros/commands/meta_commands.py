"""`hcrl train-meta`, `hcrl train-flat`, `hcrl table2`, `hcrl figure4`."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from hcrl_ros.options import from_args
from hcrl_ros.training import paper_results
from hcrl_ros.training.evaluation import evaluate, format_table, learned_agent_options
from hcrl_ros.training.run_options import FlatRunOptions, MetaRunOptions

SPLITS = ("train", "test1", "test2", "test3", "test4")


def train(args) -> int:
    from hcrl_ros.training.meta import MetaTrainingConfig, train_meta
    options = from_args(MetaRunOptions, args)
    best = train_meta(MetaTrainingConfig(), options)
    by = "greedy success" if options.select_metric == "success" else "reward"
    print(f"best checkpoint (by {by} on the {options.select_split} split): {best}")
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


def near_optimal_gaps(results) -> list[tuple[float, float | None] | None]:
    """Per result of `hcrl table2`: (its reward minus the Near-Optimal expert's of the same world and split,
    the paper's gap for its row), or None for the experts' own rows."""
    expert = {(r.world, r.split): r.reward for r in results if r.agent == "near-optimal"}
    return [None if r.paper_row is None or r.agent in ("near-optimal", "shortest-path") else
            (r.reward - expert[r.world, r.split], paper_results.table2_gap(r.paper_row, r.world, r.split))
            for r in results]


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
                               progress=not args.no_progress, agent_options=learned_agent_options(agent, args))
                if path:  # NAME is the Table 2 row, e.g. "Hierarchical-TA-Analogy (hard)" or "Flat"
                    res.paper = paper_results.table2(name, world, split)
                    res.paper_row = name
                results.append(res)
    gaps = near_optimal_gaps(results)
    if args.json:
        rows = [dict(r.as_dict(), gap_to_near_optimal=None if g is None else {"ours": g[0], "paper": g[1]})
                for r, g in zip(results, gaps)]
        print(json.dumps({"table2": rows}))
    else:
        print(format_table(results, gaps))
    return 0


FIGURE4_KEYS = (("reward", "Reward"), ("success", "Success rate"), ("steps", "#Steps"),
                ("instructions_completed", "#Instructions completed"))


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95% for z = 1.96): unlike the normal one it stays inside
    0..1 and does not shrink to nothing at 0% or 100%."""
    if n < 1:
        raise ValueError("no episodes")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_band(values, z: float = 1.96) -> tuple[float, float, float]:
    """(mean, low, high): the mean ± z standard errors (one value: no band)."""
    x = np.asarray(values, dtype=float)
    m = float(x.mean())
    half = z * float(x.std(ddof=1)) / math.sqrt(len(x)) if len(x) > 1 else 0.0
    return m, m - half, m + half


def figure4_point(res) -> dict[str, float]:
    """One length's figures with their 95% band (`KEY_low`, `KEY_high`): Wilson for success, ±1.96 standard
    errors for the means."""
    out: dict[str, float] = {"episodes": res.episodes, "max_steps": res.max_steps}
    low, high = wilson_interval(int(res.successes.sum()), res.episodes)
    out.update(success=res.success, success_low=low, success_high=high)
    for key, values in (("reward", res.returns), ("steps", res.episode_steps),
                        ("instructions_completed", res.completed)):
        out[key], out[f"{key}_low"], out[f"{key}_high"] = mean_band(values)
    return out


def figure4(args) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hcrl_ros.training.evaluation import parse_num_instructions
    try:
        lengths = parse_num_instructions(args.lengths)
        # Each length runs in a world of its own, so its step limit is its own (Split.step_limit).
        curves: dict[str, dict[int, dict[str, float]]] = {}
        for split, seen in (("test1", "seen"), ("test2", "unseen")):
            for agent, label in (("hierarchical", seen), ("near-optimal", f"near-optimal {seen}")):
                if agent == "near-optimal" and args.no_expert:
                    continue
                curves[label] = {k: figure4_point(evaluate(
                    agent, split=split, episodes=args.episodes, seed=args.seed, num_instructions=k,
                    checkpoint=args.checkpoint if agent == "hierarchical" else None,
                    progress=not args.no_progress, agent_options=learned_agent_options(agent, args)))
                    for k in lengths}
    except ValueError as e:
        print(f"hcrl figure4: {e}", file=sys.stderr)
        return 2
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    for ax, (key, title) in zip(axes, FIGURE4_KEYS):
        for label, points in curves.items():
            expert = label.startswith("near-optimal")
            xs = sorted(points)
            line, = ax.plot(xs, [points[x][key] for x in xs], "--" if "unseen" in label else "-", marker="o",
                            ms=3, label=label, color=("0.45" if "unseen" in label else "0.2") if expert else None)
            ax.fill_between(xs, [points[x][f"{key}_low"] for x in xs], [points[x][f"{key}_high"] for x in xs],
                            color=line.get_color(), alpha=0.15, lw=0)
        ax.set_title(title)
        ax.set_xlabel("#Instructions")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Performance per number of instructions ({Path(args.checkpoint).name}; {args.episodes} episodes "
                 "a point, 95% bands: Wilson for success, ±1.96 s.e. for means)")
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    (out.with_suffix(".json")).write_text(json.dumps(
        {label: {str(k): v for k, v in c.items()} for label, c in curves.items()}, indent=1, default=float))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
