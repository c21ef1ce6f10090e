"""`hcrl diagnose-meta`: where a learned meta controller's episodes first go wrong.

The hierarchical agent runs greedily, and each step its pointer and subtask arguments are compared with
the world's instruction pointer and the scripted Near-Optimal meta controller's choice (the imitation
teacher). The first difference of each episode is counted, with the episode's outcome:

    ahead        its pointer passed the world's: it moved on before the instruction was done
    behind       the world moved on and it did not; with the termination signal b_t it saw, the shift it
                 took (or that it did not update), and whether copies of the done instruction's object are
                 left on the map (a single `Pick up X` read as `Pick up all X`); where b_t = 0 (the subtask
                 controller missed the end), which instruction it was
    enemy        it and the scripted controller disagree on interrupting for an enemy
    arguments    same pointer, other arguments for 3 steps or more
    none         no difference (an episode can still fail: the subtask controller's actions, the step limit)
"""
from __future__ import annotations

import collections

import numpy as np
import torch

from hcrl_ros.agents.hierarchical import HierarchicalAgent
from hcrl_ros.agents.meta_controller import MetaController
from hcrl_ros.agents.subtask_controller import SubtaskController
from hcrl_ros.protocol import SHIFTS
from hcrl_ros.training.evaluation import episode_quota
from hcrl_ros.world.experts import near_optimal_subtasks
from hcrl_ros.world.objects import ENEMY, FIRST_OBJECT_CHANNEL, TRANSFORM
from hcrl_ros.world.tasks import Instruction
from hcrl_ros.world.world import BatchedWorld, WorldConfig

ARGUMENT_PATIENCE = 3  # steps of other arguments (same pointer) before they count as an error


@torch.no_grad()
def first_errors(meta: MetaController, subtask: SubtaskController, split: str = "test1", episodes: int = 600,
                 seed: int = 0, batch: int = 200, forgiving: bool = False) -> collections.Counter:
    """Counter of (success, first error) over `episodes` episodes of `split` (the original world, or the
    forgiving one)."""
    batch = min(batch, episodes)
    world = BatchedWorld(batch, WorldConfig(split=split, forgiving=forgiving), seed=seed)
    world.reset()
    agent = HierarchicalAgent(meta, subtask, world, greedy=True, seed=seed)
    first: list[str | None] = [None] * batch
    other_args = np.zeros(batch, dtype=np.int64)
    counts: collections.Counter = collections.Counter()
    # Counting whichever episodes end first would over-count short (mostly successful) ones.
    quota = episode_quota(episodes, batch)
    counted = np.zeros(batch, dtype=np.int64)
    while (counted < quota).any():
        verb_t, target_t = near_optimal_subtasks(world)
        action = agent.act(world)
        decision = type(agent.last.decision)(*(x.cpu() for x in agent.last.decision))
        termination = agent.last.termination.cpu().numpy()
        verb, targets = agent.state.verb.cpu().numpy(), agent.state.target.cpu().numpy()
        pointer = agent.state.pointer.argmax(1).cpu().numpy()
        for i in np.flatnonzero([f is None for f in first]):
            if pointer[i] > world.current_instruction[i]:
                first[i] = f"ahead (b_t = {int(termination[i])})"
            elif pointer[i] < world.current_instruction[i]:
                done_kind, done_obj = (int(x) for x in world.instructions[i, world.current_instruction[i] - 1, :2])
                left = world.obs[i, FIRST_OBJECT_CHANNEL + done_obj].any()
                took = f"shift {SHIFTS[int(decision.shift_index[i])]:+d}" if decision.update[i] else "no update"
                first[i] = (f"behind: b_t = 1, {took}{', more of its object left' if left else ''}"
                            if termination[i] else
                            f"behind: b_t = 0 (termination missed), {Instruction(done_kind, done_obj)}")
            elif verb[i] != verb_t[i] or targets[i] != target_t[i]:
                other_args[i] += 1
                if other_args[i] >= ARGUMENT_PATIENCE:
                    scripted_enemy = verb_t[i] == TRANSFORM and target_t[i] == ENEMY
                    learned_enemy = verb[i] == TRANSFORM and targets[i] == ENEMY
                    first[i] = ("enemy: scripted interrupts, it does not" if scripted_enemy else
                                "enemy: it interrupts, scripted does not" if learned_enemy else "arguments")
            else:
                other_args[i] = 0
        _, _, done, info = world.step(action)
        rows = np.flatnonzero(done)
        for i in rows:
            if counted[i] < quota[i]:
                counts[(bool(info.success[i]), first[i] or "none")] += 1
                counted[i] += 1
            first[i], other_args[i] = None, 0
        if len(rows):
            agent.reset(rows)
    return counts


def format_counts(counts: collections.Counter) -> str:
    total = sum(counts.values())
    lines = [f"{'first error':<62} {'failed':>7} {'succeeded':>9}"]
    for why in sorted({w for _, w in counts}, key=lambda w: -(counts[(False, w)] + counts[(True, w)])):
        lines.append(f"{why:<62} {counts[(False, why)]:>7} {counts[(True, why)]:>9}")
    lines.append(f"{'episodes':<62} {sum(n for (ok, _), n in counts.items() if not ok):>7} "
                 f"{sum(n for (ok, _), n in counts.items() if ok):>9}   ({total})")
    return "\n".join(lines)


def main(args) -> int:
    from hcrl_ros.training.meta import subtask_checkpoint_of
    torch.set_num_threads(1)
    meta = MetaController.load(args.checkpoint, map_location=args.device)
    path = subtask_checkpoint_of(args.checkpoint, args.subtask_checkpoint)
    subtask = SubtaskController.load(path, map_location=args.device)
    counts = first_errors(meta, subtask, args.split, args.episodes, args.seed, forgiving=args.world == "forgiving")
    print(f"{args.checkpoint} over {path}, {args.split}, {args.world} world, {args.episodes} episodes (greedy)")
    print(format_counts(counts))
    return 0
