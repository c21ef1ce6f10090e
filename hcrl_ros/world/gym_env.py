"""A Gymnasium environment over the batched world (one episode): `InstructionGridEnv`, id
`hcrl_ros/InstructionGrid-v0`.

It holds a `BatchedWorld(num_envs=1)` and only translates: the rules live in world.py alone.

Observation (a Dict):
  grid                 uint8 [18, 10, 10], the world's binary channels (agent, block, water, 15 objects)
  instructions         int64 [20, 2], the list as (kind id, object id), rows past the list's end are -1
  num_instructions     the list's length (1..20)
  current_instruction  index of the current instruction (0..20; equal to num_instructions once all are done)
Actions: Discrete(13), the world's primitive actions (objects.ACTIONS).

An episode that ends with every instruction done is `terminated`; one that reaches the step limit is
`truncated`. The observation returned with the last step is the final state of that episode. The world
has already drawn the next episode by then (it auto-resets); `reset()` without a seed starts exactly that
one, so the env and a `BatchedWorld(1, config, seed)` go through the same episodes step for step.
`reset(seed=s)` starts over with a fresh world seeded `s`; `reset(options={"episodes": eps})` starts given
episodes (e.g. from `ansi.parse_layout`).

`info` holds the instruction texts (`instructions`, `current_instruction_text`), `success`, and the
`StepInfo` fields of the step (`timeout`, `steps`, `episode_return`, `instructions_completed`,
`num_instructions`, `visited`, `picked`, `transformed`; -1 means nothing), plus `episode_id`.

render_mode "ansi" returns `ansi.render_ansi`'s text, "rgb_array" `render.render_rgb`'s uint8 [H, W, 3] image
(NotImplementedError if render.py or Pillow is missing). After the last step of an episode both show the
state it ended in, not the next episode.
"""
from __future__ import annotations

import dataclasses
import importlib.util
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import ansi
from .objects import GRID_SIZE, NUM_ACTIONS, NUM_CHANNELS, NUM_OBJECTS
from .tasks import NUM_KINDS, Instruction
from .world import BatchedWorld, WorldConfig
from . import ENV_ID, register_envs


def _rgb_available() -> bool:
    """Whether render.py (and Pillow, which it draws with) can be imported; checked without importing."""
    return (importlib.util.find_spec(f"{__package__}.render") is not None
            and importlib.util.find_spec("PIL") is not None)


class InstructionGridEnv(gym.Env):
    metadata = {"render_modes": ["ansi"] + (["rgb_array"] if _rgb_available() else []), "render_fps": 4}

    def __init__(self, config: WorldConfig | None = None, render_mode: str | None = None, **config_fields):
        """`config`: a WorldConfig; or its fields as keywords (e.g. split="test1", forgiving=True), which
        also override those of a given config."""
        if render_mode not in (None, "ansi", "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r} (known: ansi, rgb_array)")
        if render_mode == "rgb_array" and not _rgb_available():
            raise NotImplementedError("render_mode 'rgb_array' needs hcrl_ros/world/render.py with "
                                      "render_rgb(world, row) and Pillow, which are not installed; use 'ansi'")
        config = config or WorldConfig()
        if config_fields:
            config = dataclasses.replace(config, **config_fields)
        self.config = config
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        slots = config.list_slots  # MAX_INSTRUCTIONS, or the longest list where that is longer
        high = np.broadcast_to(np.array([NUM_KINDS - 1, NUM_OBJECTS - 1], dtype=np.int64), (slots, 2))
        self.observation_space = spaces.Dict({
            "grid": spaces.Box(0, 1, (NUM_CHANNELS, GRID_SIZE, GRID_SIZE), dtype=np.uint8),
            "instructions": spaces.Box(-1, high, (slots, 2), dtype=np.int64),
            "num_instructions": spaces.Discrete(slots, start=1),
            "current_instruction": spaces.Discrete(slots + 1),
        })
        self.world: BatchedWorld | None = None
        self._ended = False  # the last step ended an episode; the world already holds the next one
        self._final: dict[str, Any] | None = None  # what render shows of the episode that ended
        self._list_of = None  # (episode_id, table, length, texts) of the world's episode (see _list)

    # ------------------------------------------------------------------ observations
    def _list(self) -> tuple[np.ndarray, int, list[str]]:
        """(table, length, texts) of the episode in the world, built once per episode (a text per step cost
        more than the world's step)."""
        w = self.world
        episode_id = int(w.episode_id[0])
        if self._list_of is None or self._list_of[0] != episode_id:
            n = int(w.num_instructions[0])
            table = np.full((self.config.list_slots, 2), -1, dtype=np.int64)
            table[:n] = w.instructions[0, :n]
            self._list_of = (episode_id, table, n, [Instruction(int(k), int(o)).text for k, o in table[:n]])
        return self._list_of[1:]

    def _observation(self, grid, table, n, current_instruction) -> dict[str, Any]:
        return {"grid": np.array(grid, dtype=np.uint8), "instructions": table.copy(),
                "num_instructions": np.int64(n), "current_instruction": np.int64(current_instruction)}

    def _texts(self, texts, n, current_instruction) -> dict[str, Any]:
        return {"instructions": list(texts),
                "current_instruction_text": texts[current_instruction] if current_instruction < n else None}

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        episodes = (options or {}).get("episodes")
        if seed is not None or self.world is None:
            world_seed = seed if seed is not None else int(self.np_random.integers(2**63))
            self.world = BatchedWorld(1, self.config, seed=world_seed)
            self._list_of = None  # a new world counts its episodes from the start again
            if episodes is None:
                self.world.reset()
        elif not self._ended and episodes is None:
            self.world.reset()  # a reset in mid-episode abandons it for a fresh one
        if episodes is not None:
            self.world.load_episodes(episodes)
        self._ended, self._final = False, None
        table, n, texts = self._list()
        info = self._texts(texts, n, 0)
        info.update(success=False, episode_id=int(self.world.episode_id[0]))
        return self._observation(self.world.obs[0], table, n, int(self.world.current_instruction[0])), info

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action)
        if a.ndim == 0:
            a = a.reshape(1)
        w = self.world
        table, n, texts = self._list()
        map_size, episode_id = int(w.map_size[0]), int(w.episode_id[0])
        _, reward, done, info = w.step(a)
        current_instruction = int(info.instructions_completed[0])
        if done[0]:
            grid = info.terminal_observation[0]
            self._final = dict(grid=grid.copy(), table=table, n=n, current_instruction=current_instruction, map_size=map_size,
                               steps=int(info.steps[0]), episode_return=float(info.episode_return[0]),
                               success=bool(info.success[0]))
        else:
            grid = w.obs[0]
            self._final = None
        self._ended = bool(done[0])
        out = self._texts(texts, n, current_instruction)
        out.update(info.scalars(0), episode_id=episode_id)
        obs = self._observation(grid, table, n, current_instruction)
        return obs, float(reward[0]), bool(info.success[0]), bool(info.timeout[0]), out

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='ansi' or 'rgb_array'")
            return None
        if self.world is None:
            raise RuntimeError("call reset() before render()")
        f = self._final  # the state the episode ended in (the world already holds the next one), or None
        ins = [Instruction(int(k), int(o)) for k, o in f["table"][: f["n"]]] if f else None
        if self.render_mode == "ansi":
            if f is None:
                return ansi.render_ansi(self.world, 0)
            return ansi.render_observation(f["grid"], ins, f["current_instruction"], map_size=f["map_size"], steps=f["steps"],
                                           max_steps=self.world.max_steps, episode_return=f["episode_return"])
        from . import render  # Pillow: imported only when an image is asked for
        if f is None:
            return render.render_rgb(self.world, 0)
        return render.render_rgb(render.Frame(
            obs=f["grid"], instructions=ins, current_instruction=f["current_instruction"], step=f["steps"], max_steps=self.world.max_steps,
            episode_return=f["episode_return"], outcome="success" if f["success"] else "timeout",
            map_size=f["map_size"]))

    def close(self):
        self.world = None


register_envs()

__all__ = ["ENV_ID", "InstructionGridEnv"]
