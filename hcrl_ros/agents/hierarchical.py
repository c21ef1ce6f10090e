"""The hierarchical agent: a meta controller and a (frozen) subtask controller communicating as in the paper.

One environment step (section 3):
    b_t  = [beta(s_{t-1}, s_t; g_{t-1}) >= 0.5]        subtask controller: did the previous subtask end?
    g_t  = meta controller(s_t, b_t, memory, state)     subtask arguments (kept unless it updates)
    a_t  ~ pi(s_{t-1}, s_t; g_t)                        subtask controller: a primitive action
The first step of an episode has b_0 = 1 and always updates.
"""
from __future__ import annotations

import numpy as np
import torch

from hcrl_ros.world.experts import near_optimal_subtasks
from hcrl_ros.world.objects import OBJECTS, VERBS

from .meta_controller import SHIFTS, MetaController, MetaDecision, MetaOutput
from .subtask_controller import SubtaskController


def action_logits(subtask: SubtaskController, obs_pair, before, verb, obj, new_verb, new_obj) -> torch.Tensor:
    """Subtask controller's action logits [B, 13] for the new arguments (new_verb, new_obj), given its
    output `before` for (verb, obj) on the same observations: only rows whose arguments changed are run
    again (most steps keep the subtask, so this halves the subtask controller's work)."""
    logits = before.logits.float().clone()
    changed = (new_verb != verb) | (new_obj != obj)
    if changed.any():
        rows = changed.nonzero().squeeze(1)
        prev, cur = obs_pair
        logits[rows] = subtask((prev[rows], cur[rows]), new_verb[rows], new_obj[rows]).logits.float()
    return logits


class HierarchicalAgent:
    """`act(world)` / `reset(rows)` over one batched world (the evaluation protocol of hcrl_ros.training).
    `greedy`: the meta controller takes its most likely decisions (else it samples them)."""

    def __init__(self, meta: MetaController, subtask: SubtaskController, world, greedy: bool = True, seed: int = 0):
        self.meta, self.subtask, self.greedy = meta.eval(), subtask.eval(), greedy
        self.world = world
        self.generator = torch.Generator().manual_seed(seed)
        self.state = meta.initial_state(world.num_envs)
        self.prev_obs = world.obs.copy()
        self.started = np.zeros(world.num_envs, dtype=bool)
        with torch.no_grad():
            self.memory, self.mask = meta.encode_instructions(world.instructions, world.num_instructions)
        # The last step's meta outputs, decisions and termination signal, for messages and renderings.
        self.last: tuple[MetaOutput, MetaDecision, np.ndarray] | None = None

    @torch.no_grad()
    def reset(self, rows) -> None:
        """Episodes in `rows` restarted: fresh memory, pointer and previous frame."""
        world, rows = self.world, np.asarray(rows, dtype=np.int64)
        self.state = self.meta.reset_rows(self.state, torch.from_numpy(rows))
        self.prev_obs[rows] = world.obs[rows]
        mem, mask = self.meta.encode_instructions(world.instructions[rows], world.num_instructions[rows])
        self.memory[rows], self.mask[rows] = mem, mask
        self.started[rows] = False

    @torch.no_grad()
    def act(self, world=None) -> np.ndarray:
        obs = self.world.obs
        prev, cur = torch.from_numpy(self.prev_obs), torch.from_numpy(obs)
        old = self.state
        before = self.subtask((prev, cur), old.verb, old.obj)
        beta = before.termination_logit >= 0
        termination = torch.where(torch.from_numpy(self.started), beta, torch.ones_like(beta))
        out, decision, self.state = self.meta.decide(cur, termination, self.state, self.memory, self.mask,
                                                     greedy=self.greedy, generator=self.generator)
        # The subtask controller's actions are always sampled, as in its training: argmax actions of a
        # policy that is unsure between two moves can oscillate forever (seen: 43% vs 92% success).
        logits = action_logits(self.subtask, (prev, cur), before, old.verb, old.obj, self.state.verb, self.state.obj)
        action = torch.multinomial(logits.softmax(-1), 1, generator=self.generator).squeeze(1)
        self.last = (out, decision, termination.numpy())
        self.prev_obs = obs.copy()
        self.started[:] = True
        return action.numpy()

    def render_text(self, row: int) -> list[str]:
        """The last step's communication for a rendering: subtask, pointer, update decision, termination."""
        if self.last is None:
            return []
        out, decision, termination = self.last
        pointer = self.state.pointer[row]
        slot = int(pointer.argmax())
        num = int(self.world.num_instructions[row])
        text = self.world.instruction_list(row)[slot].text if slot < num else "(past the list)"
        return [f"subtask: [{VERBS[int(self.state.verb[row])]}, {OBJECTS[int(self.state.obj[row])]}]",
                f"pointer: {slot + 1} ({float(pointer[slot]):.2f}) {text}",
                f"update: {'yes' if bool(decision.update[row]) else 'no'} (c={float(out.update_prob[row]):.2f})"
                f"  shift {SHIFTS[int(decision.shift[row])]:+d}",
                f"termination b_t: {int(termination[row])}"]


class ScriptedMetaAgent:
    """The scripted Near-Optimal meta controller over a learned subtask controller (`hcrl eval --agent
    near-optimal-meta --checkpoint SUBTASK.pt`). It reads the world's instruction pointer, so it never
    loses its place and needs no termination signal: what a learned meta controller could reach at best
    over the same subtask controller. The subtask controller's actions are sampled, as in HierarchicalAgent."""

    def __init__(self, subtask: SubtaskController, world, seed: int = 0):
        self.subtask, self.world = subtask.eval(), world
        self.generator = torch.Generator().manual_seed(seed)
        self.prev_obs = world.obs.copy()

    def reset(self, rows) -> None:
        self.prev_obs[rows] = self.world.obs[rows]

    @torch.no_grad()
    def act(self, world=None) -> np.ndarray:
        w = self.world
        verb, target = near_optimal_subtasks(w)
        logits = self.subtask((torch.from_numpy(self.prev_obs), torch.from_numpy(w.obs)),
                              torch.from_numpy(verb), torch.from_numpy(target)).logits.float()
        self.prev_obs = w.obs.copy()
        return torch.multinomial(logits.softmax(-1), 1, generator=self.generator).squeeze(1).numpy()
