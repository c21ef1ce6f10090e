"""The 3D block world's vocabulary as data: colours, cell codes, poses, actions, rewards (docs/design.md §8).

Rewards are the 2D world's (`world/objects.py`), the green block taking the enemy's place.
"""
from __future__ import annotations

import numpy as np

from ..world.objects import ENEMY_TRANSFORM_REWARD, LIST_DONE_REWARD, PICK_UP, STEP_PENALTY, TRANSFORM, VISIT

COLOURS: tuple[str, ...] = ("red", "blue", "green", "yellow", "brown", "purple", "black")
COLOUR_ID: dict[str, int] = {name: i for i, name in enumerate(COLOURS)}
NUM_COLOURS = len(COLOURS)
GREEN, BLACK = COLOUR_ID["green"], COLOUR_ID["black"]
# Instruction targets: every colour but green, the stochastic event (as the enemy is no 2D instruction target).
TARGET_COLOURS: tuple[int, ...] = tuple(i for i in range(NUM_COLOURS) if i != GREEN)

# Cell codes of the map: empty floor, wall, then one code per block colour.
EMPTY, WALL, FIRST_BLOCK = 0, 1, 2
NUM_CELL_CODES = FIRST_BLOCK + NUM_COLOURS

GRID_SIZE = 12  # the map, its outer ring of walls included (10 x 10 inside)

# Yaw 0..3 clockwise from north; (row, column) step of each. Pitch levels -1, 0, +1 (45 degrees each).
YAW_OFFSETS = np.array([(-1, 0), (0, 1), (1, 0), (0, -1)], dtype=np.int64)
NUM_YAWS = 4
PITCHES: tuple[int, ...] = (-1, 0, 1)
PITCH_DEGREES = 45.0

ACTIONS: tuple[str, ...] = (
    "no_op", "look_left", "look_right", "look_up", "look_down", "move_forward", "move_backward", "pick_up",
    "transform",
)
NUM_ACTIONS = len(ACTIONS)
(NO_OP, LOOK_LEFT, LOOK_RIGHT, LOOK_UP, LOOK_DOWN, MOVE_FORWARD, MOVE_BACKWARD, PICK_UP_ACTION,
 TRANSFORM_ACTION) = range(NUM_ACTIONS)

# The green block (the stochastic event): at most one; appears on a random empty cell with this probability
# per step while absent and vanishes after GREEN_LIFETIME steps unless picked up or transformed first.
GREEN_APPEAR_PROB = 0.08
GREEN_LIFETIME = 20

__all__ = [
    "ACTIONS", "BLACK", "COLOURS", "COLOUR_ID", "EMPTY", "ENEMY_TRANSFORM_REWARD", "FIRST_BLOCK", "GREEN",
    "GREEN_APPEAR_PROB", "GREEN_LIFETIME", "GRID_SIZE", "LIST_DONE_REWARD", "NUM_ACTIONS", "NUM_COLOURS",
    "PICK_UP", "PITCHES", "STEP_PENALTY", "TARGET_COLOURS", "TRANSFORM", "VISIT", "WALL", "YAW_OFFSETS",
]
