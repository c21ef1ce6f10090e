"""The controllers' policies, looked up by the nodes' `policy` parameter: a small registry.

A meta-controller policy decides subtask arguments from (observation, instruction list, termination of the
subtask in force); a subtask-controller policy gives the termination of the subtask in force and an action
for a subtask. Both see NumPy arrays and plain values, never messages, so the same objects run in-process
(tests, benchmarks) and in the nodes. A meta policy decides for a batch of episodes (one, for the single
protocol); a subtask policy answers one episode (`termination`, `act`) or a batch (`termination_batch`,
`act_batch`).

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
from hcrl_ros.device import resolve_device
from hcrl_ros.precision import autocast, resolve_precision
from hcrl_ros.rounds.spec import Rejected, world_spec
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

    def decide(self, slots: list[int], observations: list, infos: list[ObservationInfo],
               lists: list[InstructionList], terminations: list[TerminationInfo],
               new: np.ndarray) -> list[SubtaskDecision]:
        """Subtask arguments g_t for n episodes: slot k's observation s_t ([18, 10, 10] uint8 in 2D, an
        Observation3D in 3D), given the termination b_t of the subtask in force g_{t-1}. A slot keys what the
        policy carries across an episode's steps (the round core gives each episode in flight one);
        new [n] bool marks an episode's first decision (its slot starts afresh)."""


class SubtaskPolicy(Protocol):
    """Answers n episodes at once (one, for the single protocol): one forward pass or one array computation
    for all. prev_obs / obs: lists of n observations (an episode's first step repeats its observation);
    verb, target [n] int64 (-1: no subtask in force); prev_action [n] int64 (-1: none)."""
    # True: act() is a pure function of (obs, subtask), so the node may compute the action for the subtask
    # in force while the meta controller decides, and use it if the meta keeps that subtask.
    deterministic: bool

    def termination(self, prev_obs: list, obs: list, prev_action: np.ndarray, verb: np.ndarray,
                    target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(probability [n] float64, terminated [n] bool) that each subtask in force is finished in `obs`,
        reached from `prev_obs` by `prev_action` (rows without a subtask in force: 0, False)."""

    def act(self, prev_obs: list, obs: list, verb: np.ndarray,
            target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(action [n], its probability [n] float64, the distributions [n, actions] or None)."""

    # Optional, for a policy that is not deterministic: prepare(prev_obs, obs, verb, target) does the pure
    # part of act() ahead (no random draw), while the meta controller decides.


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


class WorldPolicies:
    """A controller's policy for each world of the observations it follows (Observation.world): made by
    `make(world)` on the first observation of that world (the 2D one at once, so that a bad parameter stops
    the node at its start); a world it has none for (a learned policy in the 3D world) rejects the observation
    with the policy's reason."""

    def __init__(self, make: Callable[[str], object]):
        self.make = make
        self._made: dict[str, object] = {}
        self.get("original")

    def get(self, world: str):
        family = world_spec(world).name
        if family not in self._made:
            try:
                self._made[family] = self.make(world)
            except ValueError as err:  # PolicyError, or a checkpoint's error
                if not self._made:
                    raise  # at start: the node's parameters are wrong
                self._made[family] = Rejected(str(err))
        policy = self._made[family]
        if isinstance(policy, Rejected):
            raise policy
        return policy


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
        self._slots: dict[int, tuple] = {}  # slot -> (last subtask, pointer)

    def decide(self, slots, observations, infos, lists, terminations, new) -> list[SubtaskDecision]:
        pointers = [min(info.current_instruction, len(lst) - 1) for info, lst in zip(infos, lists)]
        subtasks = self._subtasks(slots, observations, infos, lists, pointers)
        out = []
        for k, slot in enumerate(slots):
            last, pointer = (None, 0) if new[k] else self._slots[slot]
            d, last, pointer = _scripted_decision(subtasks[k], pointers[k], lists[k], last, pointer)
            self._slots[slot] = (last, pointer)
            out.append(d)
        return out

    def _subtasks(self, slots, observations, infos, lists, pointers) -> list[tuple[int, int]]:
        """The subtask of each episode's current instruction, or the enemy to transform first (one
        scripted_subtasks for all)."""
        verb, target = scripted_subtasks(
            np.stack(observations), np.array([lst.kinds[p] for lst, p in zip(lists, pointers)]),
            np.array([lst.objects[p] for lst, p in zip(lists, pointers)]), self.enemy_radius,
            np.array([lst.max_steps - info.step for lst, info in zip(lists, infos)]), self.min_steps_left)
        return list(zip(verb.tolist(), target.tolist()))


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
    the Near-Optimal expert interrupts (world3d/experts.py GreenInterrupt, one per slot: it keeps the slot's
    planned map), from the observation's map."""

    def __init__(self, green_aware: bool):
        super().__init__(None)
        self.green_aware = green_aware
        self._interrupts: dict[int, GreenInterrupt] = {}

    def _subtasks(self, slots, observations, infos, lists, pointers) -> list[tuple[int, int]]:
        out = []
        for slot, obs, info, lst, p in zip(slots, observations, infos, lists, pointers):
            verb, colour = lst.kinds[p:p + 1], lst.objects[p:p + 1]
            if self.green_aware:
                interrupt = self._interrupts.setdefault(slot, GreenInterrupt(1))
                verb, colour = interrupt.choose(obs.cells[None], obs.agent[None], np.array([obs.yaw]),
                                                np.array([lst.max_steps - info.step]), verb, colour)
            out.append((int(verb[0]), int(colour[0])))
        return out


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
    are cached (an episode's map is fixed and its targets seldom move; the cache is exact and bounded)."""
    deterministic = True

    def __init__(self):
        self.plan = CostToGoCache()

    def termination(self, prev_obs, obs, prev_action, verb, target):
        visited, picked, transformed = events_from_observations(np.stack(prev_obs), np.stack(obs),
                                                                np.maximum(prev_action, 0))
        done = subtask_done(verb, target, visited, picked, transformed) & (prev_action >= 0) & (verb >= 0)
        return done.astype(np.float64), done

    def act(self, prev_obs, obs, verb, target):
        action, _ = subtask_expert(np.stack(obs), verb, target, self.plan)
        return action, np.ones(len(action)), None


class ExpertSubtask3D:
    """The 3D world's: SubtaskPlanner's actions from the observation's map and pose; the termination oracle
    (world3d events_from_states + subtask_done) on the last two observations and the action between them."""
    deterministic = True

    def __init__(self):
        self.planner = SubtaskPlanner(1)

    def termination(self, prev_obs, obs, prev_action, verb, target):
        done = np.zeros(len(obs), dtype=bool)
        for k, (p, o) in enumerate(zip(prev_obs, obs)):
            if prev_action[k] < 0 or verb[k] < 0:
                continue
            events = world3d.events_from_states(p.cells[None], p.agent[None], np.array([p.yaw]),
                                                prev_action[k:k + 1], o.cells[None], o.agent[None], np.array([o.yaw]))
            done[k] = world3d.subtask_done(verb[k:k + 1], target[k:k + 1], *events)[0]
        return done.astype(np.float64), done

    def act(self, prev_obs, obs, verb, target):
        action = np.array([self.planner.act(o.cells[None], o.agent[None], np.array([o.yaw]), verb[k:k + 1],
                                            target[k:k + 1])[0] for k, o in enumerate(obs)], dtype=np.int64)
        return action, np.ones(len(action)), None


@subtask_policy("expert")
def _expert(params: PolicyParams) -> SubtaskPolicy:
    return ExpertSubtask3D() if params.world == WORLD_3D else ExpertSubtask()


# ---------------------------------------------------------------- learned subtask controller
class LearnedSubtask:
    """A trained hcrl_ros.agents.SubtaskController: the subtask controller's half of
    hcrl_ros.agents.hierarchical's step (termination b_t = [beta >= 0.5], an action sampled from pi), on the
    last two observations (an episode's first step repeats its observation, as in training). With a separate
    termination network the termination runs it alone, and the policy's logits are computed by `prepare` (the
    node calls it while the meta controller decides) or at the action; they are kept for the last inputs, so
    the action for a kept subtask only samples. A single episode (n = 1, the single protocol) goes through
    preallocated tensors and, in float32, TorchScript traces (`_traced`); n > 1 through one eager pass."""
    deterministic = False

    def __init__(self, model, seed: int = 0, precision: str = "fp32"):
        import torch

        from hcrl_ros.agents.placement import device_of

        self.torch = torch
        self.model = model.eval()
        self.device = device_of(model)
        self.precision = precision  # hcrl_ros/precision.py
        self.generator = torch.Generator().manual_seed(seed)  # a CPU stream: draws are made on the CPU
        self._prev, self._obs = (torch.zeros((1, 18, 10, 10), dtype=torch.uint8),
                                 torch.zeros((1, 18, 10, 10), dtype=torch.uint8))
        self._verb, self._target = torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long)
        self._logits = None  # (inputs' identity, logits [n, 13] float32) of the last policy pass
        self._policy_pass, self._termination_pass = model.policy_logits, model.termination_logit
        if resolve_precision(precision, self.device.type) == "fp32":  # a trace would fix bf16 casts in the graph
            example = tuple(x.to(self.device) for x in (self._prev, self._obs)), self._verb.to(self.device), \
                self._target.to(self.device)
            self._policy_pass = _traced(model, "policy_logits", example)
            if model.config.separate_termination:
                self._termination_pass = _traced(model, "termination_logit", example)

    def _inputs(self, prev_obs, obs, verb, target):
        """The model's inputs: for one episode copied into the preallocated tensors (the grids are read-only
        message buffers), for n stacked; rows without a subtask in force ask for subtask 0 (masked after)."""
        torch, device = self.torch, self.device
        if len(obs) == 1:
            self._prev.numpy()[0], self._obs.numpy()[0] = prev_obs[0], obs[0]
            self._verb[0], self._target[0] = max(int(verb[0]), 0), max(int(target[0]), 0)
            inputs = self._prev, self._obs, self._verb, self._target
        else:
            inputs = (torch.from_numpy(np.stack(prev_obs)), torch.from_numpy(np.stack(obs)),
                      torch.from_numpy(np.maximum(verb, 0)), torch.from_numpy(np.maximum(target, 0)))
        prev, current, verb, target = (x.to(device) for x in inputs)  # (on the CPU: the tensors themselves)
        return (prev, current), verb, target

    @staticmethod
    def _identity(prev_obs, obs, verb, target) -> tuple:
        return tuple(map(id, prev_obs)), tuple(map(id, obs)), tuple(verb.tolist()), tuple(target.tolist())

    def termination(self, prev_obs, obs, prev_action, verb, target):
        torch, model = self.torch, self.model
        in_force = verb >= 0
        if not in_force.any():
            return np.zeros(len(obs)), np.zeros(len(obs), dtype=bool)
        with torch.inference_mode(), autocast(self.precision):
            inputs = self._inputs(prev_obs, obs, verb, target)
            if len(obs) == 1 and model.config.separate_termination:
                logit = self._termination_pass(*inputs)
            elif len(obs) == 1:  # one pass gives both: keep its logits for the action
                out = model(*inputs)
                logit = out.termination_logit
                self._logits = (self._identity(prev_obs, obs, verb, target), out.logits.float())
            else:
                logit = model.termination_logit(*inputs)
            logit = logit.float().cpu()
            probability = torch.sigmoid(logit).numpy().astype(np.float64)
        return np.where(in_force, probability, 0.0), in_force & (logit >= 0).numpy()

    def prepare(self, prev_obs, obs, verb, target) -> None:
        """The policy's logits for the subtasks in `obs`, ahead of act() (a pure computation: no random draw)."""
        self._policy_logits(prev_obs, obs, verb, target)

    def _policy_logits(self, prev_obs, obs, verb, target):
        identity = self._identity(prev_obs, obs, verb, target)
        if self._logits is not None and self._logits[0] == identity:
            return self._logits[1]
        policy_pass = self._policy_pass if len(obs) == 1 else self.model.policy_logits
        with self.torch.inference_mode(), autocast(self.precision):
            logits = policy_pass(*self._inputs(prev_obs, obs, verb, target)).float()
        self._logits = (identity, logits)
        return logits

    def act(self, prev_obs, obs, verb, target):
        from hcrl_ros.agents.hierarchical import sample_action

        logits = self._policy_logits(prev_obs, obs, verb, target).cpu()
        with self.torch.inference_mode():
            action = sample_action(logits, self.generator)
            probs = logits.softmax(-1)
            chosen = probs.gather(1, action[:, None])[:, 0]
        return action.numpy(), chosen.numpy().astype(np.float64), probs.numpy()


def _device_and_precision(params: PolicyParams):
    """(torch.device, precision) of a learned policy's `device` and `precision` parameters (the precision rule
    follows the device: hcrl_ros/precision.py); PolicyError with the reason when either cannot be had."""
    try:
        device, _ = resolve_device(params.get("device", "auto"))
        return device, resolve_precision(params.get("precision", "auto"), device.type)
    except ValueError as err:  # DeviceError, or bf16 asked for where it does not apply
        raise PolicyError(f"policy {params.name!r}: {err}") from None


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
    device, precision = _device_and_precision(params)
    try:
        return LearnedSubtask(SubtaskController.load(path, map_location=device).to(device),
                              seed=int(params.get("seed", 0)), precision=precision)
    except ValueError as err:  # CheckpointError names the file and what is wrong with it
        raise PolicyError(f"policy 'learned': {err}") from None


# ---------------------------------------------------------------- learned meta controller
class LearnedMeta:
    """A trained hcrl_ros.agents.MetaController (greedy decisions): the meta controller's half of
    hcrl_ros.agents.hierarchical's step, memory from the instruction list, pointer and update decision carried
    across steps per slot, the subtask controller's termination as b_t (1 where no subtask is in force: an
    episode's first step)."""
    uses_termination = True

    def __init__(self, model, precision: str = "fp32"):
        import torch

        from hcrl_ros.agents.placement import device_of

        self.torch = torch
        self.model = model.eval()
        self.precision = precision  # hcrl_ros/precision.py
        self.device = device_of(model)
        self._slot_memory = None  # [slots, width, word_dim], with _slot_mask and _slot_state: see _grow_slots

    def decide(self, slots, observations, infos, lists, terminations, new) -> list[SubtaskDecision]:
        """One pass for n episodes: each slot's memory, mask and MetaState rows kept between calls (a new
        episode's rows encoded from its list), gathered for the pass and written back."""
        from hcrl_ros.agents.hierarchical import meta_decision, subtask_decision

        torch, model = self.torch, self.model
        device = self.device
        slots_t = torch.as_tensor(np.asarray(slots, dtype=np.int64), device=device)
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
            termination = torch.tensor([t.terminated or not t.in_force for t in terminations], device=device)
            obs = torch.from_numpy(np.stack(observations)).to(device)
            out, decision, nxt = meta_decision(model, obs, termination, state,
                                               self._slot_memory[slots_t], self._slot_mask[slots_t], greedy=True)
            for whole, part in zip(self._slot_state, nxt):
                whole[slots_t] = part.to(whole.dtype)
        return [subtask_decision(out, decision, nxt, k, lists[k].texts) for k in range(len(slots))]

    def _grow_slots(self, count: int, width: int) -> None:
        """Room for `count` slots of memory `width` wide (widened with empty slots, which the mask hides)."""
        torch, model = self.torch, self.model
        have = self._slot_memory
        if have is not None and have.shape[0] >= count and have.shape[1] >= width:
            return
        n, w = max(count, 0 if have is None else have.shape[0]), max(width, 0 if have is None else have.shape[1])
        device = self.device
        memory, mask = torch.zeros(n, w, model.config.word_dim, device=device), torch.zeros(n, w, device=device)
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
    device, precision = _device_and_precision(params)
    try:
        return LearnedMeta(MetaController.load(path, map_location=device).to(device), precision=precision)
    except ValueError as err:
        raise PolicyError(f"policy 'learned': {err}") from None
