"""The grid world's eight symmetries (rotations by 90 degrees, each with or without a mirror image).

The rules treat the four directions alike and the map is square, so turning or mirroring a 10 x 10
observation gives another valid observation, in which the same behaviour is right once every directional
action is turned the same way: moving north in the original is moving west after a quarter turn. A
subtask's termination does not depend on the direction at all. Maps smaller than 10 x 10 sit in the
top-left corner; their images sit in another corner, which the world never generates but which is a
well-formed state all the same.

    transform_observation(obs, k, mirror)   obs [..., G, G] (NumPy or torch) -> the same shape
    action_permutation(k, mirror)           [13]: action a in the original is action perm[a] in the image
"""
from __future__ import annotations

import numpy as np

from .objects import DIRECTION_OFFSETS, FIRST_MOVE, FIRST_PICK_UP, FIRST_TRANSFORM, NO_OP, NUM_ACTIONS

SYMMETRIES: tuple[tuple[int, bool], ...] = tuple((k, mirror) for k in range(4) for mirror in (False, True))


def transform_observation(obs, k: int, mirror: bool):
    """Rotate the last two axes (rows, columns) by k quarter turns (rows towards columns, as np.rot90),
    then mirror the columns if asked."""
    if hasattr(obs, "rot90"):                      # torch
        out = obs.rot90(k, dims=(-2, -1))
        return out.flip(-1) if mirror else out
    out = np.rot90(obs, k, axes=(-2, -1))
    return np.ascontiguousarray(out[..., ::-1] if mirror else out)


def _transform_offset(offset, k: int, mirror: bool) -> tuple[int, int]:
    dr, dc = int(offset[0]), int(offset[1])
    for _ in range(k):                             # np.rot90 moves cell (r, c) to (n - 1 - c, r)
        dr, dc = -dc, dr
    return (dr, -dc) if mirror else (dr, dc)


def action_permutation(k: int, mirror: bool) -> np.ndarray:
    """perm [13] (int64) with perm[a] = the action in the transformed world that does what `a` does."""
    offsets = [tuple(int(x) for x in o) for o in DIRECTION_OFFSETS]
    direction = [offsets.index(_transform_offset(o, k, mirror)) for o in offsets]
    perm = np.empty(NUM_ACTIONS, dtype=np.int64)
    perm[NO_OP] = NO_OP
    for first in (FIRST_MOVE, FIRST_PICK_UP, FIRST_TRANSFORM):
        for d, image in enumerate(direction):
            perm[first + d] = first + image
    return perm
