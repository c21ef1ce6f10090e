"""A Gymnasium environment over the 3D block world (one episode): `InstructionBlocks3DEnv`, id
`hcrl_ros/InstructionBlocks3D-v0` (docs/design.md §8).

It holds a `BatchedWorld3D(num_envs=1)` and only translates: the rules live in world3d/world.py alone.

Observation (a Dict):
  image                uint8 [3, 64, 64], the first-person RGB image
  instructions         int64 [20, 2], the list as (verb id, colour id), rows past the list's end are -1
  num_instructions     the list's length (1..20)
  current_instruction  index of the current instruction (0..20; equal to num_instructions once all are done)
Actions: Discrete(9), the world's actions (blocks.ACTIONS).

An episode that ends with every instruction done is `terminated`, one that reaches the step limit
`truncated`; the observation returned with the last step is that episode's last image. The world has
already drawn the next episode (it auto-resets); `reset()` without a seed starts exactly that one, so the
env and a `BatchedWorld3D(1, config, seed)` go through the same episodes step for step. `reset(seed=s)`
starts over with a fresh world seeded `s`. render_mode "rgb_array" returns the image as [64, 64, 3].
"""
from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..world.objects import NUM_VERBS
from . import ENV_ID, register_envs
from .blocks import NUM_ACTIONS, NUM_COLOURS
from .render import IMAGE_SIZE
from .tasks import MAX_INSTRUCTIONS, Instruction3D
from .world import BatchedWorld3D, World3DConfig


class InstructionBlocks3DEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, config: World3DConfig | None = None, render_mode: str | None = None, **config_fields):
        """`config`: a World3DConfig; or its fields as keywords (e.g. split="test1"), which also override
        those of a given config."""
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"unknown render_mode {render_mode!r} (known: rgb_array)")
        config = config or World3DConfig()
        self.config = dataclasses.replace(config, **config_fields) if config_fields else config
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        high = np.broadcast_to(np.array([NUM_VERBS - 1, NUM_COLOURS - 1], dtype=np.int64), (MAX_INSTRUCTIONS, 2))
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (3, IMAGE_SIZE, IMAGE_SIZE), dtype=np.uint8),
            "instructions": spaces.Box(-1, high, (MAX_INSTRUCTIONS, 2), dtype=np.int64),
            "num_instructions": spaces.Discrete(MAX_INSTRUCTIONS, start=1),
            "current_instruction": spaces.Discrete(MAX_INSTRUCTIONS + 1),
        })
        self.world: BatchedWorld3D | None = None
        self._ended = False  # the last step ended an episode; the world already holds the next one
        self._image: np.ndarray | None = None  # the image last returned (render shows it)

    def _list(self) -> tuple[np.ndarray, int]:
        n = int(self.world.num_instructions[0])
        table = np.full((MAX_INSTRUCTIONS, 2), -1, dtype=np.int64)
        table[:n] = self.world.instructions[0, :n]
        return table, n

    def _observation(self, image, table, n, current) -> dict[str, Any]:
        self._image = np.array(image, dtype=np.uint8)
        return {"image": self._image.copy(), "instructions": table.copy(), "num_instructions": np.int64(n),
                "current_instruction": np.int64(current)}

    @staticmethod
    def _texts(table, n, current) -> dict[str, Any]:
        texts = [Instruction3D(int(v), int(c)).text for v, c in table[:n]]
        return {"instructions": texts, "current_instruction_text": texts[current] if current < n else None}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None or self.world is None:
            world_seed = seed if seed is not None else int(self.np_random.integers(2**63))
            self.world = BatchedWorld3D(1, self.config, seed=world_seed)
            self.world.reset()
        elif not self._ended:
            self.world.reset()  # a reset in mid-episode abandons it for a fresh one
        self._ended = False
        table, n = self._list()
        info = self._texts(table, n, 0)
        info.update(success=False, episode_id=int(self.world.episode_id[0]))
        return self._observation(self.world.obs[0], table, n, 0), info

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        w = self.world
        table, n = self._list()
        episode_id = int(w.episode_id[0])
        _, reward, done, info = w.step(np.asarray(action).reshape(1))
        current = int(info.instructions_completed[0])
        image = info.terminal_observation[0] if done[0] else w.obs[0]
        self._ended = bool(done[0])
        out = self._texts(table, n, current)
        out.update(info.scalars(0), episode_id=episode_id)
        return (self._observation(image, table, n, current), float(reward[0]), bool(info.success[0]),
                bool(info.timeout[0]), out)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._image is None:
            raise RuntimeError("call reset() before render()")
        return self._image.transpose(1, 2, 0).copy()

    def close(self):
        self.world = None


register_envs()

__all__ = ["ENV_ID", "InstructionBlocks3DEnv"]
