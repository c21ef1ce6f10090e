"""Hand-coded experts, batched and computed from observations only (so ROS nodes can run them too).

- `subtask_expert`: given subtasks [verb, object], the optimal primitive actions on a shortest path
  (water counts as its penalty in steps). It is the teacher for distillation; the termination oracle is
  `subtask_done` on the events of a step (`events_from_observations` recovers them from two observations
  and the action, exactly as the world computes them).
- `scripted_subtasks`: the subtask a scripted meta controller sends for the current instruction; with
  `enemy_radius` set it interrupts for a nearby enemy (Near-Optimal), otherwise it ignores enemies
  (Shortest-Path).
- `ExpertAgent`: Shortest-Path / Near-Optimal / random agents on the batched world.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from .objects import (
    AGENT_CHANNEL, BLOCK_CHANNEL, ENEMY, FIRST_MOVE, FIRST_OBJECT_CHANNEL, FIRST_PICK_UP,
    FIRST_TRANSFORM, GRID_SIZE, NEIGHBOUR, NO_OP, NUM_ACTIONS, NUM_OBJECTS, PICK_UP, STEP_PENALTY, TRANSFORM, VISIT,
    WATER_CHANNEL, WATER_PENALTY,
)
from .tasks import KIND_VERB, world_verb

G = GRID_SIZE
GG = G * G
UNREACHABLE = np.iinfo(np.int32).max // 4
WATER_COST = 1 + int(round(WATER_PENALTY / STEP_PENALTY))  # entering water costs 1 step + its penalty in steps
NEAR_OPTIMAL_ENEMY_RADIUS = 2  # path cost within which Near-Optimal goes after the enemy (calibrated)
NEAR_OPTIMAL_MIN_STEPS_LEFT = 30  # ... and only while this many steps of the episode's limit remain


def cost_to_go(block: np.ndarray, water: np.ndarray, goal: np.ndarray, max_cost: int | None = None) -> np.ndarray:
    """int32 [B, G, G]: least path cost from every cell to a goal cell (UNREACHABLE where none). With
    `max_cost`, exact only where that cost is at most max_cost (above it elsewhere): a path of cost k has at
    most k steps, so k rounds of relaxation find it, and a caller that only asks "within k?" stops there."""
    b = len(block)
    # Padded by one unreachable cell all round, so a cell's four neighbours are four slices of one array
    # (no shifted copies per round: at B = 1 NumPy's per-call cost is the whole cost).
    enter = np.full((b, G + 2, G + 2), UNREACHABLE, dtype=np.int32)
    enter[:, 1:-1, 1:-1] = np.where(block, UNREACHABLE, np.where(water, WATER_COST, 1))
    padded = np.full((b, G + 2, G + 2), UNREACHABLE, dtype=np.int32)
    dist = padded[:, 1:-1, 1:-1]
    dist[...] = np.where(goal & ~block, 0, UNREACHABLE)
    via, best = np.empty_like(padded), np.empty_like(dist)
    rounds = 0
    while max_cost is None or rounds < max_cost:
        rounds += 1
        np.add(padded, enter, out=via)  # cost to go if you step into this cell (>= UNREACHABLE: never)
        np.minimum(via[:, :-2, 1:-1], via[:, 2:, 1:-1], out=best)  # north, south
        np.minimum(best, via[:, 1:-1, :-2], out=best)             # west
        np.minimum(best, via[:, 1:-1, 2:], out=best)              # east
        if not (best < dist).any():
            break
        np.minimum(dist, best, out=dist)
    # A block's own entry never feeds a neighbour (entering it costs UNREACHABLE): set it once, at the end.
    dist[block] = UNREACHABLE
    return dist


class CostToGoCache:
    """`cost_to_go` of the last `size` (block, water, goal) maps asked for, for a caller that plans the same
    episodes step after step (a ROS node, the Gymnasium env; a batched env node's controller, row by row): an
    episode's map never changes and its targets seldom move, so it plans once per change instead of every
    step. Exact: the key is a row's whole input."""

    def __init__(self, size: int = 8):
        self.size = size
        self.maps: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self.hits = self.misses = 0

    def __call__(self, block: np.ndarray, water: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """[B, G, G] as cost_to_go: each row's map looked up, the missing ones planned together (room is kept
        for 8 maps a row)."""
        self.size = max(self.size, 8 * len(block))
        keys = [b.tobytes() + w.tobytes() + g.tobytes() for b, w, g in zip(block, water, goal)]
        found = [self.maps.get(k) for k in keys]
        missing = [i for i, d in enumerate(found) if d is None]
        if missing:
            fresh = cost_to_go(block[missing], water[missing], goal[missing])
            fresh.flags.writeable = False  # shared by later calls
            for j, i in enumerate(missing):
                found[i] = self.maps[keys[i]] = fresh[j]
        self.misses += len(missing)
        self.hits += len(keys) - len(missing)
        for k in keys:
            self.maps.move_to_end(k)
        while len(self.maps) > self.size:
            self.maps.popitem(last=False)
        return found[0][None] if len(found) == 1 else np.stack(found)


def _agent_cell(obs: np.ndarray) -> np.ndarray:
    """[B] flat cell (r * G + c) of the agent in observations [B, 18, G, G]."""
    return obs[:, AGENT_CHANNEL].reshape(len(obs), -1).argmax(1)


def _unpack(obs):
    obs = np.asarray(obs)
    block = obs[:, BLOCK_CHANNEL].astype(bool)
    water = obs[:, WATER_CHANNEL].astype(bool)
    agent_flat = _agent_cell(obs)
    return obs, block, water, agent_flat // G, agent_flat % G


def _adjacent(mask: np.ndarray) -> np.ndarray:
    """[B, G, G] bool: the cells next to a cell of `mask` (four slices of a copy padded by one cell)."""
    padded = np.zeros((len(mask), G + 2, G + 2), dtype=bool)
    padded[:, 1:-1, 1:-1] = mask
    return padded[:, :-2, 1:-1] | padded[:, 2:, 1:-1] | padded[:, 1:-1, :-2] | padded[:, 1:-1, 2:]


def blocked_moves(obs) -> np.ndarray:
    """[B, 4] bool: which of the four moves (DIRECTIONS order) would run into a block or off the grid, from
    observations [B, 18, G, G]. Such a move leaves the agent where it is (a wasted step)."""
    obs, block, _, ar, ac = _unpack(obs)
    inside, nbr = _neighbours(ar * G + ac)
    return ~inside | block.reshape(-1)[nbr]


def detour_states(obs, verb, obj) -> np.ndarray:
    """[B] bool: rows where the agent still has to move towards a target of its subtask (verb [B], obj [B])
    and every move that would bring it closer by Manhattan distance runs into a block: the shortest path
    goes round. Heading straight for the target, a policy wastes its steps exactly here."""
    obs, block, _, ar, ac = _unpack(obs)
    rows = np.arange(len(obs))
    obj = np.asarray(obj, dtype=np.int64)
    target = obs[rows, FIRST_OBJECT_CHANNEL + obj].reshape(len(obs), GG).astype(bool)   # [B, GG]
    inside, nbr = _neighbours(ar * G + ac)
    cells = np.concatenate([(ar * G + ac)[:, None], nbr % GG], 1)                     # [B, 5]: here, then 4 moves
    r, c = np.divmod(np.arange(GG), G)
    dist = np.abs(r[cells][..., None] - r) + np.abs(c[cells][..., None] - c)         # [B, 5, GG]
    nearest = np.where(target[:, None], dist, UNREACHABLE).min(2)                     # [B, 5]
    arrive = np.where(world_verb(verb, obj) == VISIT, 0, 1)
    closer = inside & (nearest[:, 1:] < nearest[:, :1])
    must_move = target.any(1) & (nearest[:, 0] > arrive)
    return must_move & closer.any(1) & ~(closer & ~block.reshape(-1)[nbr]).any(1)


def _neighbours(flat_cell: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inside [B, 4] bool, index [B, 4]) of the four neighbours of each row's cell (r * G + c) in
    DIRECTIONS order: `index` points into a [B, G * G] array raveled (0 of the row where off the grid)."""
    nbr = NEIGHBOUR.reshape(GG, 4)[flat_cell]
    inside = nbr >= 0
    return inside, np.arange(len(flat_cell))[:, None] * GG + np.where(inside, nbr, 0)


def subtask_expert(obs, verb, obj, plan=cost_to_go) -> tuple[np.ndarray, np.ndarray]:
    """Optimal actions for subtasks (verb [B], obj [B]) from observations [B, 18, G, G].

    Returns (action [B] — the first optimal action, deterministic; optimal [B, 13] bool mask of every
    optimal action). Where the target is absent or already reached (visit), the answer is no-op. `plan`:
    what computes the cost-to-go maps (`cost_to_go`, or a CostToGoCache at batch size one). [interact, X]
    (Table 4) is its group's verb.
    """
    obs, block, water, ar, ac = _unpack(obs)
    b = len(obs)
    rows = np.arange(b)
    verb, obj = world_verb(verb, obj), np.asarray(obj, dtype=np.int64)
    target = obs[rows, FIRST_OBJECT_CHANNEL + obj].astype(bool)  # [B, G, G]
    acts = verb != VISIT
    goal = np.where(acts[:, None, None], _adjacent(target), target)
    dist = plan(block, water, goal)
    optimal = np.zeros((b, NUM_ACTIONS), dtype=bool)
    here = dist[rows, ar, ac]
    at_goal = here == 0
    inside, nbr = _neighbours(ar * G + ac)
    # Act on an adjacent target.
    first = np.where(verb == TRANSFORM, FIRST_TRANSFORM, FIRST_PICK_UP)
    has = inside & target.reshape(-1)[nbr]
    optimal[rows[:, None], first[:, None] + np.arange(4)] = (at_goal & acts)[:, None] & has
    # Otherwise move to a neighbour that lowers the cost to go the most.
    enter = np.where(water.reshape(-1)[nbr], WATER_COST, 1)
    via = np.where(inside & ~block.reshape(-1)[nbr], dist.reshape(-1)[nbr].astype(np.int64) + enter, UNREACHABLE)
    moving = ~at_goal & (here < UNREACHABLE)
    # The enemy steps after the agent, so both moving keeps the parity of their distance: reaching it
    # takes an odd distance at decision time. At an even distance the expert waits a step instead.
    chasing = moving & (obj == ENEMY)
    if chasing.any():
        er, ec = np.divmod(target[chasing].reshape(int(chasing.sum()), -1).argmax(1), G)
        even = (np.abs(er - ar[chasing]) + np.abs(ec - ac[chasing])) % 2 == 0
        # Waiting only helps if the enemy will move: not when the agent stands on it (caught) or blocks and
        # objects hem it in (then the agent would wait for ever).
        ch = np.flatnonzero(chasing)
        occupied = block[ch] | obs[ch, FIRST_OBJECT_CHANNEL:].any(1)
        enemy_inside, enemy_nbr = _neighbours(er * G + ec)
        can_move = (enemy_inside & ~occupied.reshape(-1)[enemy_nbr]).any(1)
        caught = (er == ar[ch]) & (ec == ac[ch])
        moving[ch[even & can_move & ~caught]] = False
    optimal[:, FIRST_MOVE:FIRST_PICK_UP] = moving[:, None] & (via == via.min(1, keepdims=True)) & (via < UNREACHABLE)
    optimal[~optimal.any(1), NO_OP] = True
    return optimal.argmax(1), optimal


def events_from_observations(prev_obs, obs, action):
    """(visited, picked, transformed) [B] object ids (-1: none) of the step prev_obs --action--> obs.

    The world applies the agent's action before the enemy moves, so the object acted on is the one next to
    the agent in prev_obs; the object visited is the one under the agent in obs.
    """
    prev_obs, obs = np.asarray(prev_obs), np.asarray(obs)
    b = len(obs)
    rows = np.arange(b)
    action = np.asarray(action, dtype=np.int64)
    under = obs[:, FIRST_OBJECT_CHANNEL:].reshape(b, NUM_OBJECTS, GG)[rows, :, _agent_cell(obs)]  # [B, 15]
    visited = np.where(under.any(1), under.argmax(1), -1)
    acting = action >= FIRST_PICK_UP
    cell = NEIGHBOUR[_agent_cell(prev_obs) * 4 + np.where(acting, (action - FIRST_PICK_UP) % 4, 0)]
    there = prev_obs[:, FIRST_OBJECT_CHANNEL:].reshape(b, NUM_OBJECTS, GG)[rows, :, np.maximum(cell, 0)]  # [B, 15]
    acted = np.where(acting & (cell >= 0) & there.any(1), there.argmax(1), -1)
    picked = np.where(action < FIRST_TRANSFORM, acted, -1)
    transformed = np.where(action >= FIRST_TRANSFORM, acted, -1)
    return visited, picked, transformed


def scripted_subtasks(obs, kind, obj, enemy_radius: int | None = None, steps_left=None,
                      min_steps_left: int = NEAR_OPTIMAL_MIN_STEPS_LEFT) -> tuple[np.ndarray, np.ndarray]:
    """Subtask (verb [B], obj [B]) for the current instructions (kind [B], obj [B]).

    With `enemy_radius`, an enemy whose cost to reach is at most that radius pre-empts the instruction
    with [transform, enemy] (the Near-Optimal expert) while at least `min_steps_left` steps remain
    (`steps_left` [B], if given); the instruction resumes once the enemy is gone.
    """
    kind = np.asarray(kind, dtype=np.int64)
    verb = KIND_VERB[kind].copy()
    obj = np.asarray(obj, dtype=np.int64).copy()
    if enemy_radius is not None:
        obs, block, water, ar, ac = _unpack(obs)
        enemy = obs[:, FIRST_OBJECT_CHANNEL + ENEMY].astype(bool)
        present = enemy.any((1, 2))
        if present.any():
            p = np.flatnonzero(present)
            dist = cost_to_go(block[p], water[p], _adjacent(enemy[p]), max_cost=enemy_radius)
            close = dist[np.arange(len(p)), ar[p], ac[p]] <= enemy_radius
            if steps_left is not None:
                close &= np.asarray(steps_left)[p] >= min_steps_left
            verb[p[close]] = TRANSFORM
            obj[p[close]] = ENEMY
    return verb, obj


AGENTS = ("random", "shortest-path", "near-optimal")


def near_optimal_subtasks(world) -> tuple[np.ndarray, np.ndarray]:
    """The Near-Optimal expert's subtask (verb [B], obj [B]) for a batched world's current state: its current
    instructions, enemies within NEAR_OPTIMAL_ENEMY_RADIUS, the steps left. The teacher of the meta and flat
    controllers' imitation, and the scripted meta controller of `near-optimal-meta` and `diagnose-meta`."""
    kind, obj = world.current_kind_and_object()
    return scripted_subtasks(world.obs, kind, obj, NEAR_OPTIMAL_ENEMY_RADIUS, world.max_steps - world.steps)


class ExpertAgent:
    """A hand-coded agent over the batched world: `act(world) -> actions [B]`."""

    def __init__(self, name: str, seed: int = 0, enemy_radius: int = NEAR_OPTIMAL_ENEMY_RADIUS,
                 min_steps_left: int = NEAR_OPTIMAL_MIN_STEPS_LEFT):
        if name not in AGENTS:
            raise ValueError(f"unknown expert agent {name!r} (known: {', '.join(AGENTS)})")
        self.name = name
        self.rng = np.random.default_rng(seed)
        self.enemy_radius = enemy_radius if name == "near-optimal" else None
        self.min_steps_left = min_steps_left
        self.last_subtask: tuple[np.ndarray, np.ndarray] | None = None
        self._plan = CostToGoCache()  # for a one-episode world (its maps repeat from step to step)

    def act(self, world) -> np.ndarray:
        if self.name == "random":
            return self.rng.integers(0, NUM_ACTIONS, world.num_envs)
        kind, obj = world.current_kind_and_object()
        verb, target = scripted_subtasks(world.obs, kind, obj, self.enemy_radius,
                                         world.max_steps - world.steps, self.min_steps_left)
        self.last_subtask = (verb, target)
        return subtask_expert(world.obs, verb, target, self._plan if world.num_envs == 1 else cost_to_go)[0]


__all__ = ["AGENTS", "CostToGoCache", "ExpertAgent", "blocked_moves", "cost_to_go", "events_from_observations",
           "near_optimal_subtasks", "scripted_subtasks", "subtask_expert", "PICK_UP", "VISIT"]

# ENEMY_APPEAR_PROB and the Near-Optimal radius are calibrated against Table 2's gap between the two experts
# (figures: docs/experiments.md §1).
