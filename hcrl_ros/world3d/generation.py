"""Batched episode generation for the 3D block world (docs/design.md §8).

Every episode is solvable: the map is ringed by walls; every empty cell is reachable from the agent (a
layout reaching less than 3/4 of its open cells is redrawn, pockets are filled with walls); every block
has a reachable empty neighbour, so it can be faced (a block placement that breaks either is redrawn); and
each instruction's target is present when its turn comes (colour counts simulated through the list,
`Transform X` making a black block).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..world.generation import reachable
from .blocks import BLACK, EMPTY, FIRST_BLOCK, GRID_SIZE, NUM_COLOURS, TARGET_COLOURS, WALL
from .tasks import MAX_INSTRUCTIONS, Split3D

G = GRID_SIZE
_PICK_UP, _TRANSFORM = 1, 2
_TARGETS = np.asarray(TARGET_COLOURS)


@dataclass
class Episodes3D:
    """N generated episodes. cells: int8 [N, G, G] (EMPTY, WALL or FIRST_BLOCK + colour); agent [N, 2];
    yaw [N]; instructions [N, L, 2] (verb, colour), rows past num_instructions 0."""
    cells: np.ndarray
    agent: np.ndarray
    yaw: np.ndarray
    instructions: np.ndarray
    num_instructions: np.ndarray

    def __len__(self):
        return len(self.agent)

    def take(self, index) -> "Episodes3D":
        return Episodes3D(**{k: v[index] for k, v in vars(self).items()})

    @staticmethod
    def concatenate(parts: list["Episodes3D"]) -> "Episodes3D":
        return Episodes3D(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in vars(parts[0])})


def required_colours(instructions: np.ndarray, num_instructions: np.ndarray) -> np.ndarray:
    """int64 [N, 7]: blocks of each colour to place so that every instruction's target is there in turn."""
    n = len(instructions)
    rows = np.arange(n)
    required = np.zeros((n, NUM_COLOURS), dtype=np.int64)
    counts = np.zeros((n, NUM_COLOURS), dtype=np.int64)
    for i in range(instructions.shape[1]):
        verb, colour, active = instructions[:, i, 0], instructions[:, i, 1], i < num_instructions
        missing = active & (counts[rows, colour] == 0)
        required[rows, colour] += missing
        counts[rows, colour] += missing
        used = active & ((verb == _PICK_UP) | (verb == _TRANSFORM))
        counts[rows, colour] -= used
        counts[rows[used & (verb == _TRANSFORM)], BLACK] += 1
    return required


def neighbour_of(mask: np.ndarray) -> np.ndarray:
    """bool [N, G, G]: cells with a 4-neighbour in `mask`."""
    out = np.zeros_like(mask)
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    out[:, :, 1:] |= mask[:, :, :-1]
    out[:, :, :-1] |= mask[:, :, 1:]
    return out


def pick_cells(rng: np.random.Generator, allowed: np.ndarray) -> np.ndarray:
    """One uniformly random allowed cell per row: int64 [N, 2]; (-1, -1) where there is none."""
    keys = np.where(allowed.reshape(len(allowed), -1), rng.random((len(allowed), G * G)), -1.0)
    flat = keys.argmax(1)
    cells = np.stack([flat // G, flat % G], 1)
    cells[keys.max(1) < 0] = -1
    return cells


def generate(rng: np.random.Generator, n: int, *, split: Split3D | None, lengths: tuple[int, ...],
             fixed_list: np.ndarray | None, wall_density: tuple[float, float],
             block_density: tuple[float, float], max_blocks_per_colour: int) -> Episodes3D:
    """n episodes; the list is `fixed_list` ([L, 2] verb, colour) or drawn uniformly from the split."""
    instructions = np.zeros((n, MAX_INSTRUCTIONS, 2), dtype=np.int64)
    if fixed_list is not None:
        num = np.full(n, len(fixed_list), dtype=np.int64)
        instructions[:, : len(fixed_list)] = fixed_list
    else:
        num = rng.choice(np.asarray(lengths), n).astype(np.int64)
        table = split.table
        drawn = table[rng.integers(0, len(table), (n, max(lengths)))]
        instructions[:, : drawn.shape[1]] = np.where((np.arange(drawn.shape[1]) < num[:, None])[..., None], drawn, 0)
    required = required_colours(instructions, num)

    r = np.arange(G)
    ring = (r[:, None] == 0) | (r[:, None] == G - 1) | (r[None, :] == 0) | (r[None, :] == G - 1)
    interior = (G - 2) ** 2
    cells = np.zeros((n, G, G), dtype=np.int8)
    agent = np.zeros((n, 2), dtype=np.int64)
    todo = np.arange(n)
    for _ in range(100):
        # Densities are drawn again with each try, so a crowded draw does not fail a row for good.
        k = len(todo)
        wall = ring[None] | (rng.random((k, G, G)) < rng.uniform(*wall_density, k)[:, None, None])
        agent[todo] = pick_cells(rng, ~wall)
        reach = reachable(~wall, np.maximum(agent[todo], 0))
        good = (agent[todo, 0] >= 0) & (reach.reshape(k, -1).sum(1) * 4 >= (~wall).reshape(k, -1).sum(1) * 3)
        wall |= ~reach  # pockets the agent cannot reach become walls
        # Blocks: the required ones, then extras of uniform target colours, at most max_blocks_per_colour each
        # beyond what the list needs.
        n_extra = np.rint(rng.uniform(*block_density, k) * interior).astype(np.int64)
        extra_colour = _TARGETS[rng.integers(0, len(_TARGETS), (k, max(1, int(n_extra.max()))))]
        slots = np.arange(extra_colour.shape[1])[None]
        onehot = (extra_colour[..., None] == np.arange(NUM_COLOURS)) & (slots < n_extra[:, None])[..., None]
        counts = required[todo] + np.minimum(onehot.sum(1), max_blocks_per_colour)  # [k, 7]
        n_blocks = counts.sum(1)
        width = int(n_blocks.max())
        colour_of_slot = (np.arange(width)[None, :, None] >= np.cumsum(counts, 1)[:, None]).sum(2)  # [k, width]
        free = ~wall
        free[np.arange(k), agent[todo, 0], agent[todo, 1]] = False
        good &= n_blocks <= free.reshape(k, -1).sum(1)
        keys = np.where(free.reshape(k, -1), rng.random((k, G * G)), 2.0)
        order = np.argsort(keys, 1)[:, :width]  # the random free cells the blocks go to
        flat = np.where(wall.reshape(k, -1), WALL, EMPTY).astype(np.int8)
        rows, slot = np.nonzero(np.arange(width)[None] < n_blocks[:, None])
        flat[rows, order[rows, slot]] = FIRST_BLOCK + colour_of_slot[rows, slot]
        grid = flat.reshape(k, G, G)
        # Blocks must not cut the floor apart, and each must touch the agent's floor.
        floor = grid == EMPTY
        floor_reach = reachable(floor, np.maximum(agent[todo], 0))
        blocks = grid >= FIRST_BLOCK
        good &= (floor_reach == floor).reshape(k, -1).all(1)
        good &= (~blocks | neighbour_of(floor_reach)).reshape(k, -1).all(1)
        cells[todo[good]] = grid[good]
        todo = todo[~good]
        if not len(todo):
            break
    else:
        raise RuntimeError("could not draw a solvable 3D layout in 100 rounds (too many blocks for the map?)")
    yaw = rng.integers(0, 4, n).astype(np.int64)
    return Episodes3D(cells, agent, yaw, instructions, num)
