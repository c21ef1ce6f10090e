"""The world's eight symmetries: the subtask expert's optimal actions and the events of a step turn with
the map, and the distillation batch's symmetric image keeps teacher and states consistent."""
import numpy as np
import pytest
import torch

from hcrl_ros.world.experts import events_from_observations, subtask_expert
from hcrl_ros.world.symmetry import SYMMETRIES, action_permutation, transform_observation
from hcrl_ros.world.world import BatchedWorld, WorldConfig


def _world(seed=1, n=200):
    world = BatchedWorld(n, WorldConfig(subtasks="all", map_sizes=(10,)), seed=seed)
    world.reset()
    return world


def test_eight_distinct_symmetries_each_a_permutation_of_the_actions():
    perms = {tuple(action_permutation(k, m)) for k, m in SYMMETRIES}
    assert len(perms) == 8
    for p in perms:
        assert sorted(p) == list(range(13)) and p[0] == 0
    assert tuple(action_permutation(0, False)) == tuple(range(13))


@pytest.mark.parametrize("k,mirror", SYMMETRIES)
def test_optimal_actions_turn_with_the_map(k, mirror):
    world = _world()
    verb, obj = world.current_subtask()
    _, optimal = subtask_expert(world.obs, verb, obj)
    _, optimal_image = subtask_expert(transform_observation(world.obs, k, mirror), verb, obj)
    perm = action_permutation(k, mirror)
    assert (optimal_image[:, perm] == optimal).all()
    assert optimal.sum(1).min() >= 1


def test_events_of_a_step_are_the_same_in_the_image():
    world = _world(seed=2, n=100)
    rng = np.random.default_rng(0)
    seen = 0
    for _ in range(30):
        prev = world.obs.copy()
        verb, obj = world.current_subtask()
        expert_action, _ = subtask_expert(prev, verb, obj)
        action = np.where(rng.random(100) < 0.7, expert_action, rng.integers(0, 13, 100))
        _, _, done, info = world.step(action)
        after = np.where(done[:, None, None, None], info.terminal_observation, world.obs)
        events = np.stack(events_from_observations(prev, after, action))
        seen += (events >= 0).sum()
        for k, mirror in SYMMETRIES[1:]:
            image = np.stack(events_from_observations(transform_observation(prev, k, mirror),
                                                      transform_observation(after, k, mirror),
                                                      action_permutation(k, mirror)[action]))
            assert (image == events).all(), (k, mirror)
    assert seen > 50   # the check saw visits, pick-ups and transformations, not only empty steps


def test_symmetric_image_of_a_distillation_batch_matches_the_expert_on_the_turned_states():
    from hcrl_ros.training.subtask import _symmetric_image
    world = _world(seed=3, n=64)
    verb, obj = world.current_subtask()
    _, optimal = subtask_expert(world.obs, verb, obj)
    teacher = torch.from_numpy(optimal / optimal.sum(1, keepdims=True)).float()
    obs = torch.from_numpy(world.obs.copy())
    batch = {"prev": obs[None], "obs": obs[None], "teacher": teacher[None]}
    terms = {"prev": obs[:5], "obs": obs[:5], "label": torch.ones(5)}
    same, same_terms = _symmetric_image(batch, terms, 0, False)
    assert torch.equal(same["obs"], batch["obs"]) and torch.equal(same["teacher"], batch["teacher"])
    image, image_terms = _symmetric_image(batch, terms, 1, True)
    _, optimal_image = subtask_expert(image["obs"][0].numpy(), verb, obj)
    assert torch.equal(image["teacher"][0] > 0, torch.from_numpy(optimal_image))
    assert torch.equal(image_terms["obs"], torch.from_numpy(transform_observation(world.obs[:5], 1, True)))
    assert torch.equal(image_terms["label"], terms["label"])
