"""Experts of the 3D block world with access to the full state (docs/design.md §8).

Both plan exactly over the agent's (cell, yaw) states: turning and moving cost a step each, and the goal is
any state facing a block of the target colour (then: no-op for `Visit`, since facing it is the visit, else
pick up / transform). Shortest-Path executes the current instruction and ignores the green block;
Near-Optimal goes after the green block (transform) when it is within NEAR_OPTIMAL_GREEN_RADIUS steps and
enough of the episode is left, unless the green block now cuts the floor apart or stands on the only cell
from which some block can be faced: transformed, it would stay as a black block for good, where left alone
it vanishes. Pitch is left level. A plan is recomputed only for rows whose map or goal
changed since the last step. Both halves, the choice of subtask (`GreenInterrupt`) and the
plan for it (`SubtaskPlanner`), work on state arrays, so the ROS nodes run the same code at batch size 1.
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


class SubtaskPlanner:
    """Actions for given subtasks from state arrays: the shortest plan to face a block of the subtask's colour,
    then no-op (`Visit`), pick up or transform. Keeps each row's plan while its map and colour stay the same.
    One implementation for the batched experts and the ROS subtask expert (hcrl_ros/rounds/policies.py)."""

    def __init__(self, num_rows: int):
        self._dist = np.full((num_rows, G, G, NUM_YAWS), UNREACHABLE, dtype=np.int32)
        self._planned_cells = np.full((num_rows, G, G), -1, dtype=np.int8)
        self._planned_colour = np.full(num_rows, -1, dtype=np.int64)

    def act(self, cells: np.ndarray, agent: np.ndarray, yaw: np.ndarray, verb: np.ndarray,
            colour: np.ndarray) -> np.ndarray:
        """Actions [B] for subtasks (verb [B], colour [B]) from maps [B, G, G], agent cells [B, 2], yaws [B]."""
        stale = (cells != self._planned_cells).reshape(len(cells), -1).any(1) | (colour != self._planned_colour)
        rows = np.flatnonzero(stale)
        if len(rows):
            self._dist[rows] = steps_to_face(cells[rows], colour[rows])
            self._planned_cells[rows] = cells[rows]
            self._planned_colour[rows] = colour[rows]
        dist = self._dist
        rows, r, c, y = np.arange(len(cells)), agent[:, 0], agent[:, 1], yaw
        off = YAW_OFFSETS[y]
        options = np.stack([
            dist[rows, r, c, (y - 1) % NUM_YAWS], dist[rows, r, c, (y + 1) % NUM_YAWS],
            np.where(cells[rows, r + off[:, 0], c + off[:, 1]] == EMPTY, dist[rows, r + off[:, 0], c + off[:, 1], y],
                     UNREACHABLE),
            np.where(cells[rows, r - off[:, 0], c - off[:, 1]] == EMPTY, dist[rows, r - off[:, 0], c - off[:, 1], y],
                     UNREACHABLE),
        ], 1)
        action = np.array([LOOK_LEFT, LOOK_RIGHT, MOVE_FORWARD, MOVE_BACKWARD])[options.argmin(1)]
        at_goal = dist[rows, r, c, y] == 0
        act_there = np.where(verb == PICK_UP, PICK_UP_ACTION, np.where(verb == TRANSFORM, TRANSFORM_ACTION, NO_OP))
        action = np.where(at_goal, np.where(verb == VISIT, NO_OP, act_there), action)
        # Cut off (a green block in a corridor): wait for it to vanish.
        return np.where(dist[rows, r, c, y] >= UNREACHABLE, NO_OP, action)


class GreenInterrupt:
    """Near-Optimal's choice of subtask: [transform, green] instead of the instruction's when the green block is
    within NEAR_OPTIMAL_GREEN_RADIUS steps, enough of the episode is left, and transforming it harms nothing (see
    the module doc). From state arrays; the batched expert and the ROS scripted meta controller use it."""

    def __init__(self, num_rows: int, radius: int = NEAR_OPTIMAL_GREEN_RADIUS,
                 min_steps_left: int = NEAR_OPTIMAL_MIN_STEPS_LEFT):
        self.radius, self.min_steps_left = radius, min_steps_left
        self._green_dist = np.full((num_rows, G, G, NUM_YAWS), UNREACHABLE, dtype=np.int32)
        self._planned_cells = np.full((num_rows, G, G), -1, dtype=np.int8)
        self._harmless = np.ones(num_rows, dtype=bool)

    def choose(self, cells: np.ndarray, agent: np.ndarray, yaw: np.ndarray, steps_left: np.ndarray,
               verb: np.ndarray, colour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(verb [B], colour [B]): the given subtasks, or [transform, green] where Near-Optimal interrupts."""
        rows = np.flatnonzero((cells != self._planned_cells).reshape(len(cells), -1).any(1))
        if len(rows):
            self._green_dist[rows] = steps_to_face(cells[rows], np.full(len(rows), GREEN))
            floor = cells[rows] == EMPTY
            reach = reachable(floor, agent[rows])
            faceable = (cells[rows] < FIRST_BLOCK) | neighbour_of(reach)
            self._harmless[rows] = ((reach == floor) & faceable).reshape(len(rows), -1).all(1)
            self._planned_cells[rows] = cells[rows]
        present = (cells == FIRST_BLOCK + GREEN).reshape(len(cells), -1).any(1)
        here = self._green_dist[np.arange(len(cells)), agent[:, 0], agent[:, 1], yaw]
        chase = present & self._harmless & (here <= self.radius) & (steps_left >= self.min_steps_left)
        return np.where(chase, TRANSFORM, verb), np.where(chase, GREEN, colour)


class Expert3D:
    """Shortest-Path (`near_optimal=False`) or Near-Optimal on a BatchedWorld3D; `act()` gives actions [B]."""

    def __init__(self, world: BatchedWorld3D, near_optimal: bool = False):
        self.world = world
        self.planner = SubtaskPlanner(world.num_envs)
        self.interrupt = GreenInterrupt(world.num_envs) if near_optimal else None

    def act(self) -> np.ndarray:
        w = self.world
        verb, colour = w.current_subtask()
        if self.interrupt is not None:
            verb, colour = self.interrupt.choose(w.cells, w.agent, w.yaw, w.max_steps - w.steps, verb, colour)
        return self.planner.act(w.cells, w.agent, w.yaw, verb, colour)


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
