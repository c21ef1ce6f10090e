"""The subtask controller's round core (hcrl_ros/rounds/subtask.py) in-process: no rclpy, no messages; the
restart rule (a controller killed between its two answers of one step, and its successor) included.
test_ros_protocol.py and test_ros_batch.py check the node around it over DDS."""
from __future__ import annotations

import numpy as np
import pytest

from hcrl_ros import protocol as P
from hcrl_ros.rounds.episodes import Seen
from hcrl_ros.rounds.keys import Ignored
from hcrl_ros.rounds.policies import WorldPolicies, make_subtask_policy
from hcrl_ros.rounds.subtask import KEEP_EARLY, SubtaskRounds
from hcrl_ros.world.experts import subtask_expert
from hcrl_ros.world.tasks import Instruction
from hcrl_ros.world.world import BatchedWorld, WorldConfig

RUN = "0123456789abcdef"
DIGEST = "f" * 16
VISIT_PIG = (0, 2)


class Log:
    def __init__(self):
        self.infos = []

    def info(self, text):
        self.infos.append(text)


def make_core(compute_ahead: bool = True) -> SubtaskRounds:
    policies = WorldPolicies(lambda world: make_subtask_policy("expert", {}, world))
    return SubtaskRounds(policies.get, Ignored(lambda text: None), Log(), compute_ahead=compute_ahead)


class Env:
    """A one-row world stepped by hand: the observations a controller sees, frozen per step."""

    def __init__(self, seed: int = 2):
        # visit pig, then transform cow: the episode goes on after the first subtask is done
        self.world = BatchedWorld(1, WorldConfig(instructions=(Instruction(0, 2), Instruction(2, 0))), seed)
        self.world.reset()
        self.frames = [self.world.obs[0].copy()]

    def step(self, action: int) -> None:
        self.world.step(np.array([action]))
        self.frames.append(self.world.obs[0].copy())

    def seen(self, episode: int, step: int, done: bool = False) -> Seen:
        info = P.ObservationInfo(episode, step, 10, 0, 0, -0.1, -0.1 * step, done, False, 0, 1, 0, "Visit pig",
                                 RUN, DIGEST)
        frame = self.frames[min(step, len(self.frames) - 1)]
        return Seen(info, "original", lambda: frame)


def expert_action(obs, subtask) -> int:
    return int(subtask_expert(obs[None], np.array([subtask[0]]), np.array([subtask[1]]))[0][0])


def test_each_observation_gets_the_termination_and_each_subtask_an_action():
    env, core = Env(), make_core()
    reply = core.on_observations([env.seen(0, 0)], "observation")
    assert reply.new_round and reply.actions == []
    (t,) = reply.terminations
    assert (t.key, t.subtask, t.probability, t.terminated) == ((0, 0), None, 0.0, False)
    (a,) = core.on_subtasks([((0, 0), VISIT_PIG)], "subtask").actions
    assert (a.key, a.action) == ((0, 0), expert_action(env.frames[0], VISIT_PIG))
    env.step(a.action)
    (t,) = core.on_observations([env.seen(0, 1)], "observation").terminations
    assert t.subtask == VISIT_PIG and t.key == (0, 1)
    (b,) = core.on_subtasks([((0, 1), VISIT_PIG)], "subtask").actions  # computed ahead: the meta kept it
    assert b.action == expert_action(env.frames[1], VISIT_PIG) and core.ahead_hits == 1


def test_copies_ask_for_re_sends_and_bad_keys_are_counted():
    env, core = Env(), make_core()
    core.on_observations([env.seen(0, 0)], "observation")
    core.on_subtasks([((0, 0), VISIT_PIG)], "subtask")
    assert core.on_observations([env.seen(0, 0)], "observation").resend  # the env re-sent the round
    assert core.on_subtasks([((0, 0), VISIT_PIG)], "subtask").resend      # the meta re-sent its subtask
    assert core.on_subtasks([((0, 3), VISIT_PIG)], "subtask").actions == []  # far ahead
    assert core.on_observations([env.seen(0, 5)], "observation").terminations == []
    assert dict(core.ignored.counts) == {"observation.duplicate": 1, "subtask.duplicate": 1,
                                         "subtask.out_of_order": 1, "observation.out_of_order": 1}


def test_a_subtask_before_its_observation_is_kept_and_answered_first():
    env, core = Env(), make_core()
    core.on_observations([env.seen(0, 0)], "observation")
    (a,) = core.on_subtasks([((0, 0), VISIT_PIG)], "subtask").actions
    env.step(a.action)
    assert core.on_subtasks([((0, 1), VISIT_PIG)], "subtask").actions == []  # its observation is still on the way
    reply = core.on_observations([env.seen(0, 1)], "observation")
    assert [t.key for t in reply.terminations] == [(0, 1)] and [x.key for x in reply.actions] == [(0, 1)]
    for step in range(2, 3 + KEEP_EARLY):
        core.on_subtasks([((0, step), VISIT_PIG)], "subtask")
    assert len(core.early) == 1 and core.ignored.counts["subtask.out_of_order"] == KEEP_EARLY


def test_the_oracle_terminates_the_subtask_in_force_when_it_is_done():
    env, core = Env(), make_core()
    core.on_observations([env.seen(0, 0)], "observation")
    action = core.on_subtasks([((0, 0), VISIT_PIG)], "subtask").actions[0].action
    for step in range(1, 40):
        env.step(action)
        (t,) = core.on_observations([env.seen(0, step)], "observation").terminations
        if t.terminated:
            break
        action = core.on_subtasks([((0, step), VISIT_PIG)], "subtask").actions[0].action
    assert t.terminated and t.probability == 1.0 and t.subtask == VISIT_PIG


def test_a_controller_killed_between_its_two_answers_is_not_contradicted_by_its_successor():
    """The soak's case: the first controller answered step s's termination with the subtask in force and was
    killed before its action; the env re-sends s_t. The restarted controller does not know the subtask in
    force: it says nothing on that round (no termination saying none is in force, no action), and answers
    the next episode from its step 0."""
    env, first = Env(), make_core()
    first.on_observations([env.seen(0, 0)], "observation")
    action = first.on_subtasks([((0, 0), VISIT_PIG)], "subtask").actions[0].action
    env.step(action)
    (said,) = first.on_observations([env.seen(0, 1)], "observation").terminations
    assert said.subtask == VISIT_PIG  # ... and the first controller is killed here, before its action
    successor = make_core()
    reply = successor.on_observations([env.seen(0, 1)], "observation")  # the env's re-send
    assert reply.terminations == [] and reply.actions == [] and not reply.resend
    assert successor.on_subtasks([((0, 1), VISIT_PIG)], "subtask").actions == []  # the meta's re-send
    assert successor.on_observations([env.seen(0, 1)], "observation").terminations == []
    assert successor.ignored.counts == {"observation.duplicate": 1}
    # the env aborts the episode after its action timeout; the next one is answered from its first step
    (t,) = successor.on_observations([env.seen(1, 0)], "observation").terminations
    assert t.key == (1, 0) and t.subtask is None
    assert successor.on_subtasks([((1, 0), VISIT_PIG)], "subtask").actions[0].key == (1, 0)


def test_a_batch_is_answered_in_one_pass_and_an_aborted_episode_is_closed():
    envs = [Env(seed) for seed in (2, 3, 4)]
    core = make_core()
    reply = core.on_observations([e.seen(k, 0) for k, e in enumerate(envs)], "observation_batch")
    assert [t.key for t in reply.terminations] == [(0, 0), (1, 0), (2, 0)]
    bad_and_good = [((0, 0), VISIT_PIG), ((0, 0), VISIT_PIG), ((2, 0), (1, 7))]
    actions = core.on_subtasks(bad_and_good, "subtask_batch").actions
    assert [a.key for a in actions] == [(0, 0), (2, 0)] and core.ignored.counts == {"subtask_batch.duplicate": 1}
    assert actions[0].action == expert_action(envs[0].frames[0], VISIT_PIG)
    assert [a.key for a in core.on_subtasks([((1, 0), VISIT_PIG)], "subtask_batch").actions] == [(1, 0)]
    assert [a.key for a in core.round_actions] == [(0, 0), (2, 0), (1, 0)]  # what a re-send holds
    for k, a in zip((0, 2, 1), core.round_actions):
        envs[k].step(a.action)
    reply = core.on_observations([envs[0].seen(0, 1), envs[1].seen(1, 1)], "observation_batch")  # 2 aborted
    assert [t.key for t in reply.terminations] == [(0, 1), (1, 1)] and sorted(core.followed.by_number) == [0, 1]


@pytest.mark.parametrize("compute_ahead", [True, False])
def test_shuffled_and_repeated_messages_never_get_two_answers(compute_ahead):
    """A fuzz of one episode's rounds, each message sent twice, in a random order: every round gets at most
    one termination and one action."""
    env = Env()
    for _ in range(8):
        env.step(int(np.random.default_rng(len(env.frames)).integers(0, 4)))
    rng = np.random.default_rng(1)
    for trial in range(25):
        core = make_core(compute_ahead)
        events = [("obs", s) for s in range(8)] * 2 + [("sub", s) for s in range(8)] * 2
        terminations, actions = set(), set()
        for i in rng.permutation(len(events)):
            kind, step = events[i]
            reply = (core.on_observations([env.seen(0, step)], "observation") if kind == "obs"
                     else core.on_subtasks([((0, step), VISIT_PIG)], "subtask"))
            for t in reply.terminations:
                assert t.key not in terminations, f"trial {trial}: two terminations for {t.key}"
                terminations.add(t.key)
            for a in reply.actions:
                assert a.key not in actions, f"trial {trial}: two actions for {a.key}"
                actions.add(a.key)
