"""The hierarchical step: a meta controller and a (frozen) subtask controller communicating as in the paper.

One environment step (section 3), batched over B episodes:
    b_t  = [beta(s_{t-1}, s_t; g_{t-1}) >= 0.5]        subtask controller: did the subtask in force end?
    g_t  = meta controller(s_t, b_t, memory, state)     subtask arguments (kept unless it updates)
    a_t  ~ pi(s_{t-1}, s_t; g_t)                        subtask controller: a primitive action
The first step of an episode has b_0 = 1 and always updates.

`hierarchical_step` is that step, written once; its three parts (`subtask_termination`, `meta_decision`,
`subtask_action`) are what the ROS nodes run on either side of the topics (hcrl_ros.rounds.policies), and
`subtask_decision` says a step's decision in the protocol's words (hcrl_ros.protocol.SubtaskDecision).
HierarchicalAgent runs the step over a batched world for evaluation; the meta trainer drives it with teacher
rows (hcrl_ros.training.meta).
"""
from __future__ import annotations

from contextlib import nullcontext
from typing import Callable, NamedTuple

import numpy as np
import torch

from hcrl_ros.protocol import SHIFTS, SubtaskDecision
from hcrl_ros.world.experts import near_optimal_subtasks
from hcrl_ros.world.objects import OBJECTS, VERBS

from .meta_controller import MetaController, MetaDecision, MetaOutput, MetaState
from .placement import device_of, draw
from .subtask_controller import SubtaskController, SubtaskOutput


class HierarchicalStep(NamedTuple):
    termination: torch.Tensor  # [B] bool b_t
    out: MetaOutput            # the meta controller's scores at s_t
    decision: MetaDecision     # its decisions (the teacher's on teacher rows)
    state: MetaState           # its state after deciding: g_t is (state.verb, state.target)
    action: torch.Tensor       # [B] long a_t


def subtask_termination(before: SubtaskOutput, state: MetaState) -> torch.Tensor:
    """b_t [B] bool from the subtask controller's output for the subtask in force; 1 where none is in force
    yet (an episode's first step)."""
    beta = before.termination_logit >= 0
    return torch.where(state.started, beta, torch.ones_like(beta))


def meta_decision(meta: MetaController, obs, termination, state: MetaState, memory, mask, *, greedy: bool,
                  generator: torch.Generator | None = None,
                  teacher: tuple[torch.Tensor, MetaDecision] | None = None):
    """The meta controller's step: (MetaOutput, MetaDecision, next MetaState). `teacher`: (rows [B] bool,
    decisions) taken instead of the meta controller's own on those rows (DAgger's mixing)."""
    out, decision, nxt = meta.decide(obs, termination, state, memory, mask, greedy=greedy, generator=generator)
    if teacher is not None and teacher[0].any():
        rows, label = teacher
        _, forced, forced_next = meta.decide(obs, termination, state, memory, mask, forced=label)
        decision = MetaDecision(*(torch.where(rows, f, d) for f, d in zip(forced, decision)))
        nxt = MetaState(*(torch.where(rows.view(-1, *([1] * (x.dim() - 1))), f, x) for f, x in zip(forced_next, nxt)))
    return out, decision, nxt


def subtask_action_logits(subtask: SubtaskController, obs_pair, before: SubtaskOutput, state: MetaState,
                          new_state: MetaState) -> torch.Tensor:
    """The subtask controller's action logits [B, 13] for the new arguments g_t, given its output `before`
    for g_{t-1} on the same observations: only rows whose arguments changed are run again (most steps keep
    the subtask, so this halves the subtask controller's work)."""
    logits = before.logits.float().clone()
    changed = (new_state.verb != state.verb) | (new_state.target != state.target)
    if changed.any():
        rows = changed.nonzero().squeeze(1)
        prev, cur = obs_pair
        logits[rows] = subtask((prev[rows], cur[rows]), new_state.verb[rows], new_state.target[rows]).logits.float()
    return logits


def sample_action(logits: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """a_t ~ pi [B]. Always sampled, as in the subtask controller's training: argmax actions of a policy that
    is unsure between two moves can oscillate forever (seen: 43% vs 92% success)."""
    return draw(logits.softmax(-1), generator)


def hierarchical_step(meta: MetaController, subtask: SubtaskController, prev_obs, obs, state: MetaState, memory,
                      mask, *, greedy: bool, generator: torch.Generator | None = None,
                      teacher: tuple[torch.Tensor, MetaDecision] | None = None,
                      subtask_precision: Callable = nullcontext) -> HierarchicalStep:
    """One step over B episodes: observations prev_obs, obs [B, 18, 10, 10] (an episode's first step repeats
    its observation), the meta controller's state, memory and mask. `greedy`: the meta controller's most
    likely decisions (else sampled); `subtask_precision`: a context for the subtask controller's passes
    (e.g. bf16 autocast in training)."""
    with subtask_precision():
        before = subtask((prev_obs, obs), state.verb, state.target)
    termination = subtask_termination(before, state)
    out, decision, nxt = meta_decision(meta, obs, termination, state, memory, mask, greedy=greedy,
                                       generator=generator, teacher=teacher)
    with subtask_precision():
        logits = subtask_action_logits(subtask, (prev_obs, obs), before, state, nxt)
    return HierarchicalStep(termination, out, decision, nxt, sample_action(logits, generator))


def subtask_decision(step_out: MetaOutput, decision: MetaDecision, state: MetaState, row: int,
                     texts) -> SubtaskDecision:
    """Row `row` of a meta controller step as the protocol's SubtaskDecision (`state`: after the decision;
    `texts`: the row's instruction texts, whose length bounds the pointer's slots)."""
    pointer = state.pointer[row]
    slot = int(pointer.argmax())
    n = len(texts)
    return SubtaskDecision(
        verb=int(state.verb[row]), target=int(state.target[row]), pointer=slot, update=bool(decision.update[row]),
        update_probability=float(step_out.update_probability[row]), shift=SHIFTS[int(decision.shift_index[row])],
        instruction_text=texts[slot] if slot < n else "", pointer_distribution=tuple(float(x) for x in pointer[:n]))


class HierarchicalAgent:
    """`act(world)` / `reset(rows)` over one batched world (the evaluation protocol of hcrl_ros.training).
    `greedy`: the meta controller takes its most likely decisions (else it samples them)."""

    def __init__(self, meta: MetaController, subtask: SubtaskController, world, greedy: bool = True, seed: int = 0):
        self.meta, self.subtask, self.greedy = meta.eval(), subtask.eval(), greedy
        self.world = world
        self.generator = torch.Generator().manual_seed(seed)
        self.device = device_of(meta)
        self.state = meta.initial_state(world.num_envs, world.instructions.shape[1])
        self.prev_obs = world.obs.copy()
        with torch.no_grad():
            self.memory, self.mask = meta.encode_instructions(world.instructions, world.num_instructions)
        self.last: HierarchicalStep | None = None  # the last step, for messages and renderings

    @torch.no_grad()
    def reset(self, rows) -> None:
        """Episodes in `rows` restarted: fresh memory, pointer and previous frame."""
        world, rows = self.world, np.asarray(rows, dtype=np.int64)
        self.state = self.meta.reset_rows(self.state, torch.from_numpy(rows))
        self.prev_obs[rows] = world.obs[rows]
        mem, mask = self.meta.encode_instructions(world.instructions[rows], world.num_instructions[rows])
        self.memory[rows], self.mask[rows] = mem, mask

    @torch.no_grad()
    def act(self, world=None) -> np.ndarray:
        obs, device = self.world.obs, self.device
        self.last = hierarchical_step(self.meta, self.subtask, torch.from_numpy(self.prev_obs).to(device),
                                      torch.from_numpy(obs).to(device), self.state, self.memory, self.mask,
                                      greedy=self.greedy, generator=self.generator)
        self.state = self.last.state
        self.prev_obs = obs.copy()
        return self.last.action.cpu().numpy()

    def render_text(self, row: int) -> list[str]:
        """The last step's communication for a rendering: subtask, pointer, update decision, termination."""
        if self.last is None:
            return []
        d = subtask_decision(self.last.out, self.last.decision, self.state, row,
                             [i.text for i in self.world.instruction_list(row)])
        return [f"subtask: [{VERBS[d.verb]}, {OBJECTS[d.target]}]",
                f"pointer: {d.pointer + 1} ({float(self.state.pointer[row, d.pointer]):.2f}) "
                f"{d.instruction_text or '(past the list)'}",
                f"update: {'yes' if d.update else 'no'} (c={d.update_probability:.2f})  shift {d.shift:+d}",
                f"termination b_t: {int(self.last.termination[row])}"]


class ScriptedMetaAgent:
    """The scripted Near-Optimal meta controller over a learned subtask controller (`hcrl eval --agent
    near-optimal-meta --checkpoint SUBTASK.pt`). It reads the world's current instruction, so it never
    loses its place and needs no termination signal: what a learned meta controller could reach at best
    over the same subtask controller. Actions are sampled (sample_action), as in HierarchicalAgent."""

    def __init__(self, subtask: SubtaskController, world, seed: int = 0):
        self.subtask, self.world = subtask.eval(), world
        self.generator = torch.Generator().manual_seed(seed)
        self.prev_obs = world.obs.copy()

    def reset(self, rows) -> None:
        self.prev_obs[rows] = self.world.obs[rows]

    @torch.no_grad()
    def act(self, world=None) -> np.ndarray:
        w, device = self.world, device_of(self.subtask)
        verb, target = near_optimal_subtasks(w)
        logits = self.subtask((torch.from_numpy(self.prev_obs).to(device), torch.from_numpy(w.obs).to(device)),
                              torch.from_numpy(verb), torch.from_numpy(target)).logits.float()
        self.prev_obs = w.obs.copy()
        return sample_action(logits, self.generator).cpu().numpy()
