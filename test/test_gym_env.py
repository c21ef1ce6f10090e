"""The Gymnasium env: the env checker, agreement with the batched world step for step, observation and info
contents, terminal observations, rendering, bad actions, registration."""
from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from hcrl_ros.world import ENV_ID  # noqa: E402
from hcrl_ros.world.ansi import OBJECT_CHARS, parse_layout  # noqa: E402
from hcrl_ros.world.gym_env import InstructionGridEnv, _rgb_available  # noqa: E402
from hcrl_ros.world.objects import ACTIONS, NUM_ACTIONS  # noqa: E402
from hcrl_ros.world.world import BatchedWorld, WorldConfig  # noqa: E402

CFG = WorldConfig(split="train", num_instructions=(1, 2, 3, 4), forgiving=True, enemy_appear_prob=0.3,
                  map_sizes=(7, 8, 9, 10), max_steps=25)


def test_env_checker_passes():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(InstructionGridEnv(render_mode="ansi"))
        check_env(gym.make(ENV_ID, render_mode="ansi").unwrapped)  # with a spec: render modes and close too
    messages = [str(w.message) for w in caught if "not having a spec" not in str(w.message)]
    assert not messages, messages


def test_gym_make_and_spaces():
    env = gym.make(ENV_ID, split="test1", max_steps=7)
    assert env.unwrapped.config.split == "test1" and env.unwrapped.config.max_steps == 7
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert obs["grid"].shape == (18, 10, 10) and obs["grid"].dtype == np.uint8
    n = int(obs["num_instructions"])
    assert n == 20 and obs["current_instruction"] == 0
    assert (obs["instructions"][n:] == -1).all() and (obs["instructions"][:n] >= 0).all()
    assert len(info["instructions"]) == n and info["current_instruction_text"] == info["instructions"][0]
    assert env.action_space.n == NUM_ACTIONS == 13


def test_env_and_batched_world_agree_step_for_step():
    env = InstructionGridEnv(CFG)
    world = BatchedWorld(1, CFG, seed=42)
    obs, info = env.reset(seed=42)
    world.reset()
    rng = np.random.default_rng(0)
    episodes = 0
    for t in range(400):
        np.testing.assert_array_equal(obs["grid"], world.obs[0])
        assert obs["current_instruction"] == world.current_instruction[0]
        a = int(rng.integers(0, NUM_ACTIONS))
        obs, reward, terminated, truncated, info = env.step(a)
        w_obs, w_reward, w_done, w_info = world.step(np.array([a]))
        assert reward == pytest.approx(float(w_reward[0]))
        assert terminated == bool(w_info.success[0]) and truncated == bool(w_info.timeout[0])
        for key in ("steps", "instructions_completed", "visited", "picked", "transformed"):
            assert info[key] == getattr(w_info, key)[0], key
        assert info["episode_return"] == pytest.approx(w_info.episode_return[0])
        if terminated or truncated:
            np.testing.assert_array_equal(obs["grid"], w_info.terminal_observation[0])
            episodes += 1
            obs, info = env.reset()
    assert episodes >= 10


def test_terminal_observation_info_and_render():
    env = InstructionGridEnv(WorldConfig(enemy_appear_prob=0.0), render_mode="ansi")
    env.reset(seed=0)
    layout = parse_layout(["@c..", "....", "....", "...."], "Visit pig; Visit cow; Pick up all pig")
    obs, info = env.reset(options={"episodes": layout})
    assert info["instructions"] == ["Visit pig", "Visit cow", "Pick up all pig"]
    assert obs["instructions"][:3].tolist() == [[0, 2], [0, 0], [3, 2]]
    text = env.render()
    assert "@c.." in text and "> " in text and "Visit pig" in text and "c cow" in text and "step 0/60" in text
    obs, reward, terminated, truncated, info = env.step(ACTIONS.index("move_east"))
    assert not terminated and info["visited"] == 0 and info["instructions_completed"] == 0
    assert info["current_instruction_text"] == "Visit pig"


def test_success_returns_the_final_state():
    env = InstructionGridEnv(WorldConfig(enemy_appear_prob=0.0), render_mode="ansi")
    env.reset(seed=0)
    obs, info = env.reset(options={"episodes": parse_layout(["@c..", "....", "....", "...."], "Visit cow")})
    episode = info["episode_id"]
    obs, reward, terminated, truncated, info = env.step(ACTIONS.index("move_east"))
    assert info["episode_id"] == episode
    assert terminated and not truncated and info["success"] and reward == pytest.approx(0.9)
    assert obs["grid"][0, 0, 1] == 1 and obs["current_instruction"] == 1 == obs["num_instructions"]
    assert info["current_instruction_text"] is None
    text = env.render()  # the state it ended in, not the next episode
    lines = text.splitlines()
    assert lines[0].startswith("step 1/60  reward +0.90  agent on cow") and lines[1] == ".@.."
    assert " x  1. Visit cow" in text
    next_obs, info = env.reset()
    assert info["episode_id"] == episode + 1 and next_obs["current_instruction"] == 0


def test_timeout_is_truncation():
    env = InstructionGridEnv(WorldConfig(enemy_appear_prob=0.0, max_steps=3))
    env.reset(seed=0)
    env.reset(options={"episodes": parse_layout(["@...", "....", "....", "...."], "Visit cow")})
    for _ in range(2):
        assert env.step(0)[2:4] == (False, False)
    _, _, terminated, truncated, info = env.step(0)
    assert truncated and not terminated and info["timeout"] and not info["success"]


def test_reset_seed_determinism_and_mid_episode_reset():
    env = InstructionGridEnv(CFG)
    a, _ = env.reset(seed=5)
    env.step(1)
    b, _ = env.reset(seed=5)
    np.testing.assert_array_equal(a["grid"], b["grid"])
    c, info = env.reset()  # in mid-episode: a fresh episode
    assert info["episode_id"] == 2


@pytest.mark.parametrize("action,match", [(13, "13"), (-1, "-1"), (1.0, "float64"), ([1, 2], r"shape \(2,\)")])
def test_bad_actions(action, match):
    env = InstructionGridEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_numpy_actions_accepted():
    env = InstructionGridEnv()
    env.reset(seed=0)
    env.step(np.int64(3))
    env.step(np.array([2]))
    env.step(np.array(4, dtype=np.int32))


def test_render_ansi_legend_is_distinct():
    assert len(set(OBJECT_CHARS.values())) == 15
    env = InstructionGridEnv(render_mode="ansi", object_density=(0.6, 0.6))
    env.reset(seed=1)
    text = env.render()
    assert "legend: @ agent  # block  ~ water" in text and "instructions:" in text


def test_rgb_array():
    if not _rgb_available():
        with pytest.raises(NotImplementedError, match="render.py"):
            InstructionGridEnv(render_mode="rgb_array")
        return
    assert "rgb_array" in InstructionGridEnv.metadata["render_modes"]
    env = InstructionGridEnv(WorldConfig(enemy_appear_prob=0.0), render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    env.reset(options={"episodes": parse_layout(["@c..", "....", "....", "...."], "Visit cow")})
    before = env.render()
    env.step(ACTIONS.index("move_east"))  # ends the episode: the picture is of its final state
    final = env.render()
    assert final.shape == img.shape and not np.array_equal(final, before)


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode 'human'"):
        InstructionGridEnv(render_mode="human")


def test_world_package_imports_without_gymnasium():
    code = ("import sys; sys.modules['gymnasium'] = None\n"
            "import hcrl_ros.world as w\n"
            "assert w.BatchedWorld and w.render_ansi\n"
            "try:\n    w.InstructionGridEnv\nexcept ImportError:\n    print('lazy ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "lazy ok" in out.stdout
