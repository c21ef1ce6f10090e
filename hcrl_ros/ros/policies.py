"""The controllers' policies, looked up by the nodes' `policy` parameter: a small registry.

A meta-controller policy decides subtask arguments from (observation, instruction list, termination of the
subtask in force); a subtask-controller policy gives the termination of the subtask in force and an action
for a subtask. Both see NumPy arrays of batch size 1 and plain values, never messages, so the same objects
run in-process (tests, benchmarks) and in the nodes.

Adding a policy is one function:

    @meta_policy("learned")
    def _learned_meta(params: PolicyParams) -> MetaPolicy:
        model = load_checkpoint(params.require("checkpoint"))   # `checkpoint:=PATH` on the node
        return MyLearnedMeta(model)

`PolicyParams` holds the node's policy parameters (`checkpoint`, `enemy_aware`, `seed`, ...); a factory reads
what it needs and raises PolicyError (a ValueError) with a clear message when something is missing.

Registered now:
  meta     scripted  follows the instruction list (the current instruction index comes from the
                     Observation), with enemy_aware=true interrupting for a nearby enemy as the Near-Optimal
                     expert does (experts.scripted_subtasks)
  subtask  expert    actions from experts.subtask_expert; termination from experts.events_from_observations
                     + world.subtask_done, probability 1.0 (the termination oracle)
           learned   a trained SubtaskController (checkpoint:=PATH): sampled actions, its termination signal
  meta     learned   a trained MetaController (checkpoint:=PATH): greedy decisions, as HierarchicalAgent
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from hcrl_ros.protocol import InstructionList, ObservationInfo, SubtaskDecision, TerminationInfo, shift_towards
from hcrl_ros.training.precision import autocast
from hcrl_ros.world.experts import (
    NEAR_OPTIMAL_ENEMY_RADIUS, NEAR_OPTIMAL_MIN_STEPS_LEFT, events_from_observations, scripted_subtasks,
    subtask_expert,
)
from hcrl_ros.world.world import subtask_done


class PolicyError(ValueError):
    pass


@dataclass
class PolicyParams:
    """A node's policy parameters by name (values as ROS gives them)."""
    name: str
    values: dict = field(default_factory=dict)

    def get(self, key, default=None):
        value = self.values.get(key, default)
        return default if value in ("", None) else value

    def require(self, key):
        value = self.get(key)
        if value is None:
            raise PolicyError(f"policy {self.name!r} needs parameter {key!r} (e.g. -p {key}:=...)")
        return value


class MetaPolicy(Protocol):
    # False: decide() ignores the termination, so the node may decide as soon as the observation arrives
    # and publish the moment the termination does (the round's critical path then skips the decision).
    uses_termination: bool

    def reset(self, instructions: InstructionList) -> None:
        """A new episode begins with this instruction list."""

    def decide(self, obs: np.ndarray, info: ObservationInfo, instructions: InstructionList,
               termination: TerminationInfo) -> SubtaskDecision:
        """Subtask arguments g_t for observation s_t ([18, 10, 10] uint8), given the termination b_t of the
        subtask in force g_{t-1}."""


class SubtaskPolicy(Protocol):
    # True: act() is a pure function of (obs, subtask), so the node may compute the action for the subtask
    # in force while the meta controller decides, and use it if the meta keeps that subtask.
    deterministic: bool

    def reset(self) -> None:
        """A new episode begins."""

    def termination(self, prev_obs: np.ndarray | None, obs: np.ndarray, prev_action: int | None,
                    subtask: tuple[int, int]) -> tuple[float, bool]:
        """(probability, terminated) that `subtask` is finished in `obs`, reached from `prev_obs` by
        `prev_action` (None at an episode's first step)."""

    def act(self, prev_obs: np.ndarray | None, obs: np.ndarray,
            subtask: tuple[int, int]) -> tuple[int, float, tuple[float, ...]]:
        """(action, its probability, the full distribution or ()) for `subtask` in `obs` (`prev_obs`: the
        step before, None at an episode's first step)."""


META_POLICIES: dict[str, Callable[[PolicyParams], MetaPolicy]] = {}
SUBTASK_POLICIES: dict[str, Callable[[PolicyParams], SubtaskPolicy]] = {}


def meta_policy(name: str):
    def register(factory):
        META_POLICIES[name] = factory
        return factory
    return register


def subtask_policy(name: str):
    def register(factory):
        SUBTASK_POLICIES[name] = factory
        return factory
    return register


def _make(table: dict, kind: str, name: str, values: dict | None):
    try:
        factory = table[name]
    except KeyError:
        raise PolicyError(f"unknown {kind} policy {name!r} (known: {', '.join(sorted(table))})") from None
    return factory(PolicyParams(name, dict(values or {})))


def make_meta_policy(name: str, values: dict | None = None) -> MetaPolicy:
    return _make(META_POLICIES, "meta controller", name, values)


def make_subtask_policy(name: str, values: dict | None = None) -> SubtaskPolicy:
    return _make(SUBTASK_POLICIES, "subtask controller", name, values)


# ---------------------------------------------------------------- scripted meta controller
def _as_bool(value) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("1", "true", "yes", "on")
    return bool(value)


class ScriptedMeta:
    """Follows the list: the current instruction's subtask ([pick_up, X] for 'Pick up all X'); with
    `enemy_radius` it pre-empts with [transform, enemy] as the Near-Optimal expert does."""
    uses_termination = False

    def __init__(self, enemy_radius: int | None, min_steps_left: int = NEAR_OPTIMAL_MIN_STEPS_LEFT):
        self.enemy_radius = enemy_radius
        self.min_steps_left = min_steps_left
        self._last: tuple[int, int] | None = None
        self._pointer = 0

    def reset(self, instructions: InstructionList) -> None:
        self._last, self._pointer = None, 0

    def decide(self, obs, info, instructions, termination) -> SubtaskDecision:
        n = len(instructions)
        pointer = min(info.current_instruction, n - 1)
        verb, target = scripted_subtasks(
            obs[None], instructions.kinds[pointer:pointer + 1], instructions.objects[pointer:pointer + 1],
            self.enemy_radius, np.array([instructions.max_steps - info.step]), self.min_steps_left)
        subtask = (int(verb[0]), int(target[0]))
        update = subtask != self._last
        shift = int(shift_towards(self._pointer, pointer))
        self._last, self._pointer = subtask, pointer
        return SubtaskDecision(verb=subtask[0], target=subtask[1], pointer=pointer, update=update,
                               update_probability=1.0 if update else 0.0, shift=shift,
                               instruction_text=instructions.texts[pointer])


@meta_policy("scripted")
def _scripted(params: PolicyParams) -> MetaPolicy:
    aware = _as_bool(params.get("enemy_aware", True))
    radius = int(params.get("enemy_radius", NEAR_OPTIMAL_ENEMY_RADIUS))
    return ScriptedMeta(radius if aware else None,
                        int(params.get("min_steps_left", NEAR_OPTIMAL_MIN_STEPS_LEFT)))


# ---------------------------------------------------------------- subtask expert
_ONE = np.ones(1, dtype=np.int64)


class ExpertSubtask:
    """Shortest-path actions for the subtask; the termination oracle (probability 0 or 1)."""
    deterministic = True

    def reset(self) -> None:
        pass

    def termination(self, prev_obs, obs, prev_action, subtask) -> tuple[float, bool]:
        if prev_obs is None or prev_action is None:
            return 0.0, False
        visited, picked, transformed = events_from_observations(prev_obs[None], obs[None], _ONE * prev_action)
        done = bool(subtask_done(_ONE * subtask[0], _ONE * subtask[1], visited, picked, transformed)[0])
        return (1.0 if done else 0.0), done

    def act(self, prev_obs, obs, subtask) -> tuple[int, float, tuple[float, ...]]:
        action, _ = subtask_expert(obs[None], _ONE * subtask[0], _ONE * subtask[1])
        return int(action[0]), 1.0, ()


@subtask_policy("expert")
def _expert(params: PolicyParams) -> SubtaskPolicy:
    return ExpertSubtask()


# ---------------------------------------------------------------- learned subtask controller
class LearnedSubtask:
    """A trained hcrl_ros.agents.SubtaskController: the subtask controller's half of
    hcrl_ros.agents.hierarchical's step at batch size 1 (termination b_t = [beta >= 0.5], an action sampled
    from pi), on the last two observations (an episode's first step repeats its observation, as in
    training). One forward pass per (observations, subtask), shared by termination and action when the meta
    keeps the subtask."""
    deterministic = False

    def __init__(self, model, seed: int = 0, precision: str = "fp32"):
        import torch

        self.torch = torch
        self.model = model.eval()
        self.precision = precision  # hcrl_ros/training/precision.py
        self.generator = torch.Generator().manual_seed(seed)
        self._cache = None  # (prev_obs, obs, subtask, output) of the last forward pass

    def reset(self) -> None:
        self._cache = None

    def _forward(self, prev_obs, obs, subtask):
        c = self._cache
        if c is not None and c[0] is prev_obs and c[1] is obs and c[2] == subtask:
            return c[3]
        torch = self.torch
        prev = obs if prev_obs is None else prev_obs
        with torch.no_grad(), autocast(self.precision):  # np.array: writable copies (buffers are read-only)
            out = self.model((torch.from_numpy(np.array(prev[None])), torch.from_numpy(np.array(obs[None]))),
                             torch.tensor([subtask[0]]), torch.tensor([subtask[1]]))
        self._cache = (prev_obs, obs, subtask, out)
        return out

    def termination(self, prev_obs, obs, prev_action, subtask) -> tuple[float, bool]:
        out = self._forward(prev_obs, obs, subtask)
        return float(out.termination_prob[0]), bool(out.termination_logit[0] >= 0)

    def act(self, prev_obs, obs, subtask) -> tuple[int, float, tuple[float, ...]]:
        from hcrl_ros.agents.hierarchical import sample_action

        logits = self._forward(prev_obs, obs, subtask).logits.float()
        action = int(sample_action(logits, self.generator)[0])
        probs = logits[0].softmax(-1)
        return action, float(probs[action]), tuple(float(x) for x in probs)


@subtask_policy("learned")
def _learned_subtask(params: PolicyParams) -> SubtaskPolicy:
    """policy:=learned checkpoint:=PATH (a SubtaskController checkpoint, e.g. from `hcrl train-subtask`)."""
    path = params.require("checkpoint")
    import torch

    from hcrl_ros.agents.subtask_controller import SubtaskController

    torch.set_num_threads(1)  # docs/design.md §6: one thread per process
    try:
        return LearnedSubtask(SubtaskController.load(path), seed=int(params.get("seed", 0)),
                              precision=params.get("precision", "auto"))
    except ValueError as err:  # CheckpointError names the file and what is wrong with it
        raise PolicyError(f"policy 'learned': {err}") from None


# ---------------------------------------------------------------- learned meta controller
class LearnedMeta:
    """A trained hcrl_ros.agents.MetaController (greedy decisions): the meta controller's half of
    hcrl_ros.agents.hierarchical's step at batch size 1, memory from the instruction list, pointer and update
    decision carried across steps, the subtask controller's termination as b_t (1 where no subtask is in
    force: an episode's first step)."""
    uses_termination = True

    def __init__(self, model, precision: str = "fp32"):
        import torch

        self.torch = torch
        self.model = model.eval()
        self.precision = precision  # hcrl_ros/training/precision.py
        self.state = self.memory = self.mask = None

    def reset(self, instructions: InstructionList) -> None:
        torch = self.torch
        pairs = np.zeros((1, max(self.model.config.max_instructions, len(instructions)), 2), dtype=np.int64)
        pairs[0, : len(instructions), 0] = instructions.kinds
        pairs[0, : len(instructions), 1] = instructions.objects
        with torch.no_grad(), autocast(self.precision):
            self.memory, self.mask = self.model.encode_instructions(pairs, np.array([len(instructions)]))
        self.state = self.model.initial_state(1, pairs.shape[1])

    def decide(self, obs, info, instructions, termination) -> SubtaskDecision:
        from hcrl_ros.agents.hierarchical import meta_decision, subtask_decision

        torch = self.torch
        if self.state is None:
            self.reset(instructions)
        b = torch.tensor([termination.terminated or not termination.in_force])
        with torch.no_grad(), autocast(self.precision):
            out, decision, self.state = meta_decision(self.model, torch.from_numpy(np.array(obs[None])), b,
                                                      self.state, self.memory, self.mask, greedy=True)
        return subtask_decision(out, decision, self.state, 0, instructions.texts)


@meta_policy("learned")
def _learned_meta(params: PolicyParams) -> MetaPolicy:
    """policy:=learned checkpoint:=PATH (a MetaController checkpoint, e.g. from `hcrl train-meta`)."""
    path = params.require("checkpoint")
    import torch

    from hcrl_ros.agents.meta_controller import MetaController

    torch.set_num_threads(1)
    try:
        return LearnedMeta(MetaController.load(path), precision=params.get("precision", "auto"))
    except ValueError as err:
        raise PolicyError(f"policy 'learned': {err}") from None
