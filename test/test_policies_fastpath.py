"""The learned policies' batch-size-one path (ros/policies.py: preallocated inputs, inference mode, the
termination network run alone, the policy's logits computed ahead) checked step for step against the plain
batched calls of hcrl_ros.agents on the shipped models: same terminations, same distributions, same sampled
actions from the same seed."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hcrl_ros import protocol as P  # noqa: E402
from hcrl_ros.agents.hierarchical import meta_decision, sample_action, subtask_decision  # noqa: E402
from hcrl_ros.agents.meta_controller import MetaController  # noqa: E402
from hcrl_ros.agents.subtask_controller import SubtaskController, SubtaskControllerConfig  # noqa: E402
from hcrl_ros.rounds.policies import LearnedMeta, LearnedSubtask  # noqa: E402
from hcrl_ros.world.world import BatchedWorld, WorldConfig  # noqa: E402


def _readonly(a):
    a = a.copy()
    a.setflags(write=False)  # as a message buffer is
    return a


@pytest.mark.parametrize("separate", [True, False])
def test_policy_logits_are_the_forward_pass_logits(separate):
    torch.manual_seed(0)
    model = SubtaskController(SubtaskControllerConfig(separate_termination=separate)).eval()
    world = BatchedWorld(8, WorldConfig(), seed=1)
    obs = torch.from_numpy(world.reset().copy())
    verb, target = torch.arange(8) % 3, torch.arange(8)
    with torch.no_grad():
        full = model((obs, obs), verb, target)
        torch.testing.assert_close(model.policy_logits((obs, obs), verb, target), full.logits.float(),
                                   rtol=0, atol=0)
        torch.testing.assert_close(model.termination_logit((obs, obs), verb, target), full.termination_logit,
                                   rtol=0, atol=0)


def test_learned_agent_at_batch_one_is_the_batched_agent_step_for_step():
    """40 steps of the shipped controllers through LearnedMeta / LearnedSubtask (prepare() called ahead, as
    the node does) beside the same models called directly with fresh tensors."""
    sub_model = SubtaskController.load("models/subtask_controller.pt").eval()
    meta_model = MetaController.load("models/meta_controller.pt").eval()
    sub, meta = LearnedSubtask(sub_model, seed=3), LearnedMeta(meta_model)
    generator = torch.Generator().manual_seed(3)
    world = BatchedWorld(1, WorldConfig(split="test1", num_instructions=(4,)), seed=5)
    world.reset()
    steps = 0
    while steps < 40:
        n = int(world.num_instructions[0])
        kinds, objects = world.instructions[0, :n, 0].copy(), world.instructions[0, :n, 1].copy()
        texts = tuple(i.text for i in world.instruction_list(0))
        lst = P.InstructionList(0, "test1", kinds, objects, texts, int(world.max_steps))
        first = True
        pairs = np.zeros((1, meta_model.config.max_instructions, 2), dtype=np.int64)
        pairs[0, :n, 0], pairs[0, :n, 1] = kinds, objects
        with torch.no_grad():
            memory, mask = meta_model.encode_instructions(pairs, np.array([n]))
        state = meta_model.initial_state(1)
        prev, subtask, action = None, None, None
        while True:
            obs = _readonly(world.obs[0])
            prev_t = torch.from_numpy((obs if prev is None else prev)[None].copy())
            obs_t = torch.from_numpy(obs[None].copy())
            termination = P.TerminationInfo(0, steps, None, None, 0.0, False)
            with torch.no_grad():
                if subtask is not None:
                    out = sub_model((prev_t, obs_t), torch.tensor([subtask[0]]), torch.tensor([subtask[1]]))
                    previous = obs if prev is None else prev
                    verb, target = np.array([subtask[0]]), np.array([subtask[1]])
                    p, done = (x[0] for x in sub.termination([previous], [obs], np.array([action]), verb, target))
                    assert p == pytest.approx(float(out.termination_prob[0]), abs=1e-6)
                    assert done == bool(out.termination_logit[0] >= 0)
                    termination = P.TerminationInfo(0, steps, subtask[0], subtask[1], p, done)
                    sub.prepare([previous], [obs], verb, target)  # the node's work ahead, for the subtask in force
                b = torch.tensor([termination.terminated or not termination.in_force])
                out_m, decision, state = meta_decision(meta_model, obs_t, b, state, memory, mask, greedy=True)
                expected = subtask_decision(out_m, decision, state, 0, texts)
                got, = meta.decide([0], [obs], [None], [lst], [termination], np.array([first]))
                first = False
                assert (got.verb, got.target, got.pointer, got.update) == (
                    expected.verb, expected.target, expected.pointer, expected.update)
                subtask = (got.verb, got.target)
                logits = sub_model((prev_t, obs_t), torch.tensor([subtask[0]]), torch.tensor([subtask[1]])).logits
                expected_action = int(sample_action(logits.float(), generator)[0])
                previous = obs if prev is None else prev
                action, probability, probs = (x[0] for x in sub.act([previous], [obs], np.array([subtask[0]]),
                                                                    np.array([subtask[1]])))
                assert action == expected_action, f"step {steps}"
                np.testing.assert_allclose(probs, logits.float()[0].softmax(-1).numpy(), rtol=0, atol=1e-6)
            prev = obs
            _, _, done_, _ = world.step(np.array([action]))
            steps += 1
            if done_[0] or steps >= 40:
                break
