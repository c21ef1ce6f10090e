"""The controllers' communication as plain values (paper section 3; docs/design.md §2).

One step: the env shows the observation s_t with its ObservationInfo (and, once per episode, the
InstructionList); the subtask controller says whether the subtask in force g_{t-1} has ended (a Termination);
the meta controller answers with the subtask g_t = (verb, target) and the state of its instruction pointer (a
SubtaskDecision); the subtask controller then acts. Agents, trainers and the ROS nodes all use these names;
`hcrl_ros.ros.convert` maps them to and from the hcrl_msgs messages. No torch, no rclpy.

Names used for one concept everywhere:
    target               the subtask's object argument g^(2) (its verb is g^(1))
    pointer              the meta controller's instruction pointer: a distribution over the list's slots
                         (MetaState.pointer); on the wire and in a SubtaskDecision its argmax slot, with the
                         distribution beside it (pointer_distribution)
    current_instruction  the world's index of the instruction to be done next (what the pointer should track)
    update               the meta controller's update decision c_t, with update_probability sigma(phi_update)
    shift                the pointer's move, one of SHIFTS; models index it as shift + 1
    in_force             whether a subtask is in force (False at an episode's first step, before any decision)
    run_id               the env node's run: ID_HEX_DIGITS random hex digits drawn at its start (new_run_id)
    digest               an instruction list's digest (instructions_digest); an episode's observations carry
                         it with the run_id, which binds the episode to its list (docs/design.md §2)
"""
from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hcrl_ros.world.tasks import Instruction

SHIFTS = (-1, 0, 1)  # back, stay, forward: the pointer's moves (Eq. 7), index = shift + 1


def shift_towards(slot, wanted_slot):
    """The shift (of SHIFTS) that moves a pointer at `slot` towards `wanted_slot` (ints or arrays)."""
    if isinstance(slot, int) and isinstance(wanted_slot, int):  # a node's one pointer: no array round trip
        return max(-1, min(1, wanted_slot - slot))
    return np.clip(np.asarray(wanted_slot) - np.asarray(slot), -1, 1)


ID_HEX_DIGITS = 16  # length of a run id and of an instruction list's digest
_HEX = frozenset("0123456789abcdef")


def new_run_id() -> str:
    """A fresh run id: ID_HEX_DIGITS random lowercase hex digits."""
    return secrets.token_hex(ID_HEX_DIGITS // 2)


def is_hex_id(text: str) -> bool:
    """Whether `text` has the form of a run id or digest (ID_HEX_DIGITS lowercase hex digits)."""
    return len(text) == ID_HEX_DIGITS and set(text) <= _HEX


def instructions_digest(split: str, kinds, objects, texts, max_steps: int) -> str:
    """The first ID_HEX_DIGITS hex digits of the SHA-256 of an instruction list's canonical encoding: compact
    JSON of [split, kinds, objects, texts, max_steps] (ints, UTF-8 strings), the same in every process."""
    canonical = json.dumps([str(split), [int(k) for k in kinds], [int(o) for o in objects],
                            [str(t) for t in texts], int(max_steps)], ensure_ascii=False, separators=(",", ":"))
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()[:ID_HEX_DIGITS]


@dataclass
class ObservationInfo:
    """What the env says about s_t beside the grid (the Observation message's scalar fields)."""
    episode: int
    step: int
    map_size: int
    agent_row: int
    agent_col: int
    reward: float
    episode_return: float
    done: bool
    success: bool
    instructions_completed: int
    num_instructions: int
    current_instruction: int
    current_instruction_text: str
    run_id: str = ""               # the env node's run
    instructions_digest: str = ""  # the digest of the episode's InstructionList


@dataclass(frozen=True)
class InstructionList:
    """An episode's instruction list, as the env publishes it once per episode."""
    episode: int
    split: str
    kinds: np.ndarray    # int64 [n]
    objects: np.ndarray  # int64 [n]
    texts: tuple[str, ...]
    max_steps: int
    run_id: str = ""     # the env node's run that published it

    def __len__(self):
        return len(self.kinds)

    @cached_property
    def digest(self) -> str:
        return instructions_digest(self.split, self.kinds, self.objects, self.texts, self.max_steps)

    @property
    def instructions(self) -> list[Instruction]:
        return [Instruction(int(k), int(o)) for k, o in zip(self.kinds, self.objects)]


@dataclass(frozen=True)
class TerminationInfo:
    """The subtask controller's beta(s_{t-1}, s_t; g_{t-1}) for the subtask in force."""
    episode: int
    step: int
    verb: int | None  # None (and target None) when no subtask is in force: an episode's first step
    target: int | None
    probability: float
    terminated: bool

    @property
    def in_force(self) -> bool:
        return self.verb is not None


@dataclass(frozen=True)
class SubtaskDecision:
    """What a meta controller decides at one step (the SubtaskArguments message's content)."""
    verb: int
    target: int
    pointer: int = -1                             # the slot pointed at (-1: none)
    update: bool = True
    update_probability: float = 1.0
    shift: int = 0                                # one of SHIFTS
    instruction_text: str = ""                    # the text of the instruction at the pointer
    pointer_distribution: tuple[float, ...] = ()  # over the list's slots; () for a scripted controller
