"""Vectorized episode generation: maps, instruction lists, object placement (docs/design.md §3).

Every episode is generated so that
- every non-block cell is reachable from the agent (enclosed pockets are filled with blocks),
- the instruction list is solvable in the unforgiving world: object counts are simulated through the list,
  including what transforms create, and each instruction's target is placed if it would be missing;
  a list that no placement can make solvable (a target wiped out by an earlier `all` instruction and never
  recreated) is resampled.

Generation works on N episodes at once with array code; the batched world draws its resets from here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .objects import ENEMY, GRID_SIZE, NUM_OBJECTS, TRANSFORM_RESULT
from .tasks import MAX_INSTRUCTIONS, Instruction, Split

G = GRID_SIZE
NON_ENEMY_OBJECTS = np.array([o for o in range(NUM_OBJECTS) if o != ENEMY])
_PICK_UP, _TRANSFORM, _PICK_UP_ALL, _TRANSFORM_ALL = 1, 2, 3, 4


@dataclass
class Episodes:
    """N freshly generated episodes. Shapes: N episodes, G = 10 grid, L list slots (MAX_INSTRUCTIONS, or the
    longest list where that is longer)."""
    objects: np.ndarray        # int8 [N, G, G], object id or -1
    block: np.ndarray          # bool [N, G, G]; cells outside the map are blocks
    water: np.ndarray          # bool [N, G, G]
    agent: np.ndarray          # int64 [N, 2] (row, col)
    instructions: np.ndarray   # int64 [N, L, 2] (kind, object); rows past num_instructions are 0
    num_instructions: np.ndarray  # int64 [N]
    map_size: np.ndarray       # int64 [N]

    def __len__(self):
        return len(self.agent)

    def take(self, index) -> "Episodes":
        return Episodes(**{k: v[index] for k, v in vars(self).items()})


class _CountSimulation:
    """Object counts simulated through N instruction lists, one position at a time.

    A target that would be missing is added to the initial counts, which only ever raises counts later in
    the list (more objects never make a list harder), unless an earlier `all` instruction removed that type:
    then no initial placement helps, and the instruction is infeasible at that position.
    """

    def __init__(self, n: int):
        self.rows = np.arange(n)
        self.required = np.zeros((n, NUM_OBJECTS), dtype=np.int64)  # initial counts to place
        self.counts = np.zeros((n, NUM_OBJECTS), dtype=np.int64)
        self.wiped = np.zeros((n, NUM_OBJECTS), dtype=bool)  # removed by an earlier `all` instruction

    def feasible(self, kind, obj, active) -> np.ndarray:
        return ~(active & (self.counts[self.rows, obj] == 0) & self.wiped[self.rows, obj])

    def advance(self, kind, obj, active):
        rows = self.rows
        missing = active & (self.counts[rows, obj] == 0)
        self.required[rows, obj] += missing
        self.counts[rows, obj] += missing
        product = TRANSFORM_RESULT[obj].astype(np.int64)
        one = active & ((kind == _PICK_UP) | (kind == _TRANSFORM))
        every = active & ((kind == _PICK_UP_ALL) | (kind == _TRANSFORM_ALL))
        moved = np.where(one, 1, np.where(every, self.counts[rows, obj], 0))
        creates = active & ((kind == _TRANSFORM) | (kind == _TRANSFORM_ALL)) & (product >= 0)
        self.counts[rows, obj] -= moved
        self.counts[rows[creates], product[creates]] += moved[creates]
        self.wiped[rows[every], obj[every]] = True


def required_objects(instructions: np.ndarray, num_instructions: np.ndarray):
    """(required initial counts [N, 15], feasible [N]) for N instruction lists [N, L, 2]."""
    sim = _CountSimulation(len(instructions))
    feasible = np.ones(len(instructions), dtype=bool)
    for i in range(instructions.shape[1]):
        kind, obj, active = instructions[:, i, 0], instructions[:, i, 1], i < num_instructions
        feasible &= sim.feasible(kind, obj, active)
        sim.advance(kind, obj, active)
    return sim.required, feasible


def reachable(open_: np.ndarray, agent: np.ndarray) -> np.ndarray:
    """bool [N, H, W]: cells reachable from each agent [N, 2] through `open_` cells (batched flood fill; the
    3D world's generation and experts use it too)."""
    reach = np.zeros_like(open_)
    reach[np.arange(len(open_)), agent[:, 0], agent[:, 1]] = True
    while True:
        grown = reach.copy()
        grown[:, 1:, :] |= reach[:, :-1, :]
        grown[:, :-1, :] |= reach[:, 1:, :]
        grown[:, :, 1:] |= reach[:, :, :-1]
        grown[:, :, :-1] |= reach[:, :, 1:]
        grown &= open_
        if np.array_equal(grown, reach):
            return reach
        reach = grown


def _pick_cells(rng: np.random.Generator, allowed: np.ndarray) -> np.ndarray:
    """One uniformly random allowed cell per row: int64 [N, 2]. Rows with none get (-1, -1)."""
    keys = np.where(allowed.reshape(len(allowed), -1), rng.random((len(allowed), G * G)), -1.0)
    flat = keys.argmax(1)
    none = keys.max(1) < 0
    cells = np.stack([flat // G, flat % G], 1)
    cells[none] = -1
    return cells


def generate(rng: np.random.Generator, n: int, *, split: Split | None, lengths: tuple[int, ...],
             subtasks: np.ndarray | None, fixed_list: tuple[Instruction, ...] | None,
             map_sizes: tuple[int, ...], block_density, water_density, object_density,
             max_per_type: int = 0, slots: int = MAX_INSTRUCTIONS) -> Episodes:
    """Generate n episodes with instruction arrays of `slots` slots. Exactly one task source is used: a fixed
    list, single subtasks, or a split. A drawn list whose targets do not fit on its map (long lists: more
    objects to place than free cells) is drawn again with a new map; a fixed list gets a new map."""
    kw = dict(split=split, lengths=lengths, subtasks=subtasks, fixed_list=fixed_list, map_sizes=map_sizes,
              block_density=block_density, water_density=water_density, object_density=object_density,
              max_per_type=max_per_type, slots=slots)
    episodes, misfit = _generate_once(rng, n, **kw)
    for _ in range(100):
        if not misfit.any():
            return episodes
        rows = np.flatnonzero(misfit)
        again, misfit_again = _generate_once(rng, len(rows), **kw)
        for name, value in vars(again).items():
            getattr(episodes, name)[rows] = value
        misfit[rows] = misfit_again
    raise RuntimeError(f"could not fit the objects of {int(misfit.sum())} instruction lists on their maps "
                       "in 100 rounds")


def _generate_once(rng, n, *, split, lengths, subtasks, fixed_list, map_sizes, block_density, water_density,
                   object_density, max_per_type, slots) -> tuple[Episodes, np.ndarray]:
    """n episodes and the rows (bool [n]) whose drawn list's objects did not fit on the map: those rows'
    objects are not valid and must be drawn again."""
    instructions = np.zeros((n, slots, 2), dtype=np.int64)
    num = np.zeros(n, dtype=np.int64)

    if fixed_list is not None:
        instructions[:, : len(fixed_list)] = [(i.kind, i.obj) for i in fixed_list]
        num[:] = len(fixed_list)
        required, feasible = required_objects(instructions, num)
        if not feasible.all():
            raise ValueError("instruction list " + "; ".join(map(str, fixed_list)) + " cannot be solved in the "
                             "unforgiving world: an `all` instruction removes a target needed later")
        cells = max(map_sizes) ** 2 - 1  # beside the agent
        if required[0].sum() > cells:
            raise ValueError(f"instruction list needs {int(required[0].sum())} objects but a map of "
                             f"{max(map_sizes)} x {max(map_sizes)} has only {cells} cells beside the agent")
    elif subtasks is not None:
        instructions[:, 0] = subtasks[rng.integers(0, len(subtasks), n)]  # verb ids equal kind ids 0..2
        num[:] = 1
        required, _ = required_objects(instructions, num)
    else:
        # Draw each position uniformly among the instructions that keep the list solvable; a list that runs
        # out of such instructions (every type wiped out by `all` instructions) is drawn again.
        num[:] = rng.choice(np.asarray(lengths), n)
        table = np.array([(i.kind, i.obj) for i in split.instructions], dtype=np.int64)  # [T, 2]
        todo = np.arange(n)
        required = np.zeros((n, NUM_OBJECTS), dtype=np.int64)
        for _ in range(100):
            sim = _CountSimulation(len(todo))
            dead = np.zeros(len(todo), dtype=bool)
            for i in range(max(lengths)):
                active = i < num[todo]
                blocked = (sim.counts[:, table[:, 1]] == 0) & sim.wiped[:, table[:, 1]]  # [k, T]
                keys = np.where(blocked, -1.0, rng.random(blocked.shape))
                dead |= active & (keys.max(1) < 0)
                draw = table[keys.argmax(1)]
                instructions[todo, i] = np.where(active[:, None], draw, 0)
                sim.advance(draw[:, 0], draw[:, 1], active)
            required[todo] = sim.required
            todo = todo[dead]
            if not len(todo):
                break
        else:
            raise RuntimeError(f"split {split.name!r}: could not draw solvable instruction lists in 100 rounds")
    # At most one enemy exists at a time.
    required[:, ENEMY] = np.minimum(required[:, ENEMY], 1)

    map_size = rng.choice(np.asarray(map_sizes), n)
    r = np.arange(G)
    inside = (r[None, :, None] < map_size[:, None, None]) & (r[None, None, :] < map_size[:, None, None])
    block = np.zeros((n, G, G), dtype=bool)
    water = np.zeros((n, G, G), dtype=bool)
    agent = np.zeros((n, 2), dtype=np.int64)
    d_block = rng.uniform(*block_density, n)[:, None, None]
    d_water = rng.uniform(*water_density, n)[:, None, None]
    todo = np.arange(n)
    for _ in range(100):
        # Layout: random blocks and water; a layout whose blocks wall the agent into a small part of the
        # map is redrawn, and the pockets it cannot reach are filled with blocks.
        k = len(todo)
        block[todo] = ~inside[todo] | (rng.random((k, G, G)) < d_block[todo])
        water[todo] = ~block[todo] & (rng.random((k, G, G)) < d_water[todo])
        agent[todo] = _pick_cells(rng, ~block[todo] & ~water[todo])
        placed = agent[todo, 0] >= 0
        reach = reachable(~block[todo], np.maximum(agent[todo], 0))
        open_cells = (~block[todo]).reshape(k, -1).sum(1)
        good = placed & (reach.reshape(k, -1).sum(1) * 4 >= open_cells * 3)
        block[todo[good]] |= ~reach[good]
        water[todo[good]] &= reach[good]  # a filled pocket is a block, not block and water
        todo = todo[~good]
        if not len(todo):
            break
    else:
        raise RuntimeError("could not draw a connected map layout in 100 rounds")

    free = ~block & ~water
    free[np.arange(n), agent[:, 0], agent[:, 1]] = False
    n_free = free.reshape(n, -1).sum(1)
    n_required = required.sum(1)
    misfit = np.zeros(n, dtype=bool)
    if (n_required > n_free).any():
        # Very dense small maps: drop water in those rows so that the targets fit.
        tight = n_required > n_free
        water[tight] = False
        free = ~block & ~water
        free[np.arange(n), agent[:, 0], agent[:, 1]] = False
        n_free = free.reshape(n, -1).sum(1)
        misfit = n_required > n_free
    n_density = np.rint(rng.uniform(*object_density, n) * inside.reshape(n, -1).sum(1)).astype(np.int64)
    n_total = np.clip(np.maximum(n_density, n_required), 0, n_free)

    # Object list per row: the required ones first, then uniform non-enemy extras. [N, K]
    k_max = int(n_total.max()) if n else 0
    slots = np.arange(k_max)[None, :]
    cum = np.cumsum(required, 1)  # [N, 15]
    req_obj = (slots[:, :, None] >= cum[:, None, :]).sum(2)  # object id whose block of slots covers each slot
    req_list = np.where(slots < n_required[:, None], req_obj, -1)
    extras = NON_ENEMY_OBJECTS[rng.integers(0, len(NON_ENEMY_OBJECTS), (n, k_max))]
    obj_list = np.where(slots < n_required[:, None], req_list, np.where(slots < n_total[:, None], extras, -1))
    if max_per_type:
        # Drop extras past max(max_per_type, required) instances of their type (required slots come first).
        onehot = obj_list[:, :, None] == np.arange(NUM_OBJECTS)[None, None, :]         # [N, K, 15]
        rank = (np.cumsum(onehot, 1) * onehot).sum(2)                                    # [N, K] 1-based
        allowed = np.maximum(max_per_type, required[np.arange(n)[:, None], np.clip(obj_list, 0, None)])
        obj_list = np.where((slots >= n_required[:, None]) & (rank > allowed), -1, obj_list)

    keys = np.where(free.reshape(n, -1), rng.random((n, G * G)), 2.0)
    order = np.argsort(keys, 1)[:, :k_max]  # the k_max random free cells of each row
    objects = np.full((n, G * G), -1, dtype=np.int8)
    rows, cols = np.nonzero(obj_list >= 0)
    objects[rows, order[rows, cols]] = obj_list[rows, cols]
    return Episodes(objects.reshape(n, G, G), block, water, agent, instructions, num, map_size), misfit
