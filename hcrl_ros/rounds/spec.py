"""What the ids of a world's round messages name, and the values the controllers act on that are not plain
protocol dataclasses: a 3D observation, and the error of a message a party must not act on.

The Observation's `world` fixes what the ids mean (docs/design.md §8): a `WorldSpec` (SPEC_2D for "original",
"forgiving" and "" (messages from before the field existed), SPEC_3D for "3d") gives the target names (2D
objects or 3D colours) and the action names.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hcrl_ros.world.objects import ACTIONS, OBJECTS, VERBS
from hcrl_ros.world3d import blocks as B3


@dataclass(frozen=True)
class WorldSpec:
    """What the ids of a world's round messages name: targets (SubtaskArguments / Termination.target,
    InstructionList.objects) and actions (Action.action)."""
    name: str
    targets: tuple[str, ...]
    actions: tuple[str, ...]


SPEC_2D = WorldSpec("2d", OBJECTS, ACTIONS)
SPEC_3D = WorldSpec("3d", B3.COLOURS, B3.ACTIONS)
WORLD_3D = "3d"


def subtask_text(verb: int, target: int, spec: WorldSpec = SPEC_2D) -> str:
    """'[pick_up, milk]' (2D) or '[pick_up, red]' (3D), for logs."""
    return f"[{VERBS[verb]}, {spec.targets[target]}]"


def world_spec(world: str) -> WorldSpec:
    """The WorldSpec of an Observation's `world` ("" is the 2D world: messages and bags from before the field)."""
    if world in ("", "original", "forgiving"):
        return SPEC_2D
    if world == WORLD_3D:
        return SPEC_3D
    shown = world if len(world) <= 40 else f"{world[:40]}... ({len(world)} characters)"
    raise Rejected(f"observation world {shown!r} unknown (known: original, forgiving, 3d)")


@dataclass(frozen=True)
class Observation3D:
    """A 3D Observation as the controllers use it: the top-down grid [9, 12, 12] (read-only view of the
    message), the map (cell codes, world3d/blocks.py) and pose it encodes, and the first-person image
    [3, 64, 64] uint8 (for an image policy; the experts plan on the map)."""
    grid: np.ndarray
    cells: np.ndarray
    agent: np.ndarray  # (row, column)
    yaw: int
    pitch: int
    camera: np.ndarray


class Rejected(ValueError):
    """A message that a node must not act on; str() is the one-line reason."""
