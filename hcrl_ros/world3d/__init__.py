"""The 3D first-person block world (paper §6.5; NumPy only): colours and actions, instructions and the
Table 3 splits, generation, the batched world, and the batched renderer with its reference
(docs/design.md §8). A layer beside `world/`, whose rewards and step facts (`StepInfo`) it shares.
"""
from __future__ import annotations

from .blocks import ACTIONS, COLOURS, NUM_ACTIONS, TARGET_COLOURS
from .generation import Episodes3D, generate
from .render import IMAGE_SIZE, BatchRenderer, check_poses, reference_render
from .tasks import (
    ALL_INSTRUCTIONS, SEEN_INSTRUCTIONS, SPLITS, UNSEEN_INSTRUCTIONS, Instruction3D, Split3D, get_split,
    parse_instruction, parse_instruction_list,
)
from .world import BatchedWorld3D, World3DConfig

__all__ = [
    "ACTIONS", "ALL_INSTRUCTIONS", "BatchRenderer", "BatchedWorld3D", "COLOURS", "Episodes3D", "IMAGE_SIZE",
    "Instruction3D", "NUM_ACTIONS", "SEEN_INSTRUCTIONS", "SPLITS", "Split3D", "TARGET_COLOURS",
    "UNSEEN_INSTRUCTIONS", "World3DConfig", "check_poses", "generate", "get_split", "parse_instruction",
    "parse_instruction_list", "reference_render",
]
