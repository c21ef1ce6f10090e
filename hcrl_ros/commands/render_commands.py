"""`hcrl render` and `hcrl demo`: play one episode of a registered agent and draw it (hcrl_ros.world.render);
`hcrl render --bag DIR --episode N` draws a recorded episode instead.

They live here, not in the world package, because they build agents through the evaluation registry
(learned agents need torch and the agents package) and read bags, and the world imports nothing above itself.

A recorded episode is drawn from its Observation messages (and its InstructionList), with the drawing the env
node's `view/image` uses (render.observation_frame), whether or not the bag holds those pictures: every step is
in the observations, while the pictures are rate-limited and optional. The extra text of a frame is what
the controllers answered to that observation (SubtaskArguments, Termination, Action), as `hcrl render` shows
a playing agent's decisions.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from PIL import Image

from hcrl_ros.bags import inspect_bag, iter_episodes
from hcrl_ros.bags.episodes import BATCH_TYPES, OBSERVATION_TYPES
from hcrl_ros.training.evaluation import agent_spec, make_agent
from hcrl_ros.world.render import ansi_of, observation_frame, play_episode, render_frame, save_gif
from hcrl_ros.world.tasks import Instruction, parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig
from hcrl_ros.world3d.tasks import Instruction3D


def record_episode(agent_name: str = "near-optimal", split: str = "test1", seed: int = 0, *, forgiving=False,
                   num_instructions=None, instructions: str | None = None, checkpoint: str | None = None,
                   max_steps: int | None = None, device: str = "cpu"):
    """Make a batch-1 world and agent (registry names of `hcrl eval`; a learned one's networks on `device`) and
    play one episode."""
    fixed = tuple(parse_instruction_list(instructions)) if instructions else None
    lengths = None if num_instructions is None else (int(num_instructions),)
    config = WorldConfig(split=split, num_instructions=None if fixed else lengths, instructions=fixed,
                         forgiving=forgiving)
    world_seed, agent_seed = (int(s) for s in np.random.SeedSequence(seed).generate_state(2))
    world = BatchedWorld(1, config, seed=world_seed)
    world.reset()
    options = {"device": device} if agent_spec(agent_name).needs_checkpoint else {}
    agent = make_agent(agent_name, world, agent_seed, checkpoint, **options)
    return play_episode(agent, world, max_steps=max_steps, reset=False) + (world,)


# The recorded messages a drawing needs, by type (their topics are looked up in the bag: any namespace).
# (A batched run's messages are split back into these by iter_episodes.)
_BAG_TYPES = ("hcrl_msgs/msg/Observation", "hcrl_msgs/msg/InstructionList", "hcrl_msgs/msg/SubtaskArguments",
              "hcrl_msgs/msg/Termination", "hcrl_msgs/msg/Action", "hcrl_msgs/msg/EpisodeSummary", *BATCH_TYPES)


def _answers_text(subtask, termination, action) -> list[str]:
    """The controllers' answers to one recorded observation, as lines under the instruction list."""
    lines = []
    if subtask is not None:
        lines += [f"subtask: [{subtask.verb_name}, {subtask.target_name}]",
                  f"pointer: {subtask.pointer + 1} {subtask.instruction_text or '(past the list)'}",
                  f"update: {'yes' if subtask.update else 'no'} (c={subtask.update_probability:.2f})  "
                  f"shift {subtask.shift:+d}"]
    if termination is not None and termination.in_force:
        lines.append(f"termination b_t: {int(termination.terminated)} (beta={termination.probability:.2f})")
    if action is not None:
        lines.append(f"action: {action.action_name}")
    return lines


def _frame_3d(obs, instructions) -> np.ndarray:
    """A recorded 3D Observation drawn as `hcrl render --world 3d` draws a step (world3d/picture.py): its camera
    image beside the top-down view of its grid and the list. ValueError for a grid or image that is not one."""
    from hcrl_ros.world3d.blocks import GRID_SIZE as G
    from hcrl_ros.world3d.picture import frame
    from hcrl_ros.world3d.render import IMAGE_SIZE
    from hcrl_ros.world3d.world import TOP_DOWN_CHANNELS, state_from_top_down

    grid = np.frombuffer(bytes(obs.grid), dtype=np.uint8)
    image = np.frombuffer(bytes(obs.camera.data), dtype=np.uint8)
    if grid.size != TOP_DOWN_CHANNELS * G * G or image.size != 3 * IMAGE_SIZE * IMAGE_SIZE:
        raise ValueError(f"3D observation {obs.episode}/{obs.step}: grid of {grid.size} cells, camera image of "
                         f"{image.size} bytes (expected {TOP_DOWN_CHANNELS * G * G} and {3 * IMAGE_SIZE ** 2})")
    cells, agent = state_from_top_down(grid.reshape(TOP_DOWN_CHANNELS, G, G))
    outcome = ("success" if obs.success else "timeout") if obs.done else None
    return frame(image.reshape(IMAGE_SIZE, IMAGE_SIZE, 3).transpose(2, 0, 1), cells, agent, int(obs.agent_yaw),
                 instructions, int(obs.current_instruction), int(obs.step), float(obs.episode_return), outcome)


def bag_episode(bag: str, episode: int):
    """Draw episode `episode` of a recorded bag (directory or .mcap): (frames, summary), one frame per recorded
    observation, s_0 .. s_T (T + 1 frames for an episode of T steps, as `play_episode` draws). An episode
    cut short (aborted, or the recording ended) is drawn as far as it was recorded (summary['finished']
    False). ValueError, naming the bag, for no such episode, a gap in its observations or no instruction list;
    FileNotFoundError for no bag."""
    recorded = inspect_bag(bag).topics
    if not any(t.type in OBSERVATION_TYPES for t in recorded.values()):
        raise ValueError(f"{bag}: no {OBSERVATION_TYPES[0]} topic to draw from (nor {OBSERVATION_TYPES[1]}) "
                         f"(topics: {', '.join(sorted(recorded)) or 'none'})")
    topics = [name for name, t in recorded.items() if t.type in _BAG_TYPES]
    seen = []
    for group in iter_episodes(bag, on_damage="ignore", topics=topics):
        if group.observations:
            if group.episode == episode:
                break
            seen.append(group.episode)
    else:
        held = (f"episodes {', '.join(map(str, seen[:10]))}{' ...' if len(seen) > 10 else ''}" if seen
                else "no episode has observations")
        raise ValueError(f"{bag}: no episode {episode} in the bag (recorded: {held})")
    steps = group.steps
    if steps != list(range(len(steps))):
        missing = sorted(set(range(steps[-1] + 1)) - set(steps))
        raise ValueError(f"{bag}: episode {episode} has no observation at step(s) "
                         f"{', '.join(map(str, missing[:10]))}: it cannot be drawn step by step")
    listing, _ = group.bound_instructions()
    if listing is None:
        raise ValueError(f"{bag}: episode {episode} has no InstructionList in the bag that its observations name")
    if getattr(group.observations[0], "world", "") == "3d":
        instructions = [Instruction3D(int(k), int(o)) for k, o in zip(listing.kinds, listing.objects)]
        frames = [_frame_3d(group.observations[t], instructions) for t in steps]
    else:
        instructions = [Instruction(int(k), int(o)) for k, o in zip(listing.kinds, listing.objects)]
        frames = [render_frame(observation_frame(group.observations[t], instructions, listing.max_steps),
                               _answers_text(group.subtasks.get(t), group.terminations.get(t), group.actions.get(t)))
                  for t in steps]
    last = group.observations[steps[-1]]
    aborted = group.summary is not None and group.summary.aborted
    summary = {"world": "3d" if isinstance(instructions[0], Instruction3D) else "2d",
               "reward": float(last.episode_return), "success": bool(last.success), "steps": int(last.step),
               "instructions_completed": int(last.instructions_completed), "num_instructions": len(instructions),
               "finished": bool(last.done),
               "note": "" if last.done else (f"aborted: {group.summary.abort_reason}" if aborted
                                             else "the recording ends before the episode does")}
    return frames, summary


def main(args: argparse.Namespace) -> int:
    """`hcrl render` (and `hcrl demo`, registered on this module too)."""
    if getattr(args, "command", None) == "demo":
        return demo_main(args)
    if args.episode is not None and not args.bag:
        print("hcrl render: --episode needs --bag", file=sys.stderr)
        return 2
    if args.world == "3d" and not args.bag:  # a bag's observations say their world
        return render_3d(args)
    try:
        if args.bag:
            frames, summary = bag_episode(args.bag, 0 if args.episode is None else args.episode)
        else:
            frames, summary, last, _ = record_episode(
                args.agent, args.split, args.seed, forgiving=args.world == "forgiving",
                num_instructions=args.num_instructions, instructions=args.instructions, checkpoint=args.checkpoint,
                max_steps=args.max_steps, device=args.device)
    except (ValueError, FileNotFoundError) as e:
        print(f"hcrl render: {e}", file=sys.stderr)
        return 2
    if summary.get("world") == "3d":
        from hcrl_ros.world3d.picture import save_gif as save_gif_3d
        path = save_gif_3d(frames, args.out, fps=args.fps)
    else:
        path = save_gif(frames, args.out, fps=args.fps)
    if args.png:
        Image.fromarray(frames[-1]).save(args.png)
    height, width = frames[0].shape[:2]
    print(f"{path}: {len(frames)} frames, {width}x{height}; reward {summary['reward']:.2f}, "
          f"success {summary['success']}, steps {summary['steps']}, "
          f"instructions {summary['instructions_completed']}/{summary['num_instructions']}"
          + (f" (not finished: {summary['note']})" if summary.get("note") else ""))
    return 0


def render_3d(args: argparse.Namespace) -> int:
    """`hcrl render --world 3d`: an expert's episode in the 3D block world, first person beside top-down."""
    from hcrl_ros.world3d import picture
    from hcrl_ros.world3d.experts import AGENTS, Expert3D
    from hcrl_ros.world3d.tasks import parse_instruction_list as parse_3d
    from hcrl_ros.world3d.world import BatchedWorld3D, World3DConfig
    agent = args.agent.replace("-", "_")
    try:
        if args.checkpoint:
            raise ValueError("--world 3d plays the experts only (no --checkpoint yet)")
        if agent not in AGENTS:
            raise ValueError(f"--world 3d: unknown agent {args.agent!r} (known: shortest-path, near-optimal)")
        fixed = tuple(parse_3d(args.instructions)) if args.instructions else None
        lengths = None if args.num_instructions is None or fixed else (int(args.num_instructions),)
        config = World3DConfig(split=args.split, num_instructions=lengths, instructions=fixed)
    except ValueError as e:
        print(f"hcrl render: {e}", file=sys.stderr)
        return 2
    world = BatchedWorld3D(1, config, seed=args.seed)
    world.reset()
    frames, summary = picture.play_expert(world, Expert3D(world, near_optimal=agent == "near_optimal"),
                                          max_frames=None if args.max_steps is None else args.max_steps + 1)
    path = picture.save_gif(frames, args.out, fps=args.fps)
    if args.png:
        Image.fromarray(frames[-1]).save(args.png)
    height, width = frames[0].shape[:2]
    print(f"{path}: {len(frames)} frames, {width}x{height}; reward {summary['reward']:.2f}, "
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
