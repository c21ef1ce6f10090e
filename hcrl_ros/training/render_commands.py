"""`hcrl render` and `hcrl demo`: play one episode of a registered agent and draw it (hcrl_ros.world.render).

They live here, not in the world package, because they build agents through the evaluation registry
(learned agents need torch and the agents package), and the world imports nothing above itself.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from PIL import Image

from hcrl_ros.training.evaluation import make_agent
from hcrl_ros.world.render import HEIGHT, WIDTH, ansi_of, play_episode, save_gif
from hcrl_ros.world.tasks import parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig


def record_episode(agent_name: str = "near-optimal", split: str = "test1", seed: int = 0, *, forgiving=False,
                   num_instructions=None, instructions: str | None = None, checkpoint: str | None = None,
                   max_steps: int | None = None):
    """Make a batch-1 world and agent (registry names of `hcrl eval`) and play one episode."""
    fixed = tuple(parse_instruction_list(instructions)) if instructions else None
    lengths = None if num_instructions is None else (int(num_instructions),)
    config = WorldConfig(split=split, num_instructions=None if fixed else lengths, instructions=fixed,
                         forgiving=forgiving)
    world_seed, agent_seed = (int(s) for s in np.random.SeedSequence(seed).generate_state(2))
    world = BatchedWorld(1, config, seed=world_seed)
    world.reset()
    agent = make_agent(agent_name, world, agent_seed, checkpoint)
    return play_episode(agent, world, max_steps=max_steps, reset=False) + (world,)


def main(args: argparse.Namespace) -> int:
    """`hcrl render` (and `hcrl demo`, registered on this module too)."""
    if getattr(args, "command", None) == "demo":
        return demo_main(args)
    try:
        frames, summary, last, _ = record_episode(
            args.agent, args.split, args.seed, forgiving=args.world == "forgiving",
            num_instructions=args.num_instructions, instructions=args.instructions, checkpoint=args.checkpoint,
            max_steps=args.max_steps)
    except ValueError as e:
        print(f"hcrl render: {e}", file=sys.stderr)
        return 2
    path = save_gif(frames, args.out, fps=args.fps)
    if args.png:
        Image.fromarray(frames[-1]).save(args.png)
    print(f"{path}: {len(frames)} frames, {WIDTH}x{HEIGHT}; reward {summary['reward']:.2f}, "
          f"success {summary['success']}, steps {summary['steps']}, "
          f"instructions {summary['instructions_completed']}/{summary['num_instructions']}")
    return 0



def demo_main(args: argparse.Namespace) -> int:
    """`hcrl demo`: the Near-Optimal expert on one Test #1 list: the final frame as text, the figures, a GIF."""
    frames, summary, last, _ = record_episode("near-optimal", "test1", args.seed)
    text = ansi_of(last)
    if text is not None:
        print(text, end="" if text.endswith("\n") else "\n")
    path = save_gif(frames, args.out, fps=args.fps)
    print(f"Near-Optimal expert, Test #1 list (seed {args.seed}): reward {summary['reward']:.2f}, "
          f"success {'yes' if summary['success'] else 'no'}, steps {summary['steps']}, "
          f"instructions completed {summary['instructions_completed']}/{summary['num_instructions']}")
    print(f"GIF ({len(frames)} frames): {path}")
    return 0
