"""`hcrl figure7`: the subtask controller's critic V(s; g) for every agent position on one map (paper appendix
A, Figure 7), for seen and unseen subtasks, as a PNG (and the values as JSON).

The map is one generated Test #1 episode without its enemy (a moving event would make the map depend on
the step); each state puts the agent on one open cell of it, the previous observation equal to the current
one (an episode's first step). Blocks have no value (the agent cannot stand there).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from hcrl_ros.world.objects import (
    AGENT_CHANNEL, BLOCK_CHANNEL, ENEMY, FIRST_OBJECT_CHANNEL, OBJECTS, VERBS, WATER_CHANNEL,
)
from hcrl_ros.world.render import OBJECT_LABELS
from hcrl_ros.world.tasks import SEEN_SUBTASKS, parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig

SUBTASKS_SHOWN = 2  # of each kind, seen and unseen, when none are given


def map_without_enemy(seed: int) -> np.ndarray:
    """The observation [18, G, G] of a generated Test #1 episode's first step, its enemy (if any) removed."""
    world = BatchedWorld(1, WorldConfig(split="test1"), seed=seed)
    obs = world.reset()[0].copy()
    obs[FIRST_OBJECT_CHANNEL + ENEMY] = 0
    return obs


def value_map(model, obs: np.ndarray, verb: int, target: int) -> np.ndarray:
    """V(s; [verb, target]) [G, G] with the agent on each open cell of `obs` [18, G, G]; NaN on blocks."""
    import torch

    open_cells = np.argwhere(obs[BLOCK_CHANNEL] == 0)
    states = np.repeat(obs[None], len(open_cells), 0)
    states[:, AGENT_CHANNEL] = 0
    states[np.arange(len(open_cells)), AGENT_CHANNEL, open_cells[:, 0], open_cells[:, 1]] = 1
    x = torch.from_numpy(states)
    n = len(states)
    with torch.no_grad():
        values = model((x, x), torch.full((n,), verb), torch.full((n,), target)).value.float().numpy()
    out = np.full(obs.shape[1:], np.nan)
    out[open_cells[:, 0], open_cells[:, 1]] = values
    return out


def default_subtasks(obs: np.ndarray) -> list[tuple[int, int]]:
    """SUBTASKS_SHOWN seen and as many unseen subtasks whose target is on the map, each of another verb and
    object than those before it (in object order)."""
    present = {o for o in range(len(OBJECTS)) if o != ENEMY and obs[FIRST_OBJECT_CHANNEL + o].any()}
    seen = set(SEEN_SUBTASKS)
    picked: list[tuple[int, int]] = []
    for want_seen in (True, False):
        chosen: list[tuple[int, int]] = []
        for v, o in ((v, o) for o in sorted(present) for v in range(len(VERBS)) if ((v, o) in seen) == want_seen):
            if len(chosen) < SUBTASKS_SHOWN and all(v != cv and o != co for cv, co in chosen):
                chosen.append((v, o))
        picked += chosen
    return picked


def parse_subtasks(text: str) -> list[tuple[int, int]]:
    """'Visit cow; Pick up pig' -> [(verb, object), ...]; `all` instructions are lists' tasks, not subtasks."""
    out = []
    for ins in parse_instruction_list(text):
        if ins.is_all:
            raise ValueError(f"{ins.text!r} is not a subtask (no 'all' instructions)")
        out.append((ins.kind, ins.obj))  # kind ids 0..2 equal verb ids
    return out


def _draw_map(ax, obs: np.ndarray, targets=frozenset()):
    """Blocks dark, water blue, each object's name; the cells of `targets` (object ids) outlined."""
    from matplotlib.patches import Rectangle

    G = obs.shape[1]
    for r in range(G):
        for c in range(G):
            if obs[BLOCK_CHANNEL, r, c]:
                ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, color="0.2"))
            elif obs[WATER_CHANNEL, r, c]:
                ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, fill=False, hatch="///", ec="#4f8fd6", lw=0))
            objs = np.flatnonzero(obs[FIRST_OBJECT_CHANNEL:, r, c])
            if len(objs):
                o = int(objs[0])
                ax.text(c, r, OBJECT_LABELS[o], ha="center", va="center", fontsize=7,
                        weight="bold" if o in targets else "normal")
                if o in targets:
                    ax.add_patch(Rectangle((c - 0.45, r - 0.45), 0.9, 0.9, fill=False, ec="red", lw=1.5))
    ax.set_aspect("equal")
    ax.set_xlim(-0.5, G - 0.5)
    ax.set_ylim(G - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])


def main(args) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hcrl_ros.agents.checkpoint import CheckpointError
    from hcrl_ros.agents.subtask_controller import SubtaskController

    try:
        model = SubtaskController.load(args.checkpoint).eval()
        obs = map_without_enemy(args.seed)
        subtasks = parse_subtasks(args.subtasks) if args.subtasks else default_subtasks(obs)
    except (CheckpointError, ValueError) as e:
        print(f"hcrl figure7: {e}", file=sys.stderr)
        return 2
    seen = set(SEEN_SUBTASKS)
    maps = [value_map(model, obs, v, o) for v, o in subtasks]
    finite = np.concatenate([m[np.isfinite(m)] for m in maps])
    low, high = float(finite.min()), float(finite.max())
    fig, axes = plt.subplots(1, len(maps) + 1, figsize=(3.0 * (len(maps) + 1) + 1, 3.0), squeeze=False)
    axes = axes[0]
    _draw_map(axes[0], obs)
    axes[0].set_title("(a) map", fontsize=9)
    names = []
    for i, ((v, o), m) in enumerate(zip(subtasks, maps)):
        ax = axes[i + 1]
        image = ax.imshow(np.ma.masked_invalid(m), cmap="viridis", vmin=low, vmax=high)
        _draw_map(ax, obs, targets={o})
        names.append(f"[{VERBS[v]}, {OBJECTS[o]}]")
        ax.set_title(f"({chr(ord('b') + i)}) {names[-1]} ({'seen' if (v, o) in seen else 'unseen'})", fontsize=9)
    fig.colorbar(image, ax=list(axes), shrink=0.85, label="V(s; g)")
    fig.suptitle(f"Subtask controller's value for each agent position ({Path(args.checkpoint).name}, map seed "
                 f"{args.seed})", fontsize=10)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130, bbox_inches="tight")
    plt.close(fig)
    out.with_suffix(".json").write_text(json.dumps(
        {"checkpoint": str(args.checkpoint), "seed": args.seed,
         "subtasks": [{"subtask": name, "seen": s in seen, "values": np.where(np.isfinite(m), m, None).tolist()}
                      for name, s, m in zip(names, subtasks, maps)]}))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
