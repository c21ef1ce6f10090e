"""The world's vocabulary as data: object types, transformations, observation channels, actions, verbs.

Everything that names an object, action or verb by number comes from here, so that the table of what
becomes what (the paper's Figure 8, missing from our text; see docs/design.md §3) can change in one place.
"""
from __future__ import annotations

import numpy as np

# The 15 interactive object types, in observation-channel order (channel = FIRST_OBJECT_CHANNEL + id).
OBJECTS: tuple[str, ...] = (
    "cow", "enemy", "pig", "rock", "tree", "candy", "diamond", "milk",
    "pork", "wood", "box", "duck", "egg", "heart", "stone",
)
OBJECT_ID: dict[str, int] = {name: i for i, name in enumerate(OBJECTS)}
NUM_OBJECTS = len(OBJECTS)
ENEMY = OBJECT_ID["enemy"]

# What `transform` turns each object into; objects not listed disappear when transformed.
TRANSFORMS: dict[str, str] = {
    "cow": "milk",
    "pig": "pork",
    "tree": "wood",
    "rock": "stone",
    "duck": "egg",
    "box": "diamond",
}
# TRANSFORM_RESULT[object id] = id of what it becomes, or -1 if it disappears.
TRANSFORM_RESULT = np.array([OBJECT_ID.get(TRANSFORMS.get(name, ""), -1) for name in OBJECTS], dtype=np.int8)

# Observation: 18 binary channels x 10 x 10.
AGENT_CHANNEL, BLOCK_CHANNEL, WATER_CHANNEL = 0, 1, 2
FIRST_OBJECT_CHANNEL = 3
CHANNELS: tuple[str, ...] = ("agent", "block", "water") + OBJECTS
NUM_CHANNELS = len(CHANNELS)
GRID_SIZE = 10

# Primitive actions. Directions are (row, column) offsets; north is up (row - 1).
DIRECTIONS: tuple[str, ...] = ("north", "south", "west", "east")
DIRECTION_OFFSETS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)
ACTIONS: tuple[str, ...] = (
    ("no_op",)
    + tuple(f"move_{d}" for d in DIRECTIONS)
    + tuple(f"pick_up_{d}" for d in DIRECTIONS)
    + tuple(f"transform_{d}" for d in DIRECTIONS)
)
NUM_ACTIONS = len(ACTIONS)
NO_OP = 0
FIRST_MOVE, FIRST_PICK_UP, FIRST_TRANSFORM = 1, 5, 9
# NEIGHBOUR[cell * 4 + d]: the cell (r * G + c) next to `cell` in direction d, or -1 off the grid (the world's
# and the experts' flat-index lookups).
NEIGHBOUR = np.array([
    (r + dr) * GRID_SIZE + (c + dc) if 0 <= r + dr < GRID_SIZE and 0 <= c + dc < GRID_SIZE else -1
    for r in range(GRID_SIZE) for c in range(GRID_SIZE) for dr, dc in DIRECTION_OFFSETS.tolist()], dtype=np.int64)

# Subtask verbs (the first subtask argument); the second argument is an object id.
VERBS: tuple[str, ...] = ("visit", "pick_up", "transform")
VERB_ID: dict[str, int] = {name: i for i, name in enumerate(VERBS)}
NUM_VERBS = len(VERBS)
VISIT, PICK_UP, TRANSFORM = 0, 1, 2

# Rewards (paper section 6.1).
STEP_PENALTY = -0.1
WATER_PENALTY = -0.3
ENEMY_TRANSFORM_REWARD = 0.9
LIST_DONE_REWARD = 1.0

# Enemy life cycle (docs/design.md §3). The appearance probability is calibrated so that the gap between
# the Near-Optimal and Shortest-Path experts matches the paper's Table 2 (docs/experiments.md §1).
ENEMY_LIFETIME = 10
ENEMY_APPEAR_PROB = 0.08  # calibrated (above)
