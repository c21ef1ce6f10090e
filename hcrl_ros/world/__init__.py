"""The instruction-execution grid world (NumPy only): vocabulary, task splits, generation, the batched world,
hand-coded experts, text rendering, and a Gymnasium env.

Importing this package needs only NumPy. The Gymnasium env (`InstructionGridEnv`, id
`hcrl_ros/InstructionGrid-v0`) is imported on first use of that name, and the id is registered with
Gymnasium when `hcrl_ros.world.gym_env` is imported, or at once if Gymnasium is already imported;
`gymnasium.make("hcrl_ros.world.gym_env:hcrl_ros/InstructionGrid-v0")` works in any import order.
"""
from __future__ import annotations

from .ansi import parse_layout, render_ansi, render_observation
from .experts import AGENTS, ExpertAgent, cost_to_go, events_from_observations, scripted_subtasks, subtask_expert
from .generation import Episodes, generate, required_objects
from .objects import ACTIONS, CHANNELS, OBJECT_ID, OBJECTS, TRANSFORMS, VERBS
from .tasks import (
    ALL_INSTRUCTIONS, ALL_SUBTASKS, INSTRUCTION_KINDS, MAX_INSTRUCTIONS, SEEN_INSTRUCTIONS, SEEN_SUBTASKS, SPLITS,
    UNSEEN_INSTRUCTIONS, UNSEEN_SUBTASKS, VALIDATION_INSTRUCTIONS, VALIDATION_SUBTASKS, Instruction, Split,
    get_split, parse_instruction, parse_instruction_list,
)
from .gym_registration import gym_env_hooks
from .world import BatchedWorld, StepInfo, WorldConfig, subtask_done

ENV_ID = "hcrl_ros/InstructionGrid-v0"
register_envs, __getattr__ = gym_env_hooks(ENV_ID, "hcrl_ros.world.gym_env", "InstructionGridEnv")

__all__ = [
    "ACTIONS", "AGENTS", "ALL_INSTRUCTIONS", "ALL_SUBTASKS", "BatchedWorld", "CHANNELS", "ENV_ID", "Episodes",
    "ExpertAgent", "INSTRUCTION_KINDS", "Instruction", "InstructionGridEnv", "MAX_INSTRUCTIONS", "OBJECTS",
    "OBJECT_ID", "SEEN_INSTRUCTIONS", "SEEN_SUBTASKS", "SPLITS", "Split", "StepInfo", "TRANSFORMS",
    "UNSEEN_INSTRUCTIONS", "UNSEEN_SUBTASKS", "VALIDATION_INSTRUCTIONS", "VALIDATION_SUBTASKS", "VERBS",
    "WorldConfig", "cost_to_go", "events_from_observations", "generate", "get_split", "parse_instruction",
    "parse_instruction_list", "parse_layout", "register_envs", "render_ansi", "render_observation",
    "required_objects", "scripted_subtasks", "subtask_done", "subtask_expert",
]
