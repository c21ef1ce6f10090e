"""The batch-size-one fast path (docs/design.md §3) checked step for step against the batched code on random
episodes: BatchedWorld(1).step (Python scalars) against step_batched (the array code) from the same seed; the
experts' cached and bounded planning against the full one."""
from __future__ import annotations

import numpy as np
import pytest

from hcrl_ros.world.experts import (
    NEAR_OPTIMAL_ENEMY_RADIUS, CostToGoCache, ExpertAgent, cost_to_go, scripted_subtasks, subtask_expert,
)
from hcrl_ros.world.objects import NUM_ACTIONS
from hcrl_ros.world.tasks import parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig

STATE = ("obs", "objects", "block", "water", "agent", "counts", "enemy_age", "enemy_pos", "instructions",
         "num_instructions", "current_instruction", "map_size", "steps", "episode_return", "episode_id")
INFO = ("success", "timeout", "steps", "episode_return", "instructions_completed", "num_instructions", "visited",
        "picked", "transformed")

CONFIGS = {
    # every rule at once: enemies often, forgiving targets, crowded small maps, short episodes
    "all_on": WorldConfig(split="train", num_instructions=(1, 2, 3, 4), map_sizes=(5, 7, 10), forgiving=True,
                          enemy_appear_prob=0.3, object_density=(0.2, 0.6), water_density=(0.1, 0.3), max_steps=40),
    "test1": WorldConfig(split="test1", max_steps=60),
    "subtasks": WorldConfig(subtasks="seen", map_sizes=(7,), enemy_appear_prob=0.5, enemy_lifetime=4),
    # the enemy as every target of a forgiving world: it expires, is caught, is placed again
    "forgiving_enemy": WorldConfig(instructions=tuple(parse_instruction_list(
        "Visit enemy; Transform enemy; Pick up enemy")), map_sizes=(5, 7), forgiving=True, enemy_appear_prob=0.1,
        enemy_lifetime=3, max_objects_per_type=1, max_steps=40),
}


def assert_same(fast: BatchedWorld, batched: BatchedWorld, where: str) -> None:
    for name in STATE:
        np.testing.assert_array_equal(getattr(fast, name), getattr(batched, name), err_msg=f"{name} {where}")
    assert fast.rng.bit_generator.state == batched.rng.bit_generator.state, f"random draws differ {where}"


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_single_episode_step_is_the_batched_step(name):
    """200 steps, half the actions the Near-Optimal expert's (instructions get done, the enemy is chased,
    episodes succeed) and half uniformly random (blocked moves, empty pick-ups, water)."""
    config = CONFIGS[name]
    fast, batched = BatchedWorld(1, config, seed=11), BatchedWorld(1, config, seed=11)
    fast.reset()
    batched.reset()
    expert, rng = ExpertAgent("near-optimal"), np.random.default_rng(5)
    outcomes = set()
    for t in range(200):
        action = expert.act(batched) if rng.random() < 0.5 else rng.integers(0, NUM_ACTIONS, 1)
        obs_f, reward_f, done_f, info_f = fast.step(action)
        obs_b, reward_b, done_b, info_b = batched.step_batched(batched.check_actions(action))
        where = f"at step {t} (action {int(action[0])})"
        np.testing.assert_array_equal(obs_f, obs_b, err_msg=where)
        assert reward_f.dtype == reward_b.dtype and done_f.dtype == done_b.dtype
        np.testing.assert_array_equal(reward_f, reward_b, err_msg=where)
        np.testing.assert_array_equal(done_f, done_b, err_msg=where)
        for field in INFO:
            a, b = getattr(info_f, field), getattr(info_b, field)
            assert a.dtype == b.dtype, f"{field} dtype {where}"
            np.testing.assert_array_equal(a, b, err_msg=f"{field} {where}")
        assert (info_f.terminal_observation is None) == (info_b.terminal_observation is None)
        if done_b[0]:
            np.testing.assert_array_equal(info_f.terminal_observation[0], info_b.terminal_observation[0])
            outcomes.add("success" if info_b.success[0] else "timeout")
        assert_same(fast, batched, where)
    assert outcomes, "no episode ended: the check covered no reset"


def test_single_episode_step_checks_actions_as_the_batched_one():
    w = BatchedWorld(1, WorldConfig(), seed=0)
    w.reset()
    with pytest.raises(ValueError, match="out of range"):
        w.step(np.array([NUM_ACTIONS]))
    with pytest.raises(ValueError, match="shape"):
        w.step(np.array([1, 2]))


def test_bounded_cost_to_go_is_exact_within_its_bound():
    """max_cost=k (the Near-Optimal enemy check) agrees with the full relaxation on every "within k?"."""
    w = BatchedWorld(64, WorldConfig(map_sizes=(5, 10), block_density=(0.1, 0.3), water_density=(0.1, 0.4)), seed=2)
    w.reset()
    goal = np.random.default_rng(3).random(w.block.shape) < 0.04
    full = cost_to_go(w.block, w.water, goal)
    for k in (1, 2, 3, 6):
        bounded = cost_to_go(w.block, w.water, goal, max_cost=k)
        within = full <= k
        np.testing.assert_array_equal(bounded <= k, within)
        np.testing.assert_array_equal(bounded[within], full[within])
        assert (bounded[~within] > k).all()


def test_expert_with_cached_plans_is_the_expert_step_for_step():
    """The subtask expert on a CostToGoCache (the nodes' and ExpertAgent's at batch size one) gives the
    uncached expert's action and optimal mask on every step of Near-Optimal episodes, with hits and misses."""
    world = BatchedWorld(1, CONFIGS["all_on"], seed=4)
    world.reset()
    agent, cache = ExpertAgent("near-optimal"), CostToGoCache(size=2)
    for t in range(300):
        kind, obj = world.current_kind_and_object()
        verb, target = scripted_subtasks(world.obs, kind, obj, NEAR_OPTIMAL_ENEMY_RADIUS, world.max_steps - world.steps)
        reference = subtask_expert(world.obs, verb, target)
        cached = subtask_expert(world.obs, verb, target, cache)
        np.testing.assert_array_equal(cached[0], reference[0], err_msg=f"step {t}")
        np.testing.assert_array_equal(cached[1], reference[1], err_msg=f"step {t}")
        np.testing.assert_array_equal(agent.act(world), reference[0], err_msg=f"step {t}")
        world.step(reference[0])
    assert cache.hits > cache.misses > 0
