"""The batched instruction-execution grid world: B episodes stepped at once with NumPy array code.

Rules (paper section 6.1 and appendix D; docs/design.md §3 fixes what the paper leaves open):
- 13 actions: no-op, move N/S/W/E, pick up N/S/W/E, transform N/S/W/E (acting on the adjacent cell).
- Blocks and the map edge stop movement; water does not but costs -0.3 on entering. The agent may stand on
  an object; a cell holds at most one object.
- -0.1 every step, +0.9 for transforming the enemy, +1 when the last instruction is done (the episode ends);
  the episode also ends at the step limit.
- The enemy: at most one; appears on a random empty cell with a fixed probability per step while absent,
  moves to a random free neighbour (no block, object or agent) every step after the agent acts, unless the
  agent stands on it, and vanishes after `enemy_lifetime` steps.
- Instructions advance strictly in order. `Visit X` is done while the agent stands on an X; `Pick up X` /
  `Transform X` when the agent picks up / transforms an X; `... all X` when no X is left. After an
  instruction is done, the following ones that already hold by state (a visit of the cell the agent stands
  on, an `all` whose target is gone) are done in the same step.
- Forgiving world: whenever the current instruction is not an `all` one and its target has no instance, one
  is placed on a random empty cell.

Finished episodes are reset inside `step` from a pool of pre-generated episodes (see generation.py), so a
caller only ever calls `step`. The observation buffer is updated in place, cell by cell.

Batch size one (the ROS env node, the Gymnasium env) runs the same rules on Python scalars, `_step_one`: NumPy
costs a microsecond or more per call on a 10 x 10 grid whatever the batch, so the array code spends most of
a B = 1 step on call overhead. It reads the same tables and constants, shares the cell updates, the enemy's
random draws (same generator, same order) and the resets, and test/test_world_fastpath.py checks it step
for step against `step_batched` on random episodes (docs/design.md §3).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import generation
from .objects import (
    ACTIONS, AGENT_CHANNEL, BLOCK_CHANNEL, ENEMY, ENEMY_APPEAR_PROB, ENEMY_LIFETIME,
    ENEMY_TRANSFORM_REWARD, FIRST_MOVE, FIRST_OBJECT_CHANNEL, FIRST_PICK_UP, FIRST_TRANSFORM, GRID_SIZE,
    LIST_DONE_REWARD, NEIGHBOUR, NUM_ACTIONS, NUM_CHANNELS, NUM_OBJECTS, PICK_UP, STEP_PENALTY, TRANSFORM,
    TRANSFORM_RESULT, VISIT, WATER_CHANNEL, WATER_PENALTY,
)
from .tasks import (
    KIND_IS_ALL, KIND_VERB, MAX_INSTRUCTIONS, MAX_LIST_LENGTH, SUBTASK_SETS, TABLE4_SUBTASK_SETS, Instruction,
    get_split, world_verb,
)

G = GRID_SIZE
SUBTASK_MAX_STEPS = 50  # step limit of single-subtask episodes (Table 8 gives limits for lists only)
_VISIT_KIND, _PICK_UP_KIND, _TRANSFORM_KIND = 0, 1, 2
GG = G * G
_OBJECT_IDS = np.arange(NUM_OBJECTS, dtype=np.int8)[None, :, None, None]
# `step` works on flat cell indices (r * G + c) into raveled views of its arrays, with NEIGHBOUR (objects.py):
# one index array per lookup is much cheaper in NumPy than several; an index base + (-1) (off the grid) lands
# on a valid element whose value is always masked out.
# The same tables as Python lists, for the batch-size-one step (a list index costs a tenth of an array's).
_NEIGHBOUR_LIST = NEIGHBOUR.tolist()
_TRANSFORM_RESULT_LIST = TRANSFORM_RESULT.tolist()
_KIND_VERB_LIST = KIND_VERB.tolist()
_KIND_IS_ALL_LIST = KIND_IS_ALL.tolist()


def load_rows(rows, num_episodes: int, num_envs: int) -> np.ndarray:
    """The rows `load_episodes` starts `num_episodes` given episodes in (None: all `num_envs`), as int64, or
    ValueError: one episode per row, distinct rows in range (the 2D and the 3D world)."""
    rows = np.arange(num_envs) if rows is None else np.atleast_1d(np.asarray(rows, dtype=np.int64))
    if num_episodes != len(rows):
        raise ValueError(f"{num_episodes} episodes for {len(rows)} rows")
    if len(np.unique(rows)) != len(rows) or ((rows < 0) | (rows >= num_envs)).any():
        raise ValueError(f"rows must be distinct and in 0..{num_envs - 1}, got {rows.tolist()}")
    return rows


def check_action_batch(actions, num_envs: int, num_actions: int) -> np.ndarray:
    """`actions` as int64 [num_envs] ids in 0..num_actions-1, or ValueError saying what is wrong (the 2D and
    the 3D world's step)."""
    a = np.asarray(actions)
    if a.shape != (num_envs,):
        raise ValueError(f"expected an action batch of shape ({num_envs},), got shape {a.shape}")
    if a.dtype.kind not in "iu":  # np.issubdtype(a.dtype, np.integer), at a tenth of its cost
        raise ValueError(f"actions must be integers, got dtype {a.dtype} (first value {a.flat[0].item()!r})")
    if num_envs == 1 and 0 <= a.item() < num_actions:  # the common batch-size-one case without array ops
        return a.astype(np.int64, copy=False)
    bad = (a < 0) | (a >= num_actions)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"action {int(a[i])} (episode {i}) out of range 0..{num_actions - 1}")
    return a.astype(np.int64, copy=False)


def start_episode_counters(world, rows: np.ndarray, ep) -> None:
    """What a batched world (2D or 3D) sets for each of `rows` starting an episode of `ep`: its instruction
    list, none of it done, no step taken, no return yet, the row's next episode id."""
    world.instructions[rows] = ep.instructions
    world.num_instructions[rows] = ep.num_instructions
    world.current_instruction[rows] = 0
    world.steps[rows] = 0
    world.episode_return[rows] = 0.0
    world.episode_id[rows] += 1


class EpisodePool:
    """Episodes generated `size` at a time and handed out in order: what a world's resets draw from (a block at
    a time is what makes resetting a few rows cheap)."""

    def __init__(self, size: int, concatenate):
        self.size = size
        self._concatenate = concatenate
        self._episodes = None
        self._next = 0

    def draw(self, k: int, generate):
        """The next `k` episodes; `generate(size)` makes more when the pool runs out (the world's method: the
        pool holds no reference back to its world)."""
        parts = []
        while k:
            if self._episodes is None or self._next >= len(self._episodes):
                self._episodes = generate(self.size)
                self._next = 0
            take = min(k, len(self._episodes) - self._next)
            parts.append(self._episodes.take(slice(self._next, self._next + take)))
            self._next += take
            k -= take
        return parts[0] if len(parts) == 1 else self._concatenate(parts)


def _concatenate_episodes(parts: list[generation.Episodes]) -> generation.Episodes:
    return generation.Episodes(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in vars(parts[0])})


@dataclass(frozen=True)
class WorldConfig:
    """What episodes look like. Exactly one task source: `instructions` (a fixed list), `subtasks`
    (single-subtask episodes drawn from these (verb, object) pairs or the name of a Table 6 set), or `split`."""
    split: str = "train"
    num_instructions: tuple[int, ...] | None = None  # lengths drawn uniformly (1..MAX_LIST_LENGTH); default:
    # the split's maximum
    subtasks: tuple[tuple[int, int], ...] | str | None = None
    instructions: tuple[Instruction, ...] | None = None
    max_steps: int | None = None  # default: the split's limit for the longest list (Split.step_limit), or
    # SUBTASK_MAX_STEPS
    map_sizes: tuple[int, ...] = (10,)
    block_density: tuple[float, float] = (0.0, 0.1)
    water_density: tuple[float, float] = (0.0, 0.1)
    object_density: tuple[float, float] = (0.0, 0.3)  # the original world's density (appendix F)
    # At most this many instances of a type beyond what the list needs (0: no cap). Not in the paper: 2 brings
    # the experts' success on the train split to the paper's (docs/experiments.md §1).
    max_objects_per_type: int = 2
    forgiving: bool = False
    enemy_appear_prob: float = ENEMY_APPEAR_PROB
    enemy_lifetime: int = ENEMY_LIFETIME

    def __post_init__(self):
        get_split(self.split)
        if self.num_instructions is not None:
            for n in self.num_instructions:
                if not 1 <= n <= MAX_LIST_LENGTH:
                    raise ValueError(f"num_instructions {n} outside 1..{MAX_LIST_LENGTH}")
        if isinstance(self.subtasks, str) and self.subtasks not in SUBTASK_SETS:
            raise ValueError(f"unknown subtask set {self.subtasks!r} (known: {', '.join(SUBTASK_SETS)})")
        if self.instructions is not None and not 1 <= len(self.instructions) <= MAX_LIST_LENGTH:
            raise ValueError(f"an instruction list holds 1..{MAX_LIST_LENGTH} instructions, "
                             f"got {len(self.instructions)}")
        for size in self.map_sizes:
            if not 3 <= size <= G:
                raise ValueError(f"map size {size} outside 3..{G}")

    @property
    def step_limit(self) -> int:
        if self.max_steps is not None:
            return self.max_steps
        if self.subtasks is not None:
            return SUBTASK_MAX_STEPS
        return get_split(self.split).step_limit(self.longest_list)

    @property
    def lengths(self) -> tuple[int, ...]:
        return self.num_instructions or (get_split(self.split).max_instructions,)

    @property
    def longest_list(self) -> int:
        return len(self.instructions) if self.instructions is not None else max(self.lengths)

    @property
    def list_slots(self) -> int:
        """Width of the world's instruction arrays: the longest list, at least MAX_INSTRUCTIONS (so every
        world of Table 8's splits has the same shape)."""
        return max(MAX_INSTRUCTIONS, self.longest_list)

    @property
    def subtask_array(self) -> np.ndarray | None:
        if self.subtasks is None:
            return None
        pairs = SUBTASK_SETS[self.subtasks] if isinstance(self.subtasks, str) else self.subtasks
        return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


@dataclass
class StepInfo:
    """Per-episode facts about the step just taken, before finished episodes were reset. Shapes [B]."""
    success: np.ndarray                 # bool: every instruction done (the episode ended with +1)
    timeout: np.ndarray                 # bool: the step limit ended it
    steps: np.ndarray                   # int: steps taken in the episode so far (final for done rows)
    episode_return: np.ndarray          # float: return so far (final for done rows)
    instructions_completed: np.ndarray  # int
    num_instructions: np.ndarray        # int
    # What the agent did this step (-1 for nothing): the object it stands on after the step, the object
    # it picked up, the object it transformed. `subtask_done` reads these.
    visited: np.ndarray
    picked: np.ndarray
    transformed: np.ndarray
    # [B, 18, G, G]: the last observation of each episode that ended this step, valid at the done rows
    # only (other rows hold stale frames) and until the next step; None when no episode ended.
    terminal_observation: np.ndarray | None = field(default=None, repr=False)

    def subtask_done(self, verb: np.ndarray, obj: np.ndarray) -> np.ndarray:
        return subtask_done(verb, obj, self.visited, self.picked, self.transformed)

    def scalars(self, row: int) -> dict[str, bool | int | float]:
        """The facts of episode `row` as Python scalars (a Gymnasium env's `info`), the observation left out."""
        return dict(success=bool(self.success[row]), timeout=bool(self.timeout[row]), steps=int(self.steps[row]),
                    episode_return=float(self.episode_return[row]),
                    instructions_completed=int(self.instructions_completed[row]),
                    num_instructions=int(self.num_instructions[row]), visited=int(self.visited[row]),
                    picked=int(self.picked[row]), transformed=int(self.transformed[row]))


def subtask_done(verb, obj, visited, picked, transformed) -> np.ndarray:
    """bool [B]: did the last step accomplish subtask (verb, obj)? This is the termination oracle. [interact, X]
    (Table 4) is done by its group's verb's event."""
    verb = world_verb(verb, obj)
    event = np.where(verb == VISIT, visited, np.where(verb == PICK_UP, picked, transformed))
    return event == obj


class BatchedWorld:
    """B episodes of the grid world. `reset()` once, then `step(actions)` forever (auto-reset)."""

    def __init__(self, num_envs: int, config: WorldConfig = WorldConfig(), seed: int | None = 0,
                 pool_size: int | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = B = num_envs
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.max_steps = config.step_limit
        self._pool = EpisodePool(pool_size or max(64, min(4 * B, 8192)), _concatenate_episodes)
        self.obs = np.zeros((B, NUM_CHANNELS, G, G), dtype=np.uint8)
        self._terminal_obs = np.zeros_like(self.obs)
        self.objects = np.full((B, G, G), -1, dtype=np.int8)
        self.block = np.zeros((B, G, G), dtype=bool)
        self.water = np.zeros((B, G, G), dtype=bool)
        self.agent = np.zeros((B, 2), dtype=np.int64)
        self.counts = np.zeros((B, NUM_OBJECTS), dtype=np.int64)  # instances of each object type
        self.enemy_age = np.full(B, -1, dtype=np.int64)            # -1: no enemy
        self.enemy_pos = np.zeros((B, 2), dtype=np.int64)
        self.instructions = np.zeros((B, config.list_slots, 2), dtype=np.int64)
        self.num_instructions = np.zeros(B, dtype=np.int64)
        self.current_instruction = np.zeros(B, dtype=np.int64)  # index of the current instruction
        self.map_size = np.zeros(B, dtype=np.int64)
        self.steps = np.zeros(B, dtype=np.int64)
        self.episode_return = np.zeros(B, dtype=np.float64)
        self.episode_id = np.zeros(B, dtype=np.int64)  # increments on every reset of that row
        self._rows = np.arange(B)
        self._row_cells = self._rows * GG                    # flat offset of each row's grid
        self._row_obs = self._rows * (NUM_CHANNELS * GG)     # ... of its observation
        self._row_counts = self._rows * NUM_OBJECTS          # ... of its counts
        self._row_instructions = self._rows * (config.list_slots * 2)
        # Flat views for `_step_one` (every buffer is updated in place, so they stay valid).
        self._obs_flat, self._objects_flat = self.obs.reshape(-1), self.objects.reshape(-1)
        self._block_flat, self._water_flat = self.block.reshape(-1), self.water.reshape(-1)
        self._counts_flat = self.counts.reshape(-1)

    # ------------------------------------------------------------------ episodes
    def _generate(self, n: int) -> generation.Episodes:
        c = self.config
        split = None if (c.subtasks is not None or c.instructions is not None) else get_split(c.split)
        return generation.generate(
            self.rng, n, split=split, lengths=c.lengths, subtasks=c.subtask_array,
            fixed_list=c.instructions, map_sizes=c.map_sizes, block_density=c.block_density,
            water_density=c.water_density, object_density=c.object_density,
            max_per_type=c.max_objects_per_type, slots=c.list_slots)

    def reset(self) -> np.ndarray:
        """Start a fresh episode in every row; returns the observation buffer [B, 18, G, G] uint8."""
        self._reset_rows(self._rows)
        return self.obs

    def reset_rows(self, rows) -> np.ndarray:
        """Start a fresh episode in `rows` only (an env node aborting some episodes of its batch)."""
        self._reset_rows(np.asarray(rows, dtype=np.int64))
        return self.obs

    def load_episodes(self, episodes: generation.Episodes, rows=None) -> np.ndarray:
        """Start the given episodes (e.g. hand-made maps, see `ansi.parse_layout`) in `rows` (default: all,
        one episode per row) instead of generated ones; later resets draw from the generator again.
        Returns the observation buffer."""
        rows = load_rows(rows, len(episodes), self.num_envs)
        if ((episodes.objects == ENEMY).reshape(len(episodes), -1).sum(1) > 1).any():
            raise ValueError("at most one enemy per episode")
        width, slots = episodes.instructions.shape[1], self.instructions.shape[1]
        if width > slots:
            raise ValueError(f"the episodes' instruction arrays have {width} slots, the world's {slots} "
                             "(WorldConfig.list_slots)")
        if width < slots:
            padded = np.pad(episodes.instructions, ((0, 0), (0, slots - width), (0, 0)))
            episodes = replace(episodes, instructions=padded)
        self._reset_rows(rows, episodes)
        return self.obs

    def _reset_rows(self, rows: np.ndarray, ep: generation.Episodes | None = None):
        ep = self._pool.draw(len(rows), self._generate) if ep is None else ep
        self.objects[rows] = ep.objects
        self.block[rows] = ep.block
        self.water[rows] = ep.water
        self.agent[rows] = ep.agent
        self.map_size[rows] = ep.map_size
        start_episode_counters(self, rows, ep)
        one_hot = ep.objects[:, None] == _OBJECT_IDS  # [k, 15, G, G]
        self.counts[rows] = one_hot.sum((2, 3))
        enemy = np.argwhere(ep.objects == ENEMY)  # [k, 3] (row in ep, r, c); at most one per row
        self.enemy_age[rows] = -1
        self.enemy_age[rows[enemy[:, 0]]] = 0
        self.enemy_pos[rows[enemy[:, 0]]] = enemy[:, 1:]
        obs = np.zeros((len(rows), NUM_CHANNELS, G, G), dtype=np.uint8)
        k = np.arange(len(rows))
        obs[k, AGENT_CHANNEL, ep.agent[:, 0], ep.agent[:, 1]] = 1
        obs[:, BLOCK_CHANNEL] = ep.block
        obs[:, WATER_CHANNEL] = ep.water
        obs[:, FIRST_OBJECT_CHANNEL:] = one_hot
        self.obs[rows] = obs
        if self.config.forgiving:
            self._regenerate_targets(rows)

    # ------------------------------------------------------------------ cell updates (keep obs in sync)
    def _set_object(self, rows, r, c, new):
        """Replace the object at (r, c) of each row with `new` (-1: remove)."""
        self._set_cells(rows, np.asarray(r, dtype=np.int64) * G + c, new)

    def _set_cells(self, rows, cell, new):
        """Replace the object at flat cell `cell` (r * G + c) of each row with `new` (-1: remove). Rows are
        unique within a call."""
        objects = self.objects.reshape(-1)
        obs = self.obs.reshape(-1)
        counts = self.counts.reshape(-1)
        at = rows * GG + cell
        old = objects[at].astype(np.int64)
        had = old >= 0
        obs_at = rows * (NUM_CHANNELS * GG) + FIRST_OBJECT_CHANNEL * GG + cell
        count_at = rows * NUM_OBJECTS
        obs[(obs_at + old * GG)[had]] = 0
        counts[(count_at + old)[had]] -= 1
        new = np.asarray(new, dtype=np.int64)
        has = new >= 0
        obs[(obs_at + new * GG)[has]] = 1
        counts[(count_at + new)[has]] += 1
        objects[at] = new

    def _random_empty_cells(self, rows) -> np.ndarray:
        """A random cell per row with no block, water, object or agent; (-1, -1) where there is none."""
        k = len(rows)
        free = (~(self.block.reshape(-1, GG)[rows] | self.water.reshape(-1, GG)[rows])
                & (self.objects.reshape(-1, GG)[rows] < 0))
        free.reshape(-1)[np.arange(k) * GG + self.agent[rows, 0] * G + self.agent[rows, 1]] = False
        return generation._pick_cells(self.rng, free)

    # ------------------------------------------------------------------ step
    def check_actions(self, actions) -> np.ndarray:
        return check_action_batch(actions, self.num_envs, NUM_ACTIONS)

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, StepInfo]:
        """Apply one action per episode. Returns (obs [B,18,G,G] uint8, reward [B] float32, done [B] bool,
        info). The obs buffer is the world's own, updated in place: copy it to keep it. Rows that finished
        were already reset: obs shows their next episode, info describes the one that ended."""
        a = self.check_actions(actions)
        if self.num_envs == 1:
            return self._step_one(int(a[0]))
        return self.step_batched(a)

    def step_batched(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, StepInfo]:
        """`step` in array code for any B, on checked actions (`check_actions`): the training path, and the
        reference `_step_one` is checked against."""
        rows = self._rows
        reward = np.full(self.num_envs, STEP_PENALTY)
        obs_f, objects_f = self.obs.reshape(-1), self.objects.reshape(-1)
        agent_cell = self.agent[:, 0] * G + self.agent[:, 1]  # kept up to date below

        # Moves.
        m = np.flatnonzero((a >= FIRST_MOVE) & (a < FIRST_PICK_UP))
        if len(m):
            target = NEIGHBOUR[agent_cell[m] * 4 + (a[m] - FIRST_MOVE)]
            at = self._row_cells[m] + target
            ok = (target >= 0) & ~self.block.reshape(-1)[at]
            m, target, at = m[ok], target[ok], at[ok]
            base = self._row_obs[m] + AGENT_CHANNEL * GG
            obs_f[base + agent_cell[m]] = 0
            obs_f[base + target] = 1
            agent_cell[m] = target
            self.agent[m, 0] = target // G
            self.agent[m, 1] = target % G
            reward[m] += WATER_PENALTY * self.water.reshape(-1)[at]

        # Pick up / transform the adjacent object.
        picked = np.full(self.num_envs, -1, dtype=np.int64)
        transformed = np.full(self.num_envs, -1, dtype=np.int64)
        k = np.flatnonzero(a >= FIRST_PICK_UP)
        if len(k):
            act = a[k]
            target = NEIGHBOUR[agent_cell[k] * 4 + (act - FIRST_PICK_UP) % 4]
            obj = objects_f[self._row_cells[k] + target]
            ok = (target >= 0) & (obj >= 0)
            k, act, target, obj = k[ok], act[ok], target[ok], obj[ok].astype(np.int64)
            is_transform = act >= FIRST_TRANSFORM
            picked[k[~is_transform]] = obj[~is_transform]
            transformed[k[is_transform]] = obj[is_transform]
            self._set_cells(k, target, np.where(is_transform, TRANSFORM_RESULT[obj], -1))
            is_enemy = obj == ENEMY
            self.enemy_age[k[is_enemy]] = -1
            reward[k[is_transform & is_enemy]] += ENEMY_TRANSFORM_REWARD

        self._step_enemy(agent_cell)
        visited = objects_f[self._row_cells + agent_cell].astype(np.int64)

        # Instruction progress.
        before = self.current_instruction.copy()
        current = self.current_instruction < self.num_instructions
        kind, obj = self.current_kind_and_object()
        verb = KIND_VERB[kind]
        event = np.where(verb == VISIT, visited, np.where(verb == PICK_UP, picked, transformed))
        done_now = current & np.where(KIND_IS_ALL[kind], self.counts.reshape(-1)[self._row_counts + obj] == 0,
                                      event == obj)
        self.current_instruction += done_now
        if done_now.any():
            self._cascade(rows[done_now])
        if self.config.forgiving:
            self._regenerate_targets(rows[self.current_instruction < self.num_instructions])

        self.steps += 1
        success = (self.current_instruction >= self.num_instructions) & (before < self.num_instructions)
        reward[success] += LIST_DONE_REWARD
        timeout = ~success & (self.steps >= self.max_steps)
        done = success | timeout
        self.episode_return += reward
        info = StepInfo(success=success, timeout=timeout, steps=self.steps.copy(),
                        episode_return=self.episode_return.copy(), instructions_completed=self.current_instruction.copy(),
                        num_instructions=self.num_instructions.copy(), visited=visited, picked=picked,
                        transformed=transformed)
        if done.any():
            finished = rows[done]
            # Only the finished rows are copied (a whole-batch copy cost ~40% of a step at B = 8192).
            self._terminal_obs[finished] = self.obs[finished]
            info.terminal_observation = self._terminal_obs
            self._reset_rows(finished)
        return self.obs, reward.astype(np.float32), done, info

    def _step_one(self, action: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, StepInfo]:
        """`step_batched` at B = 1 on Python scalars (see the module doc): the same rules, tables, random draws
        and return values, statement for statement in the same order."""
        c = self.config
        obs_f, objects_f = self._obs_flat, self._objects_flat
        agent = self.agent[0]
        cell = int(agent[0]) * G + int(agent[1])
        reward = STEP_PENALTY
        picked = transformed = -1
        if FIRST_MOVE <= action < FIRST_PICK_UP:
            target = _NEIGHBOUR_LIST[cell * 4 + action - FIRST_MOVE]
            if target >= 0 and not self._block_flat[target]:
                obs_f[AGENT_CHANNEL * GG + cell] = 0
                obs_f[AGENT_CHANNEL * GG + target] = 1
                cell = target
                agent[0], agent[1] = divmod(target, G)
                if self._water_flat[target]:
                    reward += WATER_PENALTY
        elif action >= FIRST_PICK_UP:
            target = _NEIGHBOUR_LIST[cell * 4 + (action - FIRST_PICK_UP) % 4]
            obj = int(objects_f[target]) if target >= 0 else -1
            if obj >= 0:
                is_transform = action >= FIRST_TRANSFORM
                if is_transform:
                    transformed = obj
                else:
                    picked = obj
                self._set_cell_one(target, _TRANSFORM_RESULT_LIST[obj] if is_transform else -1)
                if obj == ENEMY:
                    self.enemy_age[0] = -1
                    if is_transform:
                        reward += ENEMY_TRANSFORM_REWARD

        self._step_enemy_one(cell)
        visited = int(objects_f[cell])

        # Instruction progress.
        before = current = int(self.current_instruction[0])
        n = int(self.num_instructions[0])
        instructions = self.instructions[0]
        if current < n:
            kind, obj = int(instructions[current, 0]), int(instructions[current, 1])
            verb = _KIND_VERB_LIST[kind]
            if _KIND_IS_ALL_LIST[kind]:
                done_now = self._counts_flat[obj] == 0
            else:
                done_now = (visited if verb == VISIT else picked if verb == PICK_UP else transformed) == obj
            if done_now:  # the cascade: the next ones that already hold by state are done too
                current += 1
                while current < n:
                    kind, obj = int(instructions[current, 0]), int(instructions[current, 1])
                    if not (self._counts_flat[obj] == 0 if _KIND_IS_ALL_LIST[kind]
                            else kind == _VISIT_KIND and objects_f[cell] == obj):
                        break
                    current += 1
                self.current_instruction[0] = current
        if c.forgiving and current < n:
            kind, obj = int(instructions[current, 0]), int(instructions[current, 1])
            if not _KIND_IS_ALL_LIST[kind] and self._counts_flat[obj] == 0:
                self._regenerate_targets(self._rows)

        steps = int(self.steps[0]) + 1
        self.steps[0] = steps
        success = current >= n > before
        if success:
            reward += LIST_DONE_REWARD
        timeout = not success and steps >= self.max_steps
        done = success or timeout
        self.episode_return[0] += reward
        info = StepInfo(success=np.array([success]), timeout=np.array([timeout]), steps=self.steps.copy(),
                        episode_return=self.episode_return.copy(),
                        instructions_completed=self.current_instruction.copy(),
                        num_instructions=self.num_instructions.copy(), visited=np.array([visited]),
                        picked=np.array([picked]), transformed=np.array([transformed]))
        if done:
            self._terminal_obs[0] = self.obs[0]
            info.terminal_observation = self._terminal_obs
            self._reset_rows(self._rows)
        return self.obs, np.array([reward], dtype=np.float32), np.array([done]), info

    def _set_cell_one(self, cell: int, new: int) -> None:
        """`_set_cells` of row 0 of a one-episode world, on scalars."""
        old = int(self._objects_flat[cell])
        plane = FIRST_OBJECT_CHANNEL * GG + cell
        if old >= 0:
            self._obs_flat[plane + old * GG] = 0
            self._counts_flat[old] -= 1
        if new >= 0:
            self._obs_flat[plane + new * GG] = 1
            self._counts_flat[new] += 1
        self._objects_flat[cell] = new

    def _step_enemy_one(self, agent_cell: int) -> None:
        """`_step_enemy` of a one-episode world, on scalars: the same draws from self.rng in the same order."""
        c = self.config
        age = int(self.enemy_age[0])
        if age >= 0:
            age += 1
            pos = int(self.enemy_pos[0, 0]) * G + int(self.enemy_pos[0, 1])
            if age >= c.enemy_lifetime:
                self._set_cell_one(pos, -1)
                age = -1
            else:
                keys = self.rng.random(4)  # drawn for every moving enemy, free neighbours or not
                best, dest = -1.0, -1
                if pos != agent_cell:  # an enemy the agent stands on is caught: it stays
                    for d in range(4):
                        nbr = _NEIGHBOUR_LIST[pos * 4 + d]
                        if (nbr >= 0 and nbr != agent_cell and not self._block_flat[nbr]
                                and self._objects_flat[nbr] < 0 and keys[d] > best):
                            best, dest = keys[d], nbr
                if dest >= 0:
                    obs_f = self._obs_flat
                    plane = (FIRST_OBJECT_CHANNEL + ENEMY) * GG
                    obs_f[plane + pos] = 0
                    obs_f[plane + dest] = 1
                    self._objects_flat[pos] = -1
                    self._objects_flat[dest] = ENEMY
                    self.enemy_pos[0, 0], self.enemy_pos[0, 1] = divmod(dest, G)
            self.enemy_age[0] = age
        if c.enemy_appear_prob > 0 and self.rng.random() < c.enemy_appear_prob and age < 0:
            cell = self._random_empty_cells(self._rows)[0]
            if cell[0] >= 0:
                self._set_cell_one(int(cell[0]) * G + int(cell[1]), ENEMY)
                self.enemy_pos[0] = cell
                self.enemy_age[0] = 0

    def current_kind_and_object(self) -> tuple[np.ndarray, np.ndarray]:
        """(kind [B], object [B]) of each episode's current instruction (the last one once all are done)."""
        at = self._row_instructions + 2 * np.minimum(self.current_instruction, np.maximum(self.num_instructions - 1, 0))
        flat = self.instructions.reshape(-1)
        return flat[at], flat[at + 1]

    def _cascade(self, rows):
        """After an instruction is done, the next ones that already hold by state are done too."""
        while len(rows):
            rows = rows[self.current_instruction[rows] < self.num_instructions[rows]]
            cur = self.instructions[rows, self.current_instruction[rows]]
            kind, obj = cur[:, 0], cur[:, 1]
            standing = self.objects[rows, self.agent[rows, 0], self.agent[rows, 1]]
            holds = np.where(KIND_IS_ALL[kind], self.counts[rows, obj] == 0,
                             (kind == _VISIT_KIND) & (standing == obj))
            rows = rows[holds]
            self.current_instruction[rows] += 1

    def _step_enemy(self, agent_cell=None):
        c = self.config
        if agent_cell is None:
            agent_cell = self.agent[:, 0] * G + self.agent[:, 1]
        alive = np.flatnonzero(self.enemy_age >= 0)
        if len(alive):
            self.enemy_age[alive] += 1
            expired = self.enemy_age[alive] >= c.enemy_lifetime
            old = alive[expired]
            if len(old):
                self._set_cells(old, self.enemy_pos[old, 0] * G + self.enemy_pos[old, 1], -1)
                self.enemy_age[old] = -1
            mover = alive[~expired]
            if len(mover):
                pos = self.enemy_pos[mover, 0] * G + self.enemy_pos[mover, 1]
                nbr = NEIGHBOUR.reshape(GG, 4)[pos]  # [k, 4] cells, -1 off the grid
                at = self._row_cells[mover][:, None] + nbr
                here = agent_cell[mover]
                free = ((nbr >= 0) & ~self.block.reshape(-1)[at] & (self.objects.reshape(-1)[at] < 0)
                        & (nbr != here[:, None]))
                # An enemy the agent stands on is caught: it stays until the agent leaves.
                free &= (pos != here)[:, None]
                keys = np.where(free, self.rng.random(free.shape), -1.0)
                choice = keys.argmax(1)
                can = np.flatnonzero(keys.max(1) >= 0)
                mover, choice = mover[can], choice[can]
                dest = nbr.reshape(-1)[can * 4 + choice]
                # Move the enemy (its cell holds it; `dest` is free): counts are unchanged.
                src = pos[can]
                obs_f = self.obs.reshape(-1)
                enemy_plane = self._row_obs[mover] + (FIRST_OBJECT_CHANNEL + ENEMY) * GG
                obs_f[enemy_plane + src] = 0
                obs_f[enemy_plane + dest] = 1
                objects_f = self.objects.reshape(-1)
                objects_f[self._row_cells[mover] + src] = -1
                objects_f[self._row_cells[mover] + dest] = ENEMY
                self.enemy_pos[mover, 0] = dest // G
                self.enemy_pos[mover, 1] = dest % G
        if c.enemy_appear_prob > 0:
            absent = np.flatnonzero((self.enemy_age < 0) & (self.rng.random(self.num_envs) < c.enemy_appear_prob))
            if len(absent):
                cells = self._random_empty_cells(absent)
                ok = cells[:, 0] >= 0
                absent, cells = absent[ok], cells[ok]
                self._set_cells(absent, cells[:, 0] * G + cells[:, 1], ENEMY)
                self.enemy_pos[absent] = cells
                self.enemy_age[absent] = 0

    def _regenerate_targets(self, rows):
        """Forgiving world: place an instance of the current instruction's target where none is left (not for
        an `all` instruction). Only the current one's: an X placed for a later instruction right after
        `Pick up all X` was done showed the agent an X as if that instruction were not done."""
        if not len(rows):
            return
        kind, obj = (x[rows] for x in self.current_kind_and_object())
        missing = ~KIND_IS_ALL[kind] & (self.counts[rows, obj] == 0)
        rows, obj = rows[missing], obj[missing]
        for target in np.unique(obj):
            sub = rows[obj == target]
            cells = self._random_empty_cells(sub)
            ok = cells[:, 0] >= 0
            sub, cells = sub[ok], cells[ok]
            self._set_object(sub, cells[:, 0], cells[:, 1], np.full(len(sub), target))
            if target == ENEMY:
                self.enemy_pos[sub] = cells
                self.enemy_age[sub] = 0

    # ------------------------------------------------------------------ views
    def instruction_list(self, row: int) -> list[Instruction]:
        return [Instruction(int(k), int(o)) for k, o in self.instructions[row, : self.num_instructions[row]]]

    def current_subtask(self) -> tuple[np.ndarray, np.ndarray]:
        """(verb [B], object [B]) of each episode's current instruction (the last one once all are done)."""
        kind, obj = self.current_kind_and_object()
        return KIND_VERB[kind], obj


class AskedSubtaskWorld:
    """Single-subtask episodes of a task set whose subtasks the world runs as others: Table 4's, where the
    controller is asked [interact, X] and the world runs [pick_up, X] or [transform, X] (`world_verb`).

    The world draws each episode's run subtask uniformly from the set's run subtasks (one per asked one, so
    repeats included); the asked one is then drawn uniformly among those that run as it. That is the same as
    drawing the asked subtask uniformly from the set, and the map depends on the run subtask only. Everything
    else (obs, step limit, ...) is the wrapped BatchedWorld's."""

    def __init__(self, num_envs: int, subtasks: str | tuple[tuple[int, int], ...], config: WorldConfig = WorldConfig(),
                 seed: int | None = 0):
        if isinstance(subtasks, str):
            if subtasks not in TABLE4_SUBTASK_SETS:
                raise ValueError(f"unknown task set {subtasks!r} (known: {', '.join(TABLE4_SUBTASK_SETS)})")
            subtasks = TABLE4_SUBTASK_SETS[subtasks]
        asked = np.asarray(subtasks, dtype=np.int64).reshape(-1, 2)
        run = np.stack([world_verb(asked[:, 0], asked[:, 1]), asked[:, 1]], 1)
        self.world = BatchedWorld(num_envs, replace(config, subtasks=tuple(map(tuple, run.tolist()))), seed=seed)
        self._asked_verbs = {(int(v), int(o)): asked[(run == (v, o)).all(1), 0] for v, o in np.unique(run, axis=0)}
        self._rng = np.random.default_rng(None if seed is None else [seed, 4])  # its own stream: the world's
        # draws stay those of a BatchedWorld with the same seed
        self.verb = np.zeros(num_envs, dtype=np.int64)

    def __getattr__(self, name):
        if name == "world":  # not set yet (a copy being built): no recursion
            raise AttributeError(name)
        return getattr(self.world, name)

    def _ask(self, rows: np.ndarray) -> None:
        verb, obj = self.world.current_subtask()
        for r in rows:
            choices = self._asked_verbs[int(verb[r]), int(obj[r])]
            self.verb[r] = choices[self._rng.integers(len(choices))] if len(choices) > 1 else choices[0]

    def reset(self) -> np.ndarray:
        obs = self.world.reset()
        self._ask(np.arange(self.world.num_envs))
        return obs

    def step(self, actions):
        """BatchedWorld.step; the rows that finished are asked their next episode's subtask."""
        out = self.world.step(actions)
        if out[2].any():
            self._ask(np.flatnonzero(out[2]))
        return out

    def current_subtask(self) -> tuple[np.ndarray, np.ndarray]:
        """(asked verb [B], object [B]) of each episode."""
        return self.verb.copy(), self.world.current_subtask()[1]


__all__ = ["ACTIONS", "AskedSubtaskWorld", "BatchedWorld", "StepInfo", "WorldConfig", "check_action_batch", "load_rows",
           "subtask_done", "TRANSFORM", "PICK_UP", "VISIT"]
