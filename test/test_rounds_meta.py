"""The meta controller's round core (hcrl_ros/rounds/meta.py) in-process: no rclpy, no messages. The same rules
serve the single protocol (a batch of one) and a batched env; test_ros_protocol.py and test_ros_batch.py check
the node around it over DDS."""
from __future__ import annotations

import numpy as np
import pytest

from hcrl_ros import protocol as P
from hcrl_ros.rounds.episodes import Seen
from hcrl_ros.rounds.keys import Ignored
from hcrl_ros.rounds.meta import KEEP_EARLY, MetaRounds
from hcrl_ros.rounds.policies import WorldPolicies, make_meta_policy
from hcrl_ros.world.tasks import Instruction
from hcrl_ros.world.world import BatchedWorld, WorldConfig

RUN, OTHER_RUN = "0123456789abcdef", "fedcba9876543210"


class Log:
    def __init__(self):
        self.infos, self.errors = [], []

    def info(self, text):
        self.infos.append(text)

    def error(self, text):
        self.errors.append(text)


def make_core(answer_early: bool = False, max_batch: int = 1) -> MetaRounds:
    policies = WorldPolicies(lambda world: make_meta_policy("scripted", {"enemy_aware": True}, world))
    return MetaRounds(policies.get, Ignored(lambda text: None), Log(), answer_early=answer_early,
                      max_batch=max_batch)


@pytest.fixture(scope="module")
def world():
    w = BatchedWorld(1, WorldConfig(instructions=(Instruction(2, 0),)), 2)
    w.reset()
    return w


def the_list(episode: int, run_id: str = RUN, instruction=Instruction(2, 0)) -> P.InstructionList:
    return P.InstructionList(episode, "train", np.array([instruction.kind]), np.array([instruction.obj]),
                             (instruction.text,), 60, run_id)


def seen(world, episode: int, step: int, digest: str, run_id: str = RUN, done: bool = False) -> Seen:
    info = P.ObservationInfo(episode, step, 10, 0, 0, -0.1, -0.1 * step, done, False, 0, 1, 0, "Transform cow",
                             run_id, digest)
    return Seen(info, "original", lambda: world.obs[0])


def termination(episode: int, step: int, terminated: bool = False) -> P.TerminationInfo:
    if step == 0:
        return P.TerminationInfo(episode, step, None, None, 0.0, False)
    return P.TerminationInfo(episode, step, 2, 0, float(terminated), terminated)


def keys(reply) -> list:
    return [a.key for a in reply.answers]


def test_a_round_is_answered_once_it_holds_observation_list_and_termination(world):
    core = make_core()
    digest = the_list(0).digest
    assert keys(core.on_observations([seen(world, 0, 0, digest)], "observation")) == []
    assert keys(core.on_terminations([termination(0, 0)], "termination")) == []
    assert core.waiting_for() == "instructions"
    reply = core.on_instructions(the_list(0))  # the list came after the observation: buffered
    assert keys(reply) == [(0, 0)] and reply.answers[0].decision.instruction_text == "Transform cow"
    # a termination before its observation is kept for that round; a copy of an answered one asks for a re-send
    assert keys(core.on_terminations([termination(0, 1)], "termination")) == []
    assert core.on_terminations([termination(0, 0)], "termination").resend
    assert keys(core.on_terminations([termination(0, 9)], "termination")) == []  # far ahead
    assert keys(core.on_observations([seen(world, 0, 1, digest)], "observation")) == [(0, 1)]
    assert core.on_observations([seen(world, 0, 1, digest)], "observation").resend  # the env re-sent it
    assert keys(core.on_observations([seen(world, 0, 0, digest)], "observation")) == []
    assert dict(core.ignored.counts) == {"termination.duplicate": 1, "termination.out_of_order": 1,
                                         "observation.duplicate": 1, "observation.stale": 1}


def test_a_policy_that_ignores_the_termination_answers_without_it(world):
    core = make_core(answer_early=True)
    core.on_instructions(the_list(0))
    assert keys(core.on_observations([seen(world, 0, 0, the_list(0).digest)], "observation")) == [(0, 0)]
    assert keys(core.on_terminations([termination(0, 0)], "termination")) == []  # taken, not ignored
    assert core.ignored.total() == 0
    assert core.on_terminations([termination(0, 0)], "termination").resend


def test_only_the_list_the_observations_name_is_used(world):
    core = make_core()
    spoofed = the_list(0, instruction=Instruction(0, 2))
    core.on_instructions(spoofed)
    core.on_instructions(the_list(0, OTHER_RUN))
    core.on_instructions(the_list(0))
    core.on_observations([seen(world, 0, 0, the_list(0).digest)], "observation")
    reply = core.on_terminations([termination(0, 0)], "termination")
    assert reply.answers[0].decision.instruction_text == "Transform cow"
    assert core.ignored.counts["instructions.mismatched"] == 2
    core.on_instructions(spoofed)  # for the current episode, after the env's: mismatched at once
    assert core.ignored.counts["instructions.mismatched"] == 3
    digest_of_other = "0" * 16
    assert keys(core.on_observations([seen(world, 0, 1, digest_of_other)], "observation")) == []
    assert core.ignored.counts["observation.mismatched"] == 1  # an episode keeps its list


def test_a_malformed_run_id_is_invalid_before_anything_else(world):
    core = make_core()
    core.on_observations([seen(world, 0, 0, the_list(0).digest, run_id="not hex")], "observation")
    assert dict(core.ignored.counts) == {"observation.invalid": 1} and core.followed.run_id is None


def test_a_controller_that_joins_after_step_0_stays_silent_on_that_round(world):
    """A restarted meta controller hears an episode first at step 5: its predecessor may have answered that
    round, and it lacks the state that answer came from. It answers from the next round on."""
    core = make_core()
    digest = the_list(0).digest
    core.on_instructions(the_list(0))
    core.on_observations([seen(world, 0, 5, digest)], "observation")
    assert keys(core.on_terminations([termination(0, 5)], "termination")) == []
    core.on_terminations([termination(0, 6)], "termination")
    assert keys(core.on_observations([seen(world, 0, 6, digest)], "observation")) == [(0, 6)]
    assert core.ignored.total() == 0


def test_a_new_env_run_is_followed_from_its_first_observation(world):
    core = make_core()
    core.on_instructions(the_list(0))
    core.on_observations([seen(world, 0, 0, the_list(0).digest)], "observation")
    core.on_terminations([termination(0, 0)], "termination")
    restarted = the_list(0, "00112233aabbccdd", Instruction(0, 2))
    core.on_instructions(restarted)
    core.on_observations([seen(world, 0, 0, restarted.digest, run_id=restarted.run_id)], "observation")
    reply = core.on_terminations([termination(0, 0)], "termination")
    assert reply.answers[0].decision.instruction_text == "Visit pig"
    assert core.followed.run_changes == 1 and any("00112233aabbccdd" in t for t in core.logger.infos)


def test_a_batch_answers_the_episodes_that_hold_their_round(world):
    core = make_core(max_batch=3)
    lists = [the_list(e) for e in range(3)]
    for lst in lists[:2]:
        core.on_instructions(lst)
    reply = core.on_observations([seen(world, e, 0, lists[e].digest) for e in range(3)], "observation_batch")
    assert reply.new_round and keys(reply) == []
    assert keys(core.on_terminations([termination(e, 0) for e in range(3)], "termination_batch")) == [(0, 0), (1, 0)]
    assert keys(core.on_instructions(lists[2])) == [(2, 0)]  # its list came late: answered alone
    assert [a.key for a in core.round_answers] == [(0, 0), (1, 0), (2, 0)]  # what a re-send holds
    assert len({a.key for a in core.round_answers}) == 3 and len(core.followed) == 3
    slots = sorted(e.slot for e in core.followed.by_number.values())
    # episode 1 ends; episode 0 is no longer shown (the env aborted it); episode 3 starts in a free slot
    core.on_terminations([termination(e, 1) for e in (0, 2)], "termination_batch")
    reply = core.on_observations([seen(world, 1, 1, lists[1].digest, done=True), seen(world, 2, 1, lists[2].digest),
                                  seen(world, 3, 0, the_list(3).digest)], "observation_batch")
    assert keys(reply) == [(2, 1)] and sorted(core.followed.by_number) == [2, 3]
    assert slots == [0, 1, 2] and core.followed.get(3).slot == 3  # opened before the others closed
    core.on_observations([seen(world, 2, 2, lists[2].digest), seen(world, 3, 1, the_list(3).digest),
                          seen(world, 4, 0, the_list(4).digest)], "observation_batch")
    assert core.followed.get(4).slot == 0  # the lowest free one


def test_early_terminations_are_bounded_and_dropped_when_their_round_passes(world):
    core = make_core()
    digest = the_list(0).digest
    core.on_instructions(the_list(0))
    core.on_observations([seen(world, 0, 0, digest)], "observation")
    core.on_terminations([termination(0, 0)], "termination")
    for step in range(1, KEEP_EARLY + 3):  # at most one is the next round; the others are out of order
        core.on_terminations([termination(0, step)], "termination")
    assert len(core.early) == 1 and core.ignored.counts["termination.out_of_order"] == KEEP_EARLY + 1
    core.on_terminations([termination(5, 0)], "termination")  # an episode that cannot start next: counted
    assert core.ignored.counts["termination.out_of_order"] == KEEP_EARLY + 2
    core.on_terminations([termination(1, 0)], "termination")  # the next episode's first: kept too
    # episode 1 starts without episode 0's step 1 (the env aborted episode 0): its early termination is stale
    reply = core.on_observations([seen(world, 1, 0, the_list(1).digest)], "observation")
    assert len(core.early) == 0 and core.ignored.counts["termination.stale"] == 1
    assert core.followed.get(1).termination is not None and core.followed.get(0) is None


def test_an_out_of_range_decision_is_logged_and_not_answered(world):
    core = make_core()

    class Wrong:
        uses_termination = True

        def decide(self, slots, observations, infos, lists, terminations, new):
            return [P.SubtaskDecision(verb=9, target=0) for _ in slots]

    core.policy_for = lambda world: Wrong()
    core.on_instructions(the_list(0))
    core.on_observations([seen(world, 0, 0, the_list(0).digest)], "observation")
    assert keys(core.on_terminations([termination(0, 0)], "termination")) == []
    assert core.logger.errors and "out of range" in core.logger.errors[0]


def test_shuffled_and_repeated_messages_never_get_two_different_answers(world):
    """A fuzz of one episode's messages, each sent twice and in a random order: every round is answered at
    most once with one decision (copies ask for re-sends, never for new decisions)."""
    rng = np.random.default_rng(0)
    for trial in range(30):
        core = make_core(answer_early=bool(trial % 2))
        digest = the_list(0).digest
        steps = 6
        events = [("list", 0)] * 2 + [("obs", s) for s in range(steps)] * 2 + [("term", s) for s in range(steps)] * 2
        order = rng.permutation(len(events))
        answered = {}
        for i in order:
            kind, step = events[i]
            if kind == "list":
                reply = core.on_instructions(the_list(0))
            elif kind == "obs":
                reply = core.on_observations([seen(world, 0, step, digest)], "observation")
            else:
                reply = core.on_terminations([termination(0, step)], "termination")
            for a in reply.answers:
                assert a.key not in answered, f"trial {trial}: {a.key} answered twice"
                answered[a.key] = a.decision
