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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcrl_ros.world.tasks import Instruction

SHIFTS = (-1, 0, 1)  # back, stay, forward: the pointer's moves (Eq. 7), index = shift + 1


def shift_towards(slot, wanted_slot):
    """The shift (of SHIFTS) that moves a pointer at `slot` towards `wanted_slot` (ints or arrays)."""
    return np.clip(np.asarray(wanted_slot) - np.asarray(slot), -1, 1)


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


@dataclass(frozen=True)
class InstructionList:
    """An episode's instruction list, as the env publishes it once per episode."""
    episode: int
    split: str
    kinds: np.ndarray    # int64 [n]
    objects: np.ndarray  # int64 [n]
    texts: tuple[str, ...]
    max_steps: int

    def __len__(self):
        return len(self.kinds)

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
