"""Experts of the 3D block world with access to the full state (docs/design.md §8).

Both plan exactly over the agent's (cell, yaw) states: turning and moving cost a step each, and the goal is
any state facing a block of the target colour (then: no-op for `Visit`, since facing it is the visit, else
pick up / transform). Shortest-Path executes the current instruction and ignores the green block;
Near-Optimal goes after the green block (transform) when it is within NEAR_OPTIMAL_GREEN_RADIUS steps and
enough of the episode is left, unless the green block now cuts the floor apart or stands on the only cell
from which some block can be faced: transformed, it would stay as a black block for good, where left alone
it vanishes. Pitch is left level. A plan is recomputed only for rows whose map or goal
changed since the last step.
"""
from __future__ import annotations

import numpy as np

from ..world.generation import reachable
from .blocks import (
    EMPTY, FIRST_BLOCK, GREEN, GRID_SIZE, LOOK_LEFT, LOOK_RIGHT, MOVE_BACKWARD, MOVE_FORWARD, NO_OP, NUM_YAWS,
    PICK_UP, PICK_UP_ACTION, TRANSFORM, TRANSFORM_ACTION, VISIT, YAW_OFFSETS,
)
from .generation import neighbour_of
from .world import BatchedWorld3D

G = GRID_SIZE
UNREACHABLE = np.iinfo(np.int32).max // 4
NEAR_OPTIMAL_GREEN_RADIUS = 4      # steps within which Near-Optimal goes after the green block
NEAR_OPTIMAL_MIN_STEPS_LEFT = 30   # ... and only while this many steps of the episode's limit remain (2D's)
AGENTS = ("shortest_path", "near_optimal")


def _state_neighbours() -> np.ndarray:
    """int64 [G * G * 4, 4]: the states (cell * 4 + yaw) one step away from each state by look left, look
    right, move forward, move backward. Ring cells (walls) lead to themselves; as walls are never reached,
    that is harmless."""
    r, c, y = (x.reshape(-1) for x in np.meshgrid(np.arange(G), np.arange(G), np.arange(NUM_YAWS), indexing="ij"))
    inside = (r > 0) & (r < G - 1) & (c > 0) & (c < G - 1)
    dr, dc = YAW_OFFSETS[y, 0], YAW_OFFSETS[y, 1]
    state = lambda rr, cc, yy: np.where(inside, (rr * G + cc) * NUM_YAWS + yy, (r * G + c) * NUM_YAWS + y)
    return np.stack([state(r, c, (y - 1) % NUM_YAWS), state(r, c, (y + 1) % NUM_YAWS),
                     state(r + dr, c + dc, y), state(r - dr, c - dc, y)], 1)


_NEIGHBOURS = _state_neighbours()


def steps_to_face(cells: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """int32 [k, G, G, 4]: least turns and moves from each (cell, yaw) to facing a block of `colour` [k]."""
    k = len(cells)
    floor = cells == EMPTY
    front_code = np.stack([np.roll(cells, (-dr, -dc), axis=(1, 2)) for dr, dc in YAW_OFFSETS.tolist()], 3)
    goal = (floor[..., None] & (front_code == (FIRST_BLOCK + colour)[:, None, None, None])).reshape(k, -1)
    walkable = np.repeat(floor.reshape(k, -1), NUM_YAWS, axis=1)
    dist = np.where(goal, 0, UNREACHABLE).astype(np.int32)
    while True:  # Bellman-Ford over the states; a wall's state stays unreachable, so no move enters it
        new = np.where(walkable, np.minimum(dist, dist[:, _NEIGHBOURS].min(2) + 1), UNREACHABLE)
        if np.array_equal(new, dist):
            return dist.reshape(k, G, G, NUM_YAWS)
        dist = new


class Expert3D:
    """Shortest-Path (`near_optimal=False`) or Near-Optimal on a BatchedWorld3D; `act()` gives actions [B]."""

    def __init__(self, world: BatchedWorld3D, near_optimal: bool = False):
        self.world = world
        self.near_optimal = near_optimal
        B = world.num_envs
        self._dist = np.full((B, G, G, NUM_YAWS), UNREACHABLE, dtype=np.int32)
        self._green_dist = np.full_like(self._dist, UNREACHABLE)
        self._planned_cells = np.full((B, G, G), -1, dtype=np.int8)
        self._planned_colour = np.full(B, -1, dtype=np.int64)
        self._green_harmless = np.ones(B, dtype=bool)

    def _replan(self):
        w = self.world
        _, colour = w.current_subtask()
        stale = (w.cells != self._planned_cells).reshape(w.num_envs, -1).any(1) | (colour != self._planned_colour)
        rows = np.flatnonzero(stale)
        if len(rows):
            self._dist[rows] = steps_to_face(w.cells[rows], colour[rows])
            if self.near_optimal:
                self._green_dist[rows] = steps_to_face(w.cells[rows], np.full(len(rows), GREEN))
                floor = w.cells[rows] == EMPTY
                reach = reachable(floor, w.agent[rows])
                faceable = (w.cells[rows] < FIRST_BLOCK) | neighbour_of(reach)
                self._green_harmless[rows] = ((reach == floor) & faceable).reshape(len(rows), -1).all(1)
            self._planned_cells[rows] = w.cells[rows]
            self._planned_colour[rows] = colour[rows]

    def act(self) -> np.ndarray:
        w = self.world
        self._replan()
        verb, _ = w.current_subtask()
        dist = self._dist
        rows, r, c, y = w._rows, w.agent[:, 0], w.agent[:, 1], w.yaw
        if self.near_optimal:
            here = self._green_dist[rows, r, c, y]
            chase = (w.green_age >= 0) & self._green_harmless & (here <= NEAR_OPTIMAL_GREEN_RADIUS) & (
                w.max_steps - w.steps >= NEAR_OPTIMAL_MIN_STEPS_LEFT)
            dist = np.where(chase[:, None, None, None], self._green_dist, dist)
            verb = np.where(chase, TRANSFORM, verb)
        off = YAW_OFFSETS[y]
        options = np.stack([
            dist[rows, r, c, (y - 1) % NUM_YAWS], dist[rows, r, c, (y + 1) % NUM_YAWS],
            np.where(w.cells[rows, r + off[:, 0], c + off[:, 1]] == EMPTY, dist[rows, r + off[:, 0], c + off[:, 1], y],
                     UNREACHABLE),
            np.where(w.cells[rows, r - off[:, 0], c - off[:, 1]] == EMPTY, dist[rows, r - off[:, 0], c - off[:, 1], y],
                     UNREACHABLE),
        ], 1)
        action = np.array([LOOK_LEFT, LOOK_RIGHT, MOVE_FORWARD, MOVE_BACKWARD])[options.argmin(1)]
        at_goal = dist[rows, r, c, y] == 0
        act_there = np.where(verb == PICK_UP, PICK_UP_ACTION, np.where(verb == TRANSFORM, TRANSFORM_ACTION, NO_OP))
        action = np.where(at_goal, np.where(verb == VISIT, NO_OP, act_there), action)
        # Cut off (a green block in a corridor): wait for it to vanish.
        return np.where(dist[rows, r, c, y] >= UNREACHABLE, NO_OP, action)


def evaluate(agent: str, split: str, episodes: int, seed: int = 0, batch: int = 250) -> dict:
    """Mean return, success rate and steps (mean and most) of an expert over `episodes` episodes of the split."""
    from .world import World3DConfig
    if agent not in AGENTS:
        raise ValueError(f"unknown 3D expert {agent!r} (known: {', '.join(AGENTS)})")
    batch = min(batch, episodes)
    world = BatchedWorld3D(batch, World3DConfig(split=split), seed=seed)
    world.reset()
    expert = Expert3D(world, near_optimal=agent == "near_optimal")
    returns, successes, steps = [], [], []
    started = batch  # episodes begun; rows stop counting once `episodes` have begun
    counting = np.ones(batch, dtype=bool)
    while counting.any():
        _, _, done, info = world.step(expert.act())
        finished = np.flatnonzero(done & counting)
        returns += info.episode_return[finished].tolist()
        successes += info.success[finished].tolist()
        steps += info.steps[finished].tolist()
        for row in finished:
            if started < episodes:
                started += 1
            else:
                counting[row] = False
    return {"agent": agent, "split": split, "episodes": len(returns), "seed": seed,
            "reward": float(np.mean(returns)), "success": float(np.mean(successes)), "steps": float(np.mean(steps)),
            "steps_max": int(np.max(steps)), "step_limit": world.max_steps}
