"""The batched world as a whole: determinism, the in-place observation buffer against a from-scratch
recomputation, state invariants and reward bookkeeping over many random steps with every feature on,
row independence, the episode pool, and configuration checks."""
from __future__ import annotations

import numpy as np
import pytest

from hcrl_ros.world import generation
from hcrl_ros.world.objects import (
    AGENT_CHANNEL, DIRECTION_OFFSETS, ENEMY, FIRST_MOVE, FIRST_PICK_UP, FIRST_TRANSFORM, GRID_SIZE as G,
    NUM_ACTIONS, NUM_OBJECTS,
)
from hcrl_ros.world.tasks import SEEN_SUBTASKS, Instruction, get_split, parse_instruction_list
from hcrl_ros.world.world import SUBTASK_MAX_STEPS, BatchedWorld, WorldConfig

from test_world_rules import expected_obs  # the from-scratch observation, one copy

ALL_ON = WorldConfig(split="train", num_instructions=(1, 2, 3, 4), map_sizes=(7, 8, 9, 10), forgiving=True,
                     enemy_appear_prob=0.3, object_density=(0.0, 0.6), max_steps=30)


def check_invariants(w):
    b = np.arange(w.num_envs)
    np.testing.assert_array_equal(w.obs, expected_obs(w))
    counts = np.stack([(w.objects == o).sum((1, 2)) for o in range(NUM_OBJECTS)], 1)
    np.testing.assert_array_equal(w.counts, counts)
    assert not w.block[b, w.agent[:, 0], w.agent[:, 1]].any()
    assert not (w.block & (w.objects >= 0)).any()
    assert not (w.block & w.water).any()
    r = np.arange(G)
    outside = (r[None, :, None] >= w.map_size[:, None, None]) | (r[None, None, :] >= w.map_size[:, None, None])
    assert w.block[outside].all()
    enemies = (w.objects == ENEMY).sum((1, 2))
    assert (enemies <= 1).all()
    np.testing.assert_array_equal(enemies == 1, w.enemy_age >= 0)
    has = enemies == 1
    assert (w.objects[b[has], w.enemy_pos[has, 0], w.enemy_pos[has, 1]] == ENEMY).all()
    assert (w.enemy_age < w.config.enemy_lifetime).all()
    assert ((w.current_instruction >= 0) & (w.current_instruction < w.num_instructions)).all()
    assert (w.steps < w.max_steps).all()


def test_obs_buffer_matches_recomputation_and_invariants_hold():
    w = BatchedWorld(64, ALL_ON, seed=7)
    w.reset()
    check_invariants(w)
    rng = np.random.default_rng(1)
    for _ in range(300):
        w.step(rng.integers(0, NUM_ACTIONS, w.num_envs))
        check_invariants(w)


def test_reward_bookkeeping_over_random_steps():
    """reward = -0.1 - 0.3 [entered water] + 0.9 [transformed the enemy] + 1 [success]; returns add up."""
    w = BatchedWorld(64, ALL_ON, seed=3)
    w.reset()
    rng = np.random.default_rng(2)
    totals = np.zeros(w.num_envs)
    rows = np.arange(w.num_envs)
    seen_water = seen_enemy = seen_success = 0
    for _ in range(400):
        a = rng.integers(0, NUM_ACTIONS, w.num_envs)
        moving = (a >= FIRST_MOVE) & (a < FIRST_PICK_UP)
        before = w.agent.copy()
        water = w.water.copy()
        _, reward, done, info = w.step(a)
        moved = moving & (info.steps > 0)
        # Where the agent ended up before any reset: the terminal observation for finished rows.
        final = np.where(done[:, None, None, None], info.terminal_observation, w.obs) if done.any() else w.obs
        pos = np.stack(np.divmod(final[:, AGENT_CHANNEL].reshape(len(a), -1).argmax(1), G), 1)
        entered = moved & (pos != before).any(1) & water[rows, pos[:, 0], pos[:, 1]]
        expect = -0.1 - 0.3 * entered + 0.9 * ((info.transformed == ENEMY) & (a >= FIRST_TRANSFORM)) + info.success
        np.testing.assert_allclose(reward, expect, atol=1e-6)
        totals += reward
        np.testing.assert_allclose(info.episode_return, totals, atol=1e-4)
        totals[done] = 0.0
        assert (info.timeout == (done & ~info.success)).all()
        assert (info.steps[info.timeout] == w.max_steps).all()
        assert (info.instructions_completed[info.success] == info.num_instructions[info.success]).all()
        seen_water += entered.sum()
        seen_enemy += (info.transformed == ENEMY).sum()
        seen_success += info.success.sum()
    assert seen_water and seen_enemy and seen_success  # every term was exercised


def run(world, steps, seed):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        obs, reward, done, info = world.step(rng.integers(0, NUM_ACTIONS, world.num_envs))
        out.append((obs.copy(), reward.copy(), done.copy(), info.visited.copy(), info.episode_return.copy()))
    return out


def test_determinism_under_a_seed():
    a, b = BatchedWorld(16, ALL_ON, seed=11), BatchedWorld(16, ALL_ON, seed=11)
    np.testing.assert_array_equal(a.reset(), b.reset())
    for x, y in zip(run(a, 200, 5), run(b, 200, 5)):
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)
    c = BatchedWorld(16, ALL_ON, seed=12)
    assert not np.array_equal(c.reset(), a.reset())


def test_rows_are_independent():
    """A batch and single-episode worlds agree row by row when nothing random happens (no enemy)."""
    ep = generation.generate(np.random.default_rng(0), 8, split=get_split("train"), lengths=(4,), subtasks=None,
                             fixed_list=None, map_sizes=(7, 10), block_density=(0, 0.1), water_density=(0, 0.1),
                             object_density=(0, 0.3))
    ep.objects[ep.objects == ENEMY] = -1
    cfg = WorldConfig(enemy_appear_prob=0.0, max_steps=1000)
    batch = BatchedWorld(8, cfg, seed=0)
    batch.load_episodes(ep)
    singles = [BatchedWorld(1, cfg, seed=0) for _ in range(8)]
    for i, s in enumerate(singles):
        s.load_episodes(ep.take(slice(i, i + 1)))
    rng = np.random.default_rng(4)
    for _ in range(150):
        a = rng.integers(0, NUM_ACTIONS, 8)
        _, rb, db, ib = batch.step(a)
        assert not db.any()
        for i, s in enumerate(singles):
            _, rs, ds, is_ = s.step(a[i:i + 1])
            np.testing.assert_array_equal(batch.obs[i], s.obs[0])
            assert rb[i] == rs[0] and batch.current_instruction[i] == s.current_instruction[0] and ib.picked[i] == is_.picked[0]


def test_small_pool_refills():
    w = BatchedWorld(3, WorldConfig(max_steps=2, enemy_appear_prob=0.5), seed=0, pool_size=4)
    w.reset()
    for _ in range(40):
        w.step(np.zeros(3, dtype=np.int64))
    assert w.episode_id.tolist() == [21, 21, 21]
    check_invariants(w)


def test_subtask_episodes():
    w = BatchedWorld(200, WorldConfig(subtasks="seen"), seed=0)
    w.reset()
    assert w.max_steps == SUBTASK_MAX_STEPS
    assert (w.num_instructions == 1).all()
    pairs = {(int(k), int(o)) for k, o in w.instructions[:, 0]}
    assert pairs <= set(SEEN_SUBTASKS) and len(pairs) > 20
    assert (w.counts[np.arange(200), w.instructions[:, 0, 1]] >= 1).all()


def test_fixed_list_episodes():
    ins = tuple(parse_instruction_list("Transform all cow; Pick up milk; Visit heart"))
    w = BatchedWorld(50, WorldConfig(instructions=ins), seed=0)
    w.reset()
    assert all(w.instruction_list(i) == list(ins) for i in range(50))
    assert (w.counts[:, 0] >= 1).all() and (w.counts[:, 13] >= 1).all()


def test_lengths_are_drawn_from_num_instructions():
    w = BatchedWorld(400, WorldConfig(split="test1", num_instructions=(3, 20)), seed=0)
    w.reset()
    assert set(w.num_instructions.tolist()) == {3, 20}


@pytest.mark.parametrize("kwargs,match", [
    (dict(num_instructions=(51,)), "num_instructions 51 outside 1..50"),
    (dict(num_instructions=(0,)), "num_instructions 0"),
    (dict(split="test9"), "unknown split 'test9'"),
    (dict(subtasks="nonsense"), "unknown subtask set 'nonsense'"),
    (dict(map_sizes=(11,)), "map size 11"),
    (dict(map_sizes=(2,)), "map size 2"),
    (dict(instructions=tuple(Instruction(0, 0) for _ in range(51))), "holds 1..50 instructions, got 51"),
])
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        WorldConfig(**kwargs)


def test_num_envs_must_be_positive():
    with pytest.raises(ValueError, match="num_envs"):
        BatchedWorld(0)


def test_infeasible_fixed_list_is_refused():
    ins = tuple(parse_instruction_list("Pick up all milk; Visit milk"))
    w = BatchedWorld(2, WorldConfig(instructions=ins), seed=0)
    with pytest.raises(ValueError, match="cannot be solved"):
        w.reset()


def test_direction_offsets_match_action_names():
    assert DIRECTION_OFFSETS.tolist() == [[-1, 0], [1, 0], [0, -1], [0, 1]]
