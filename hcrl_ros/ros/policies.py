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

`PolicyParams` holds the node's policy parameters (`checkpoint`, `enemy_aware`, `seed`, ...) and the world
of the observations it is for (`world`: a node makes one policy per world it is shown, from the
Observation's `world`); a factory reads what it needs and raises PolicyError (a ValueError) with a clear
message when something is missing, or when it has nothing for that world.

In the 3D world (docs/design.md §8) a policy's observation is a convert.Observation3D (top-down grid, map,
pose, first-person image), the targets are colours and the actions world3d's; the scripted and expert
policies run world3d/experts.py's GreenInterrupt and SubtaskPlanner at batch size 1. No learned 3D policy
exists yet.

Registered now:
  meta     scripted  follows the instruction list (the current instruction index comes from the
                     Observation), with enemy_aware=true interrupting for a nearby enemy as the Near-Optimal
                     expert does (experts.scripted_subtasks; 3D: for the green block, GreenInterrupt)
  subtask  expert    actions from experts.subtask_expert; termination from experts.events_from_observations
                     + world.subtask_done, probability 1.0 (the termination oracle); 3D: SubtaskPlanner, and
                     world3d's events_from_states + subtask_done
           learned   a trained SubtaskController (checkpoint:=PATH): sampled actions, its termination signal
  meta     learned   a trained MetaController (checkpoint:=PATH): greedy decisions, as HierarchicalAgent
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from hcrl_ros.protocol import InstructionList, ObservationInfo, SubtaskDecision, TerminationInfo, shift_towards
from hcrl_ros.agents.precision import autocast, resolve_precision
from hcrl_ros.world.experts import (
    NEAR_OPTIMAL_ENEMY_RADIUS, NEAR_OPTIMAL_MIN_STEPS_LEFT, CostToGoCache, events_from_observations,
    scripted_subtasks, subtask_expert,
)
from hcrl_ros.world.world import subtask_done
from hcrl_ros.world3d import world as world3d
from hcrl_ros.world3d.experts import GreenInterrupt, SubtaskPlanner

WORLD_3D = "3d"


class PolicyError(ValueError):
    pass


@dataclass
class PolicyParams:
    """A node's policy parameters by name (values as ROS gives them)."""
    name: str
    values: dict = field(default_factory=dict)
    world: str = "original"  # the Observation's world the policy is for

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

    # Optional, for a policy that is not deterministic: prepare(prev_obs, obs, subtask) does the pure part of
    # act() ahead (no random draw), while the meta controller decides.


# Batched rounds (the env's batch > 1, docs/design.md §2): the 2D policies also answer n episodes at once,
# one forward pass (or one array computation) for all of them. Each episode has a *slot* (a small integer the
# node gives it while the episode runs) that keys what the policy carries across its steps:
#   meta     decide_batch(slots [n], obs [n, 18, 10, 10], infos, lists, terminations, new [n] bool)
#                -> [SubtaskDecision] (new: the episode's first decision; its slot starts afresh)
#   subtask  termination_batch(prev_obs [n], obs [n], prev_action [n] (-1: none), verb [n], target [n]
#                (-1: no subtask in force)) -> (probability [n], terminated [n] bool)
#            act_batch(prev_obs [n], obs [n], verb [n], target [n]) -> (action [n], probability [n],
#                distributions [n, 13] or None)
# (prev_obs: the previous observations, an episode's first step repeating its observation.)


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


def _make(table: dict, kind: str, name: str, values: dict | None, world: str):
    try:
        factory = table[name]
    except KeyError:
        raise PolicyError(f"unknown {kind} policy {name!r} (known: {', '.join(sorted(table))})") from None
    return factory(PolicyParams(name, dict(values or {}), world))


def make_meta_policy(name: str, values: dict | None = None, world: str = "original") -> MetaPolicy:
    return _make(META_POLICIES, "meta controller", name, values, world)


def make_subtask_policy(name: str, values: dict | None = None, world: str = "original") -> SubtaskPolicy:
    return _make(SUBTASK_POLICIES, "subtask controller", name, values, world)


def _no_learned_3d(params: PolicyParams) -> None:
    if params.world == WORLD_3D:
        raise PolicyError(f"policy {params.name!r}: no learned controller of the 3D world exists yet (use the "
                          f"scripted meta controller and the subtask expert there)")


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
        self._slots: dict[int, tuple] = {}  # decide_batch: slot -> (last subtask, pointer)

    def reset(self, instructions: InstructionList) -> None:
        self._last, self._pointer = None, 0

    def decide(self, obs, info, instructions, termination) -> SubtaskDecision:
        pointer = min(info.current_instruction, len(instructions) - 1)
        subtask = self._subtask(obs, info, instructions, pointer)
        d, self._last, self._pointer = _scripted_decision(subtask, pointer, instructions, self._last, self._pointer)
        return d

    def decide_batch(self, slots, obs, infos, lists, terminations, new) -> list[SubtaskDecision]:
        """`decide` for n episodes (2D world), scripted_subtasks once for all; each slot's last decision kept."""
        carried = self._slots
        pointers = [min(info.current_instruction, len(lst) - 1) for info, lst in zip(infos, lists)]
        verb, target = scripted_subtasks(
            obs, np.array([lst.kinds[p] for lst, p in zip(lists, pointers)]),
            np.array([lst.objects[p] for lst, p in zip(lists, pointers)]), self.enemy_radius,
            np.array([lst.max_steps - info.step for lst, info in zip(lists, infos)]), self.min_steps_left)
        out = []
        for k, slot in enumerate(slots):
            last, pointer = (None, 0) if new[k] else carried[slot]
            d, last, pointer = _scripted_decision((int(verb[k]), int(target[k])), pointers[k], lists[k], last,
                                                  pointer)
            carried[slot] = (last, pointer)
            out.append(d)
        return out

    def _subtask(self, obs, info, instructions, pointer: int) -> tuple[int, int]:
        verb, target = scripted_subtasks(
            obs[None], instructions.kinds[pointer:pointer + 1], instructions.objects[pointer:pointer + 1],
            self.enemy_radius, np.array([instructions.max_steps - info.step]), self.min_steps_left)
        return int(verb[0]), int(target[0])


def _scripted_decision(subtask, pointer: int, instructions, last, last_pointer):
    """(SubtaskDecision, last subtask, pointer) of a scripted decision for `subtask` at `pointer`, after the
    episode's previous one (`last`, `last_pointer`)."""
    update = subtask != last
    d = SubtaskDecision(verb=subtask[0], target=subtask[1], pointer=pointer, update=update,
                        update_probability=1.0 if update else 0.0, shift=int(shift_towards(last_pointer, pointer)),
                        instruction_text=instructions.texts[pointer])
    return d, subtask, pointer


class ScriptedMeta3D(ScriptedMeta):
    """The 3D world's: the current instruction's (verb, colour); with `green_aware`, [transform, green] where
    the Near-Optimal expert interrupts (world3d/experts.py GreenInterrupt), from the observation's map."""

    def __init__(self, green_aware: bool):
        super().__init__(None)
        self.interrupt = GreenInterrupt(1) if green_aware else None

    def _subtask(self, obs, info, instructions, pointer: int) -> tuple[int, int]:
        verb, colour = instructions.kinds[pointer:pointer + 1], instructions.objects[pointer:pointer + 1]
        if self.interrupt is not None:
            verb, colour = self.interrupt.choose(obs.cells[None], obs.agent[None], np.array([obs.yaw]),
                                                 np.array([instructions.max_steps - info.step]), verb, colour)
        return int(verb[0]), int(colour[0])


@meta_policy("scripted")
def _scripted(params: PolicyParams) -> MetaPolicy:
    aware = _as_bool(params.get("enemy_aware", True))
    if params.world == WORLD_3D:
        return ScriptedMeta3D(aware)
    radius = int(params.get("enemy_radius", NEAR_OPTIMAL_ENEMY_RADIUS))
    return ScriptedMeta(radius if aware else None,
                        int(params.get("min_steps_left", NEAR_OPTIMAL_MIN_STEPS_LEFT)))


# ---------------------------------------------------------------- subtask expert
_ONE = np.ones(1, dtype=np.int64)


class ExpertSubtask:
    """Shortest-path actions for the subtask; the termination oracle (probability 0 or 1). Its cost-to-go maps
    are cached (an episode's map is fixed and its targets seldom move) and dropped at each episode."""
    deterministic = True

    def __init__(self):
        self.plan = CostToGoCache()
        self.batch_plan = CostToGoCache()  # act_batch's: the batch's episodes' maps, row by row

    def reset(self) -> None:
        self.plan = CostToGoCache()

    def termination(self, prev_obs, obs, prev_action, subtask) -> tuple[float, bool]:
        if prev_obs is None or prev_action is None:
            return 0.0, False
        visited, picked, transformed = events_from_observations(prev_obs[None], obs[None], _ONE * prev_action)
        done = bool(subtask_done(_ONE * subtask[0], _ONE * subtask[1], visited, picked, transformed)[0])
        return (1.0 if done else 0.0), done

    def act(self, prev_obs, obs, subtask) -> tuple[int, float, tuple[float, ...]]:
        action, _ = subtask_expert(obs[None], _ONE * subtask[0], _ONE * subtask[1], self.plan)
        return int(action[0]), 1.0, ()

    def termination_batch(self, prev_obs, obs, prev_action, verb, target):
        visited, picked, transformed = events_from_observations(prev_obs, obs, np.maximum(prev_action, 0))
        done = subtask_done(verb, target, visited, picked, transformed) & (prev_action >= 0) & (verb >= 0)
        return done.astype(np.float64), done

    def act_batch(self, prev_obs, obs, verb, target):
        action, _ = subtask_expert(obs, verb, target, self.batch_plan)
        return action, np.ones(len(action)), None


class ExpertSubtask3D:
    """The 3D world's: SubtaskPlanner's actions from the observation's map and pose; the termination oracle
    (world3d events_from_states + subtask_done) on the last two observations and the action between them."""
    deterministic = True

    def __init__(self):
        self.planner = SubtaskPlanner(1)

    def reset(self) -> None:
        pass

    def termination(self, prev_obs, obs, prev_action, subtask) -> tuple[float, bool]:
        if prev_obs is None or prev_action is None:
            return 0.0, False
        events = world3d.events_from_states(prev_obs.cells[None], prev_obs.agent[None], np.array([prev_obs.yaw]),
                                            _ONE * prev_action, obs.cells[None], obs.agent[None], np.array([obs.yaw]))
        done = bool(world3d.subtask_done(_ONE * subtask[0], _ONE * subtask[1], *events)[0])
        return (1.0 if done else 0.0), done

    def act(self, prev_obs, obs, subtask) -> tuple[int, float, tuple[float, ...]]:
        action = self.planner.act(obs.cells[None], obs.agent[None], np.array([obs.yaw]), _ONE * subtask[0],
                                  _ONE * subtask[1])
        return int(action[0]), 1.0, ()


@subtask_policy("expert")
def _expert(params: PolicyParams) -> SubtaskPolicy:
    return ExpertSubtask3D() if params.world == WORLD_3D else ExpertSubtask()


# ---------------------------------------------------------------- learned subtask controller
class LearnedSubtask:
    """A trained hcrl_ros.agents.SubtaskController: the subtask controller's half of
    hcrl_ros.agents.hierarchical's step at batch size 1 (termination b_t = [beta >= 0.5], an action sampled
    from pi), on the last two observations (an episode's first step repeats its observation, as in
    training). With a separate termination network the termination runs it alone, and the policy's logits
    are computed by `prepare` (the node calls it while the meta controller decides) or at the action; they
    are kept for the last (observations, subtask), so the action for a kept subtask only samples. Inputs go
    through preallocated tensors, under torch.inference_mode; in float32 both passes run as TorchScript traces
    (`_traced`)."""
    deterministic = False

    def __init__(self, model, seed: int = 0, precision: str = "fp32"):
        import torch

        self.torch = torch
        self.model = model.eval()
        self.precision = precision  # hcrl_ros/agents/precision.py
        self.generator = torch.Generator().manual_seed(seed)
        self._prev, self._obs = torch.zeros((1, 18, 10, 10), dtype=torch.uint8), torch.zeros((1, 18, 10, 10),
                                                                                               dtype=torch.uint8)
        self._verb, self._target = torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long)
        self._logits = None  # ((prev_obs, obs, subtask), logits [1, 13] float32) of the last policy pass
        self._policy_pass, self._termination_pass = model.policy_logits, model.termination_logit
        if resolve_precision(precision) == "fp32":  # a trace would fix bf16 autocast's casts in the graph
            example = (self._prev, self._obs), self._verb, self._target
            self._policy_pass = _traced(model, "policy_logits", example)
            if model.config.separate_termination:
                self._termination_pass = _traced(model, "termination_logit", example)

    def reset(self) -> None:
        self._logits = None

    def _inputs(self, prev_obs, obs, subtask):
        """The model's inputs, copied into the preallocated tensors (the grids are read-only message buffers)."""
        self._prev.numpy()[0] = obs if prev_obs is None else prev_obs
        self._obs.numpy()[0] = obs
        self._verb[0], self._target[0] = subtask
        return (self._prev, self._obs), self._verb, self._target

    def termination(self, prev_obs, obs, prev_action, subtask) -> tuple[float, bool]:
        torch, model = self.torch, self.model
        with torch.inference_mode(), autocast(self.precision):
            inputs = self._inputs(prev_obs, obs, subtask)
            if model.config.separate_termination:
                logit = self._termination_pass(*inputs)
            else:  # one pass gives both: keep its logits for the action
                out = model(*inputs)
                logit = out.termination_logit
                self._logits = ((prev_obs, obs, subtask), out.logits.float())
            return float(torch.sigmoid(logit.float())[0]), bool(logit[0] >= 0)

    def prepare(self, prev_obs, obs, subtask) -> None:
        """The policy's logits for `subtask` in `obs`, ahead of act() (a pure computation: no random draw)."""
        self._policy_logits(prev_obs, obs, subtask)

    def _policy_logits(self, prev_obs, obs, subtask):
        if self._logits is not None:
            (p, o, g), logits = self._logits
            if p is prev_obs and o is obs and g == subtask:
                return logits
        with self.torch.inference_mode(), autocast(self.precision):
            logits = self._policy_pass(*self._inputs(prev_obs, obs, subtask)).float()
        self._logits = ((prev_obs, obs, subtask), logits)
        return logits

    def _batch_inputs(self, prev_obs, obs, verb, target):
        torch = self.torch
        return ((torch.from_numpy(np.ascontiguousarray(prev_obs)), torch.from_numpy(np.ascontiguousarray(obs))),
                torch.from_numpy(np.maximum(verb, 0)), torch.from_numpy(np.maximum(target, 0)))

    def termination_batch(self, prev_obs, obs, prev_action, verb, target):
        """One pass of the termination for n episodes (rows without a subtask in force: 0, not terminated)."""
        torch = self.torch
        with torch.inference_mode(), autocast(self.precision):
            logit = self.model.termination_logit(*self._batch_inputs(prev_obs, obs, verb, target)).float()
        in_force = torch.from_numpy(verb >= 0)
        probability = torch.where(in_force, torch.sigmoid(logit), torch.zeros_like(logit))
        return probability.numpy().astype(np.float64), (in_force & (logit >= 0)).numpy()

    def act_batch(self, prev_obs, obs, verb, target):
        """One policy pass for n episodes, actions sampled (as `act`)."""
        from hcrl_ros.agents.hierarchical import sample_action

        torch = self.torch
        with torch.inference_mode(), autocast(self.precision):
            logits = self.model.policy_logits(*self._batch_inputs(prev_obs, obs, verb, target)).float()
        with torch.inference_mode():
            action = sample_action(logits, self.generator)
            probs = logits.softmax(-1)
            chosen = probs.gather(1, action[:, None])[:, 0]
        return action.numpy(), chosen.numpy().astype(np.float64), probs.numpy()

    def act(self, prev_obs, obs, subtask) -> tuple[int, float, tuple[float, ...]]:
        from hcrl_ros.agents.hierarchical import sample_action

        logits = self._policy_logits(prev_obs, obs, subtask)
        with self.torch.inference_mode():
            action = int(sample_action(logits, self.generator)[0])
            probs = logits[0].softmax(-1).tolist()
        return action, probs[action], tuple(probs)


def _traced(model, method: str, example):
    """model.method(obs_pair, verb, target) as a TorchScript trace with the same signature: at batch one on
    this CPU, ~30% less time per pass than eager (docs/design.md §4). Its only branches are on shapes (batch
    one, 18 channels: what the nodes always pass), so the trace is the method for every such input."""
    import warnings

    import torch

    class Pass(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, prev, obs, verb, target):
            return getattr(self.model, method)((prev, obs), verb, target)

    (prev, obs), verb, target = example
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # the shape checks, constant here
        traced = torch.jit.trace(Pass().eval(), (prev, obs, verb, target), check_trace=False)
        for _ in range(3):  # the profiling executor optimises the graph on its first calls
            traced(prev, obs, verb, target)
    return lambda obs_pair, v, g: traced(obs_pair[0], obs_pair[1], v, g)


@subtask_policy("learned")
def _learned_subtask(params: PolicyParams) -> SubtaskPolicy:
    """policy:=learned checkpoint:=PATH (a SubtaskController checkpoint, e.g. from `hcrl train-subtask`)."""
    _no_learned_3d(params)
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
        self.precision = precision  # hcrl_ros/agents/precision.py
        self.state = self.memory = self.mask = None
        self._obs = torch.zeros((1, 18, 10, 10), dtype=torch.uint8)  # preallocated input (docs/design.md §4)
        self._termination = torch.zeros(1, dtype=torch.bool)

    def reset(self, instructions: InstructionList) -> None:
        torch = self.torch
        pairs = np.zeros((1, max(self.model.config.max_instructions, len(instructions)), 2), dtype=np.int64)
        pairs[0, : len(instructions), 0] = instructions.kinds
        pairs[0, : len(instructions), 1] = instructions.objects
        with torch.inference_mode(), autocast(self.precision):
            self.memory, self.mask = self.model.encode_instructions(pairs, np.array([len(instructions)]))
        self.state = self.model.initial_state(1, pairs.shape[1])

    def decide(self, obs, info, instructions, termination) -> SubtaskDecision:
        from hcrl_ros.agents.hierarchical import meta_decision, subtask_decision

        torch = self.torch
        if self.state is None:
            self.reset(instructions)
        self._termination[0] = termination.terminated or not termination.in_force
        self._obs.numpy()[0] = obs
        with torch.inference_mode(), autocast(self.precision):
            out, decision, self.state = meta_decision(self.model, self._obs, self._termination,
                                                      self.state, self.memory, self.mask, greedy=True)
        return subtask_decision(out, decision, self.state, 0, instructions.texts)

    def decide_batch(self, slots, obs, infos, lists, terminations, new) -> list[SubtaskDecision]:
        """`decide` for n episodes in one pass: each slot's memory, mask and MetaState rows kept between calls
        (a new episode's rows encoded from its list), gathered for the pass and written back."""
        from hcrl_ros.agents.hierarchical import meta_decision, subtask_decision

        torch, model = self.torch, self.model
        slots_t = torch.as_tensor(np.asarray(slots, dtype=np.int64))
        width = max([model.config.max_instructions] + [len(lst) for lst in lists])
        self._grow_slots(int(max(slots)) + 1, width)
        with torch.inference_mode(), autocast(self.precision):
            fresh = [k for k in range(len(slots)) if new[k]]
            if fresh:
                pairs = np.zeros((len(fresh), self._slot_memory.shape[1], 2), dtype=np.int64)
                for j, k in enumerate(fresh):
                    pairs[j, : len(lists[k]), 0], pairs[j, : len(lists[k]), 1] = lists[k].kinds, lists[k].objects
                memory, mask = model.encode_instructions(pairs, np.array([len(lists[k]) for k in fresh]))
                rows = slots_t[fresh]
                self._slot_memory[rows], self._slot_mask[rows] = memory.float(), mask
                self._slot_state = model.reset_rows(self._slot_state, rows)
            state = type(self._slot_state)(*(x[slots_t] for x in self._slot_state))
            termination = torch.tensor([t.terminated or not t.in_force for t in terminations])
            out, decision, nxt = meta_decision(model, torch.from_numpy(np.ascontiguousarray(obs)), termination, state,
                                               self._slot_memory[slots_t], self._slot_mask[slots_t], greedy=True)
            for whole, part in zip(self._slot_state, nxt):
                whole[slots_t] = part.to(whole.dtype)
        return [subtask_decision(out, decision, nxt, k, lists[k].texts) for k in range(len(slots))]

    def _grow_slots(self, count: int, width: int) -> None:
        """Room for `count` slots of memory `width` wide (widened with empty slots, which the mask hides)."""
        torch, model = self.torch, self.model
        have = getattr(self, "_slot_memory", None)
        if have is not None and have.shape[0] >= count and have.shape[1] >= width:
            return
        n, w = max(count, 0 if have is None else have.shape[0]), max(width, 0 if have is None else have.shape[1])
        memory, mask = torch.zeros(n, w, model.config.word_dim), torch.zeros(n, w)
        state = model.initial_state(n, w)
        if have is not None:
            m, k = have.shape[:2]
            memory[:m, :k], mask[:m, :k] = have, self._slot_mask
            state.pointer[:m] = 0
            state.pointer[:m, :k] = self._slot_state.pointer
            for whole, old in zip(state[1:], self._slot_state[1:]):
                whole[:m] = old
        self._slot_memory, self._slot_mask, self._slot_state = memory, mask, state


@meta_policy("learned")
def _learned_meta(params: PolicyParams) -> MetaPolicy:
    """policy:=learned checkpoint:=PATH (a MetaController checkpoint, e.g. from `hcrl train-meta`)."""
    _no_learned_3d(params)
    path = params.require("checkpoint")
    import torch

    from hcrl_ros.agents.meta_controller import MetaController

    torch.set_num_threads(1)
    try:
        return LearnedMeta(MetaController.load(path), precision=params.get("precision", "auto"))
    except ValueError as err:
        raise PolicyError(f"policy 'learned': {err}") from None
