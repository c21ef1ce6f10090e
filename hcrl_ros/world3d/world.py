"""The batched 3D block world: B first-person episodes stepped at once with NumPy array code
(paper §6.5; docs/design.md §8 fixes what the paper leaves open).

Rules:
- 9 actions: no-op, look left / right (yaw -/+ 90 degrees), look up / down (pitch +/- 45 degrees, 3 levels),
  move forward / backward one cell along the yaw, pick up (removes the block in front), transform (turns
  the block in front black). "In front" is the cell next to the agent along its yaw, whatever the pitch.
- Walls and blocks stop movement; walls cannot be picked up or transformed.
- -0.1 every step, +0.9 for transforming the green block, +1 when the last instruction is done (the episode
  ends); the episode also ends at the step limit (the 2D world's rewards).
- The green block: at most one; while absent it appears on a random empty cell (not the agent's) with a
  fixed probability per step, and vanishes after `green_lifetime` steps unless picked up or transformed.
- Instructions advance strictly in order. `Visit X` is done while the agent faces an X (the block in front
  after the step); `Pick up X` / `Transform X` when it picks up / transforms an X. After an instruction is
  done, the following `Visit`s that already hold (the block faced) are done in the same step.

Finished episodes are reset inside `step` from a pool of generated episodes; the observation is the
first-person image [B, 3, 64, 64] uint8 from `render.BatchRenderer`. `top_down_grid` gives the map seen from
above as binary channels (what the ROS Observation carries, docs/design.md §8), `state_from_top_down` reads it
back, and `events_from_states` + `subtask_done` are the termination oracle on two such states.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..world.world import EpisodePool, StepInfo, check_action_batch, load_rows, start_episode_counters
from . import generation
from .blocks import (
    BLACK, EMPTY, ENEMY_TRANSFORM_REWARD, FIRST_BLOCK, GREEN, GREEN_APPEAR_PROB, GREEN_LIFETIME, GRID_SIZE,
    LIST_DONE_REWARD, LOOK_DOWN, LOOK_LEFT, LOOK_RIGHT, LOOK_UP, MOVE_BACKWARD, MOVE_FORWARD, NUM_ACTIONS,
    NUM_COLOURS, PICK_UP, PICK_UP_ACTION, STEP_PENALTY, TRANSFORM_ACTION, VISIT, WALL, YAW_OFFSETS,
)
from .render import BatchRenderer, check_poses
from .tasks import MAX_INSTRUCTIONS, Instruction3D, get_split

G = GRID_SIZE
# Channels of the top-down grid: wall, the block colours in COLOURS order, agent.
TOP_DOWN_CHANNELS = 1 + NUM_COLOURS + 1
AGENT_CHANNEL = TOP_DOWN_CHANNELS - 1


def top_down_grid(cells: np.ndarray, agent: np.ndarray) -> np.ndarray:
    """uint8 [B, 9, G, G]: the maps `cells` [B, G, G] from above, one binary channel per wall / colour, then the
    agent's cell (`agent` [B, 2])."""
    cells = np.asarray(cells)
    codes = np.arange(WALL, FIRST_BLOCK + NUM_COLOURS)[None, :, None, None]  # WALL, then each colour's code
    grid = np.zeros((len(cells), TOP_DOWN_CHANNELS, G, G), dtype=np.uint8)
    grid[:, :AGENT_CHANNEL] = cells[:, None] == codes
    grid[np.arange(len(cells)), AGENT_CHANNEL, agent[:, 0], agent[:, 1]] = 1
    return grid


def state_from_top_down(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cells [G, G] int8, agent [2] int64) of one top-down grid [9, G, G]; ValueError when it is not one: a
    value other than 0 / 1, a cell with two contents, not exactly one agent."""
    grid = np.asarray(grid)
    if grid.shape != (TOP_DOWN_CHANNELS, G, G):
        raise ValueError(f"top-down grid shape {grid.shape}, expected {(TOP_DOWN_CHANNELS, G, G)}")
    if grid.max(initial=0) > 1:
        raise ValueError(f"top-down grid value {int(grid.max())} is not binary")
    contents = grid[:AGENT_CHANNEL].sum(0)
    if contents.max() > 1:
        r, c = np.argwhere(contents > 1)[0]
        raise ValueError(f"top-down grid cell ({r}, {c}) holds {int(contents[r, c])} walls or blocks")
    agents = np.argwhere(grid[AGENT_CHANNEL])
    if len(agents) != 1:
        raise ValueError(f"top-down grid has {len(agents)} agent cells, expected 1")
    codes = np.concatenate([[WALL], FIRST_BLOCK + np.arange(NUM_COLOURS)]).astype(np.int8)
    cells = np.where(contents == 1, codes[grid[:AGENT_CHANNEL].argmax(0)], EMPTY).astype(np.int8)
    return cells, agents[0].astype(np.int64)


def front_cells(agent: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row [B], column [B]) of the cell in front of each agent (inside the map: the ring is walls)."""
    offset = YAW_OFFSETS[yaw]
    return agent[:, 0] + offset[:, 0], agent[:, 1] + offset[:, 1]


def facing_colours(cells: np.ndarray, agent: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """int64 [B]: colour of the block in front of each agent, -1 for none."""
    fr, fc = front_cells(agent, yaw)
    code = cells[np.arange(len(cells)), fr, fc].astype(np.int64)
    return np.where(code >= FIRST_BLOCK, code - FIRST_BLOCK, -1)


def events_from_states(prev_cells, prev_agent, prev_yaw, actions, cells, agent, yaw):
    """(visited, picked, transformed) [B] of the steps prev --actions--> now, by the world's rules: the colour
    faced after the step; the colour of the block in front before a pick up / transform (either acts on any
    block there); -1 for none. The states are maps [B, G, G], agent cells [B, 2] and yaws [B]."""
    before = facing_colours(prev_cells, prev_agent, prev_yaw)
    actions = np.asarray(actions)
    picked = np.where(actions == PICK_UP_ACTION, before, -1)
    transformed = np.where(actions == TRANSFORM_ACTION, before, -1)
    return facing_colours(cells, agent, yaw), picked, transformed


def subtask_done(verb, colour, visited, picked, transformed) -> np.ndarray:
    """bool [B]: did the step accomplish subtask (verb, colour)? The termination oracle (as the 2D world's)."""
    verb = np.asarray(verb)
    event = np.where(verb == VISIT, visited, np.where(verb == PICK_UP, picked, transformed))
    return event == np.asarray(colour)


@dataclass(frozen=True)
class World3DConfig:
    """What episodes look like: a split's lists, or one fixed list (`instructions`)."""
    split: str = "train"
    num_instructions: tuple[int, ...] | None = None  # lengths drawn uniformly; default: the split's maximum
    instructions: tuple[Instruction3D, ...] | None = None
    max_steps: int | None = None  # default: the split's limit
    wall_density: tuple[float, float] = (0.0, 0.2)    # of the cells inside the outer ring
    block_density: tuple[float, float] = (0.0, 0.1)  # extra blocks beyond the list's, ditto
    max_blocks_per_colour: int = 2  # extra blocks of a colour beyond what the list needs
    green_appear_prob: float = GREEN_APPEAR_PROB
    green_lifetime: int = GREEN_LIFETIME

    def __post_init__(self):
        split = get_split(self.split)
        for n in self.num_instructions or ():
            if not 1 <= n <= split.max_instructions:
                raise ValueError(f"num_instructions {n} outside 1..{split.max_instructions} of split {self.split!r}")
        if self.instructions is not None and not 1 <= len(self.instructions) <= MAX_INSTRUCTIONS:
            raise ValueError(f"an instruction list holds 1..{MAX_INSTRUCTIONS} instructions, "
                             f"got {len(self.instructions)}")
        for name in ("wall_density", "block_density"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 0.5:
                raise ValueError(f"{name} {(lo, hi)} must satisfy 0 <= low <= high <= 0.5")
        if not 0.0 <= self.green_appear_prob <= 1.0:
            raise ValueError(f"green_appear_prob {self.green_appear_prob} outside 0..1")
        if self.green_lifetime < 1:
            raise ValueError(f"green_lifetime must be >= 1, got {self.green_lifetime}")

    @property
    def step_limit(self) -> int:
        return self.max_steps if self.max_steps is not None else get_split(self.split).max_steps

    @property
    def lengths(self) -> tuple[int, ...]:
        return self.num_instructions or (get_split(self.split).max_instructions,)


class BatchedWorld3D:
    """B episodes of the 3D block world. `reset()` once, then `step(actions)` forever (auto-reset)."""

    def __init__(self, num_envs: int, config: World3DConfig = World3DConfig(), seed: int | None = 0,
                 pool_size: int | None = None, renderer: BatchRenderer | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = B = num_envs
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.max_steps = config.step_limit
        self.renderer = renderer or BatchRenderer()
        self._pool = EpisodePool(pool_size or max(64, min(4 * B, 8192)), generation.Episodes3D.concatenate)
        self.cells = np.zeros((B, G, G), dtype=np.int8)
        self.agent = np.zeros((B, 2), dtype=np.int64)
        self.yaw = np.zeros(B, dtype=np.int64)
        self.pitch = np.zeros(B, dtype=np.int64)
        self.green_age = np.full(B, -1, dtype=np.int64)  # -1: no green block
        self.green_pos = np.zeros((B, 2), dtype=np.int64)
        self.instructions = np.zeros((B, MAX_INSTRUCTIONS, 2), dtype=np.int64)
        self.num_instructions = np.zeros(B, dtype=np.int64)
        self.current_instruction = np.zeros(B, dtype=np.int64)
        self.steps = np.zeros(B, dtype=np.int64)
        self.episode_return = np.zeros(B, dtype=np.float64)
        self.episode_id = np.zeros(B, dtype=np.int64)
        self.obs = np.zeros((B, 3, self.renderer.size, self.renderer.size), dtype=np.uint8)
        self._terminal_obs = np.zeros_like(self.obs)
        # The state behind each terminal image (the map, the agent's cell, yaw and pitch), as _terminal_obs.
        self.terminal_cells = np.zeros_like(self.cells)
        self.terminal_agent, self.terminal_yaw = np.zeros_like(self.agent), np.zeros_like(self.yaw)
        self.terminal_pitch = np.zeros_like(self.pitch)
        self._rows = np.arange(B)
        self._fixed = None if config.instructions is None else np.array(
            [(i.verb, i.colour) for i in config.instructions], dtype=np.int64)

    # ------------------------------------------------------------------ episodes
    def _generate(self, n: int) -> generation.Episodes3D:
        c = self.config
        return generation.generate(
            self.rng, n, split=get_split(c.split), lengths=c.lengths, fixed_list=self._fixed,
            wall_density=c.wall_density, block_density=c.block_density,
            max_blocks_per_colour=c.max_blocks_per_colour)

    def reset(self) -> np.ndarray:
        """Start a fresh episode in every row; returns the observation buffer [B, 3, 64, 64] uint8."""
        self._reset_rows(self._rows)
        return self.obs

    def load_episodes(self, episodes: generation.Episodes3D, rows=None) -> np.ndarray:
        """Start the given episodes in `rows` (default: all) instead of generated ones."""
        rows = load_rows(rows, len(episodes), self.num_envs)
        check_poses(episodes.cells, episodes.agent, episodes.yaw, np.zeros(len(rows), dtype=np.int64))
        if ((episodes.cells == FIRST_BLOCK + GREEN).reshape(len(rows), -1).sum(1) > 1).any():
            raise ValueError("at most one green block per episode")
        self._reset_rows(rows, episodes)
        return self.obs

    def _reset_rows(self, rows: np.ndarray, ep: generation.Episodes3D | None = None):
        ep = self._pool.draw(len(rows), self._generate) if ep is None else ep
        self.cells[rows] = ep.cells
        self.agent[rows] = ep.agent
        self.yaw[rows] = ep.yaw
        self.pitch[rows] = 0
        start_episode_counters(self, rows, ep)
        green = np.argwhere(ep.cells == FIRST_BLOCK + GREEN)  # (row in ep, r, c); at most one per row
        self.green_age[rows] = -1
        self.green_age[rows[green[:, 0]]] = 0
        self.green_pos[rows[green[:, 0]]] = green[:, 1:]
        self.obs[rows] = self.renderer.render(self.cells[rows], self.agent[rows], self.yaw[rows], self.pitch[rows])

    # ------------------------------------------------------------------ step
    def check_actions(self, actions) -> np.ndarray:
        return check_action_batch(actions, self.num_envs, NUM_ACTIONS)

    def front(self) -> tuple[np.ndarray, np.ndarray]:
        """(row [B], column [B]) of the cell in front of each agent (inside the map: the ring is walls)."""
        return front_cells(self.agent, self.yaw)

    def facing_colour(self) -> np.ndarray:
        """int64 [B]: colour of the block in front, -1 for none."""
        return facing_colours(self.cells, self.agent, self.yaw)

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, StepInfo]:
        """Apply one action per episode. Returns (obs [B,3,64,64] uint8, reward [B] float32, done [B] bool,
        info). The obs buffer is the world's own: copy it to keep it. Rows that finished were already reset:
        obs shows their next episode, info describes the one that ended (its last image in
        info.terminal_observation)."""
        a = self.check_actions(actions)
        rows = self._rows
        reward = np.full(self.num_envs, STEP_PENALTY)

        self.yaw = (self.yaw + (a == LOOK_RIGHT) - (a == LOOK_LEFT)) % 4
        self.pitch = np.clip(self.pitch + (a == LOOK_UP) - (a == LOOK_DOWN), -1, 1)
        m = np.flatnonzero((a == MOVE_FORWARD) | (a == MOVE_BACKWARD))
        if len(m):
            sign = np.where(a[m] == MOVE_FORWARD, 1, -1)[:, None]
            target = self.agent[m] + sign * YAW_OFFSETS[self.yaw[m]]
            ok = self.cells[m, target[:, 0], target[:, 1]] == EMPTY
            self.agent[m[ok]] = target[ok]

        picked = np.full(self.num_envs, -1, dtype=np.int64)
        transformed = np.full(self.num_envs, -1, dtype=np.int64)
        k = np.flatnonzero((a == PICK_UP_ACTION) | (a == TRANSFORM_ACTION))
        if len(k):
            fr, fc = (x[k] for x in self.front())
            code = self.cells[k, fr, fc].astype(np.int64)
            ok = code >= FIRST_BLOCK
            k, fr, fc, colour = k[ok], fr[ok], fc[ok], code[ok] - FIRST_BLOCK
            is_transform = a[k] == TRANSFORM_ACTION
            picked[k[~is_transform]] = colour[~is_transform]
            transformed[k[is_transform]] = colour[is_transform]
            self.cells[k, fr, fc] = np.where(is_transform, FIRST_BLOCK + BLACK, EMPTY)
            was_green = colour == GREEN
            self.green_age[k[was_green]] = -1
            reward[k[is_transform & was_green]] += ENEMY_TRANSFORM_REWARD

        self._step_green()
        visited = self.facing_colour()

        before = self.current_instruction.copy()
        verb, colour = self.current_subtask()
        done_now = (self.current_instruction < self.num_instructions) & subtask_done(
            verb, colour, visited, picked, transformed)
        self.current_instruction += done_now
        if done_now.any():
            self._cascade(rows[done_now], visited)

        self.steps += 1
        success = (self.current_instruction >= self.num_instructions) & (before < self.num_instructions)
        reward[success] += LIST_DONE_REWARD
        timeout = ~success & (self.steps >= self.max_steps)
        done = success | timeout
        self.episode_return += reward
        info = StepInfo(success=success, timeout=timeout, steps=self.steps.copy(),
                        episode_return=self.episode_return.copy(),
                        instructions_completed=self.current_instruction.copy(),
                        num_instructions=self.num_instructions.copy(), visited=visited, picked=picked,
                        transformed=transformed)
        self.obs[:] = self.renderer.render(self.cells, self.agent, self.yaw, self.pitch)
        if done.any():
            finished = rows[done]
            self._terminal_obs[finished] = self.obs[finished]
            info.terminal_observation = self._terminal_obs
            self.terminal_cells[finished], self.terminal_agent[finished] = self.cells[finished], self.agent[finished]
            self.terminal_yaw[finished], self.terminal_pitch[finished] = self.yaw[finished], self.pitch[finished]
            self._reset_rows(finished)
        return self.obs, reward.astype(np.float32), done, info

    def current_subtask(self) -> tuple[np.ndarray, np.ndarray]:
        """(verb [B], colour [B]) of each episode's current instruction (the last one once all are done)."""
        i = np.minimum(self.current_instruction, np.maximum(self.num_instructions - 1, 0))
        cur = self.instructions[self._rows, i]
        return cur[:, 0], cur[:, 1]

    def _cascade(self, rows, visited):
        """After an instruction is done, the next `Visit`s of the colour faced are done too."""
        while len(rows):
            rows = rows[self.current_instruction[rows] < self.num_instructions[rows]]
            cur = self.instructions[rows, self.current_instruction[rows]]
            rows = rows[(cur[:, 0] == VISIT) & (cur[:, 1] == visited[rows])]
            self.current_instruction[rows] += 1

    def _step_green(self):
        c = self.config
        alive = np.flatnonzero(self.green_age >= 0)
        if len(alive):
            self.green_age[alive] += 1
            old = alive[self.green_age[alive] >= c.green_lifetime]
            self.cells[old, self.green_pos[old, 0], self.green_pos[old, 1]] = EMPTY
            self.green_age[old] = -1
        if c.green_appear_prob > 0:
            absent = np.flatnonzero((self.green_age < 0) & (self.rng.random(self.num_envs) < c.green_appear_prob))
            if len(absent):
                free = self.cells[absent] == EMPTY
                free[np.arange(len(absent)), self.agent[absent, 0], self.agent[absent, 1]] = False
                cells = generation.pick_cells(self.rng, free)
                ok = cells[:, 0] >= 0
                absent, cells = absent[ok], cells[ok]
                self.cells[absent, cells[:, 0], cells[:, 1]] = FIRST_BLOCK + GREEN
                self.green_pos[absent] = cells
                self.green_age[absent] = 0

    # ------------------------------------------------------------------ views
    def instruction_list(self, row: int) -> list[Instruction3D]:
        return [Instruction3D(int(v), int(c)) for v, c in self.instructions[row, : self.num_instructions[row]]]

