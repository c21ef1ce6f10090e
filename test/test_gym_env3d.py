"""The 3D block world's Gymnasium env: the env checker, registration, agreement with the batched world
step for step (terminal images included), info, rendering, bad input."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from hcrl_ros.world3d import ENV_ID  # noqa: E402
from hcrl_ros.world3d.blocks import NUM_ACTIONS  # noqa: E402
from hcrl_ros.world3d.gym_env import InstructionBlocks3DEnv  # noqa: E402
from hcrl_ros.world3d.world import BatchedWorld3D, World3DConfig  # noqa: E402

CFG = World3DConfig(split="train", num_instructions=(1, 2), green_appear_prob=0.3, max_steps=12)


def test_env_checker_passes():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(InstructionBlocks3DEnv(render_mode="rgb_array"))
        check_env(gym.make(ENV_ID, render_mode="rgb_array").unwrapped)
    messages = [str(w.message) for w in caught if "not having a spec" not in str(w.message)]
    assert not messages, messages


def test_env_follows_the_batched_world_step_for_step():
    env = gym.make(ENV_ID, config=CFG, split="test2")
    assert env.unwrapped.config.split == "test2" and env.unwrapped.config.max_steps == 12
    env = InstructionBlocks3DEnv(CFG)
    obs, info = env.reset(seed=4)
    world = BatchedWorld3D(1, CFG, seed=4)
    reference = world.reset().copy()
    np.testing.assert_array_equal(obs["image"], reference[0])
    assert env.observation_space.contains(obs) and info["instructions"][0].split()[0] in ("Visit", "Pick", "Transform")
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(60):
        a = int(rng.integers(0, NUM_ACTIONS))
        obs, reward, terminated, truncated, info = env.step(a)
        _, r, done, winfo = world.step(np.array([a]))
        expected = winfo.terminal_observation[0] if done[0] else world.obs[0]
        np.testing.assert_array_equal(obs["image"], expected)
        assert reward == pytest.approx(float(r[0])) and (terminated or truncated) == bool(done[0])
        assert info["episode_return"] == pytest.approx(float(winfo.episode_return[0]))
        if done[0]:
            ends += 1
            obs, _ = env.reset()
            np.testing.assert_array_equal(obs["image"], world.obs[0])  # the episode the world drew next
    assert ends >= 4


def test_render_and_bad_input():
    env = InstructionBlocks3DEnv(render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    obs, _ = env.reset(seed=1)
    frame = env.render()
    assert frame.shape == (64, 64, 3) and np.array_equal(frame, obs["image"].transpose(1, 2, 0))
    with pytest.raises(ValueError, match="action 9"):
        env.step(9)
    with pytest.raises(ValueError, match="render_mode"):
        InstructionBlocks3DEnv(render_mode="human")
