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

import numpy as np

from .objects import (
    AGENT_CHANNEL, BLOCK_CHANNEL, DIRECTION_OFFSETS, ENEMY, FIRST_MOVE, FIRST_OBJECT_CHANNEL, FIRST_PICK_UP,
    FIRST_TRANSFORM, GRID_SIZE, NO_OP, NUM_ACTIONS, PICK_UP, STEP_PENALTY, TRANSFORM, VISIT, WATER_CHANNEL,
    WATER_PENALTY,
)
from .tasks import KIND_VERB

G = GRID_SIZE
UNREACHABLE = np.iinfo(np.int32).max // 4
WATER_COST = 1 + int(round(WATER_PENALTY / STEP_PENALTY))  # entering water costs 1 step + its penalty in steps
NEAR_OPTIMAL_ENEMY_RADIUS = 2  # path cost within which Near-Optimal goes after the enemy (calibrated)
NEAR_OPTIMAL_MIN_STEPS_LEFT = 30  # ... and only while this many steps of the episode's limit remain


def _shift(a: np.ndarray, d: int, fill) -> np.ndarray:
    """out[..., r, c] = a[..., r + dr, c + dc] for direction d (the value of the neighbour in direction d)."""
    out = np.full_like(a, fill)
    if d == 0:
        out[:, 1:, :] = a[:, :-1, :]   # north neighbour
    elif d == 1:
        out[:, :-1, :] = a[:, 1:, :]   # south
    elif d == 2:
        out[:, :, 1:] = a[:, :, :-1]   # west
    else:
        out[:, :, :-1] = a[:, :, 1:]   # east
    return out


def cost_to_go(block: np.ndarray, water: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """int32 [B, G, G]: least path cost from every cell to a goal cell (UNREACHABLE where none)."""
    enter = np.where(block, UNREACHABLE, np.where(water, WATER_COST, 1)).astype(np.int32)
    dist = np.where(goal & ~block, 0, UNREACHABLE).astype(np.int32)
    while True:
        via = np.minimum(dist + enter, UNREACHABLE)  # cost to go if you step into this cell
        best = np.minimum(np.minimum(_shift(via, 0, UNREACHABLE), _shift(via, 1, UNREACHABLE)),
                          np.minimum(_shift(via, 2, UNREACHABLE), _shift(via, 3, UNREACHABLE)))
        new = np.where(block, UNREACHABLE, np.minimum(dist, best))
        if np.array_equal(new, dist):
            return dist
        dist = new


def _unpack(obs):
    obs = np.asarray(obs)
    block = obs[:, BLOCK_CHANNEL].astype(bool)
    water = obs[:, WATER_CHANNEL].astype(bool)
    agent_flat = obs[:, AGENT_CHANNEL].reshape(len(obs), -1).argmax(1)
    return obs, block, water, agent_flat // G, agent_flat % G


def _adjacent(mask: np.ndarray) -> np.ndarray:
    return _shift(mask, 0, False) | _shift(mask, 1, False) | _shift(mask, 2, False) | _shift(mask, 3, False)


def blocked_moves(obs) -> np.ndarray:
    """[B, 4] bool: which of the four moves (DIRECTIONS order) would run into a block or off the grid, from
    observations [B, 18, G, G]. Such a move leaves the agent where it is (a wasted step)."""
    obs, block, _, ar, ac = _unpack(obs)
    rows = np.arange(len(obs))
    blocked = np.zeros((len(obs), 4), dtype=bool)
    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS):
        r, c = ar + dr, ac + dc
        inside = (r >= 0) & (r < G) & (c >= 0) & (c < G)
        blocked[:, d] = ~inside | block[rows, np.clip(r, 0, G - 1), np.clip(c, 0, G - 1)]
    return blocked


def subtask_expert(obs, verb, obj) -> tuple[np.ndarray, np.ndarray]:
    """Optimal actions for subtasks (verb [B], obj [B]) from observations [B, 18, G, G].

    Returns (action [B] — the first optimal action, deterministic; optimal [B, 13] bool mask of every
    optimal action). Where the target is absent or already reached (visit), the answer is no-op.
    """
    obs, block, water, ar, ac = _unpack(obs)
    b = len(obs)
    rows = np.arange(b)
    verb, obj = np.asarray(verb, dtype=np.int64), np.asarray(obj, dtype=np.int64)
    target = obs[rows, FIRST_OBJECT_CHANNEL + obj].astype(bool)  # [B, G, G]
    acts = verb != VISIT
    goal = np.where(acts[:, None, None], _adjacent(target), target)
    dist = cost_to_go(block, water, goal)
    optimal = np.zeros((b, NUM_ACTIONS), dtype=bool)
    here = dist[rows, ar, ac]
    at_goal = here == 0
    # Act on an adjacent target.
    first = np.where(verb == TRANSFORM, FIRST_TRANSFORM, FIRST_PICK_UP)
    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS):
        r, c = ar + dr, ac + dc
        inside = (r >= 0) & (r < G) & (c >= 0) & (c < G)
        has = inside & target[rows, np.clip(r, 0, G - 1), np.clip(c, 0, G - 1)]
        optimal[rows, first + d] |= at_goal & acts & has
    # Otherwise move to a neighbour that lowers the cost to go the most.
    enter = np.where(block, UNREACHABLE, np.where(water, WATER_COST, 1)).astype(np.int64)
    via = np.full((b, 4), UNREACHABLE, dtype=np.int64)
    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS):
        r, c = ar + dr, ac + dc
        inside = (r >= 0) & (r < G) & (c >= 0) & (c < G)
        rc, cc = np.clip(r, 0, G - 1), np.clip(c, 0, G - 1)
        via[:, d] = np.where(inside & ~block[rows, rc, cc], dist[rows, rc, cc] + enter[rows, rc, cc], UNREACHABLE)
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
        can_move = np.zeros(len(ch), dtype=bool)
        for dr, dc in DIRECTION_OFFSETS:
            r, c = er + dr, ec + dc
            inside = (r >= 0) & (r < G) & (c >= 0) & (c < G)
            can_move |= inside & ~occupied[np.arange(len(ch)), np.clip(r, 0, G - 1), np.clip(c, 0, G - 1)]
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
    _, _, _, ar, ac = _unpack(obs)
    objects_now = obs[:, FIRST_OBJECT_CHANNEL:]
    under = objects_now[rows, :, ar, ac]  # [B, 15]
    visited = np.where(under.any(1), under.argmax(1), -1)
    _, _, _, pr, pc = _unpack(prev_obs)
    acting = action >= FIRST_PICK_UP
    off = DIRECTION_OFFSETS[np.where(acting, (action - FIRST_PICK_UP) % 4, 0)]
    r, c = pr + off[:, 0], pc + off[:, 1]
    inside = (r >= 0) & (r < G) & (c >= 0) & (c < G)
    there = prev_obs[rows, FIRST_OBJECT_CHANNEL:, np.clip(r, 0, G - 1), np.clip(c, 0, G - 1)]  # [B, 15]
    acted = np.where(acting & inside & there.any(1), there.argmax(1), -1)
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
            dist = cost_to_go(block[p], water[p], _adjacent(enemy[p]))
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

    def act(self, world) -> np.ndarray:
        if self.name == "random":
            return self.rng.integers(0, NUM_ACTIONS, world.num_envs)
        kind, obj = world.current_kind_and_object()
        verb, target = scripted_subtasks(world.obs, kind, obj, self.enemy_radius,
                                         world.max_steps - world.steps, self.min_steps_left)
        self.last_subtask = (verb, target)
        return subtask_expert(world.obs, verb, target)[0]


__all__ = ["AGENTS", "ExpertAgent", "blocked_moves", "cost_to_go", "events_from_observations", "near_optimal_subtasks",
           "scripted_subtasks",
           "subtask_expert", "PICK_UP", "VISIT"]

# ENEMY_APPEAR_PROB and the Near-Optimal radius are calibrated against Table 2's gap between the two experts
# (figures: docs/experiments.md §1).
