"""Round protocol integrity: conversion and range checks, the policy registry, and each node under crafted
messages (stale, duplicate, out-of-order, out-of-range) published at it by fake peers. The node under test
runs in this process (same class as the console script) with the fake peers on one executor, over real DDS.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

import hcrl_msgs.msg as M
from hcrl_ros import protocol as P
from hcrl_ros.ros import convert as C
from hcrl_ros.rounds.keys import classify_answer, classify_next
from hcrl_ros.rounds.policies import PolicyError, make_meta_policy, make_subtask_policy
from hcrl_ros.ros.qos import (
    ACTION_TOPIC, INSTRUCTIONS_TOPIC, LATCHED_QOS, OBSERVATION_TOPIC, ROUND_QOS, SUBTASK_TOPIC, TERMINATION_TOPIC,
    wait_until,
)
from hcrl_ros.world.experts import ExpertAgent, subtask_expert
from hcrl_ros.world.objects import NUM_CHANNELS
from hcrl_ros.world.tasks import Instruction, parse_instruction_list
from hcrl_ros.world.world import BatchedWorld, WorldConfig


# ---------------------------------------------------------------- no ROS graph
def test_classify_keys():
    assert classify_next((0, 0), None) == "ok"
    assert classify_next((3, 5), (3, 4)) == "ok"
    assert classify_next((4, 0), (3, 9)) == "ok"
    assert classify_next((3, 4), (3, 4)) == "duplicate"
    assert classify_next((3, 2), (3, 4)) == "stale"
    assert classify_next((2, 0), (3, 4)) == "stale"
    assert classify_next((3, 7), (3, 4)) == "out_of_order"
    assert classify_next((4, 2), (3, 4)) == "out_of_order"
    assert classify_answer((3, 4), (3, 4), False) == "ok"
    assert classify_answer((3, 4), (3, 4), True) == "duplicate"
    assert classify_answer((3, 3), (3, 4), False, last=(3, 3)) == "duplicate"
    assert classify_answer((3, 1), (3, 4), False, last=(3, 3)) == "stale"
    assert classify_answer((3, 5), (3, 4), False) == "out_of_order"


def test_conversion_round_trip_and_names():
    world = BatchedWorld(1, WorldConfig(split="train"), 0)
    world.reset()
    info = P.ObservationInfo(2, 7, 9, int(world.agent[0, 0]), int(world.agent[0, 1]), -0.1, -0.7, False, False,
                             1, 4, 1, "Visit cow")
    msg = C.observation_msg(world.obs[0], info)
    assert np.array_equal(C.observation_from_msg(msg), world.obs[0])
    assert C.observation_info(msg) == info and msg.header.frame_id == "hcrl_grid"
    instructions = parse_instruction_list("Visit cow; Pick up all milk")
    lst = C.instruction_list_from_msg(C.instruction_list_msg(instructions, 2, "train", 60, run_id=RUN))
    assert lst.instructions == instructions and lst.texts == ("Visit cow", "Pick up all milk")
    assert lst.run_id == RUN and lst.digest == P.instructions_digest("train", [0, 3], [0, 7], lst.texts, 60)
    sub = C.subtask_msg(2, 7, P.SubtaskDecision(1, 7, pointer=1, instruction_text="Pick up all milk"))
    assert (sub.verb_name, sub.target_name) == ("pick_up", "milk") and C.subtask_from_msg(sub) == (1, 7)
    act = C.action_msg(2, 7, 11)
    assert act.action_name == "transform_west" and C.action_from_msg(act) == 11
    term = C.termination_msg(2, 7, None, None, 0.0, False)
    assert not term.in_force and term.verb_name == "" and not C.termination_from_msg(term).in_force


def test_instructions_digest_is_the_sha256_of_one_canonical_encoding():
    import hashlib

    texts = ("Visit cow", "Pick up all milk")
    expected = hashlib.sha256(b'["train",[0,3],[0,7],["Visit cow","Pick up all milk"],60]').hexdigest()[:16]
    assert P.instructions_digest("train", [0, 3], [0, 7], texts, 60) == expected
    # the same from numpy arrays, bytes (a decoded message's uint8[]) and the dataclass
    lst = P.InstructionList(4, "train", np.array([0, 3]), np.array([0, 7]), texts, 60, RUN)
    assert lst.digest == P.instructions_digest("train", b"\x00\x03", bytes([0, 7]), list(texts), np.int64(60))
    assert lst.digest == expected  # neither the episode nor the run id is in it
    changed = [("test1", [0, 3], [0, 7], texts, 60), ("train", [0, 4], [0, 7], texts, 60),
               ("train", [0, 3], [0, 8], texts, 60), ("train", [0, 3], [0, 7], ("Visit cow", "Pick up milk"), 60),
               ("train", [0, 3], [0, 7], texts, 61), ("train", [3, 0], [7, 0], texts[::-1], 60)]
    assert len({P.instructions_digest(*c) for c in changed} | {expected}) == len(changed) + 1
    run_ids = {P.new_run_id() for _ in range(100)}
    assert len(run_ids) == 100 and all(P.is_hex_id(r) for r in run_ids)
    assert not any(P.is_hex_id(x) for x in ("", "0123456789ABCDEF", "0123456789abcde", "0123456789abcdefa"))


def test_out_of_range_ids_are_rejected_with_a_clear_reason():
    with pytest.raises(C.Rejected, match=r"action 99 out of range 0\.\.12"):
        C.action_from_msg(M.Action(action=99))
    with pytest.raises(C.Rejected, match=r"subtask verb 7 out of range 0\.\.2"):
        C.subtask_from_msg(M.SubtaskArguments(verb=7, target=0))
    with pytest.raises(C.Rejected, match=r"subtask target object 40 out of range 0\.\.14"):
        C.subtask_from_msg(M.SubtaskArguments(verb=0, target=40))
    with pytest.raises(C.Rejected, match=r"instruction 1: object 40 out of range"):
        C.instruction_list_from_msg(M.InstructionList(kinds=[0, 1], objects=[0, 40], texts=["a", "b"], max_steps=5))
    with pytest.raises(C.Rejected, match="kinds but"):
        C.instruction_list_from_msg(M.InstructionList(kinds=[0, 1], objects=[0], max_steps=5))
    with pytest.raises(C.Rejected, match="2 kinds but 1 texts"):
        C.instruction_list_from_msg(M.InstructionList(kinds=[0, 1], objects=[0, 3], texts=["Visit cow"], max_steps=5))
    with pytest.raises(C.Rejected, match=r"instruction 1: text 'Visit milk' does not match kind 1, object 2 "
                                         r"\('Pick up pig'\)"):
        C.instruction_list_from_msg(M.InstructionList(kinds=[0, 1], objects=[0, 2], texts=["Visit cow", "Visit milk"],
                                                      max_steps=5, run_id=RUN))
    with pytest.raises(C.Rejected, match="instruction list run_id '' is not 16 lowercase hex digits"):
        C.instruction_list_from_msg(M.InstructionList(kinds=[0], objects=[0], texts=["Visit cow"], max_steps=5))
    with pytest.raises(C.Rejected, match="observation instructions_digest 'x' is not 16"):
        C.observation_binding(M.Observation(run_id=RUN, instructions_digest="x"))
    with pytest.raises(C.Rejected, match="termination verb 7"):
        C.termination_from_msg(M.Termination(in_force=True, verb=7, verb_name="x"))
    with pytest.raises(C.Rejected, match="no subtask in force names verb 2"):
        C.termination_from_msg(M.Termination(in_force=False, verb=2))
    with pytest.raises(C.Rejected, match="observation shape"):
        C.observation_from_msg(M.Observation(channels=3, height=10, width=10))
    with pytest.raises(C.Rejected, match="cells"):
        C.observation_from_msg(M.Observation(channels=NUM_CHANNELS, height=10, width=10, grid=bytes(5)))


def test_fields_beside_the_ids_are_checked():
    """Names, probabilities and the observation's scalars: what a policy or a bag's reader may read."""
    world = BatchedWorld(1, WorldConfig(split="train"), 0)
    world.reset()
    row, col = int(world.agent[0, 0]), int(world.agent[0, 1])
    info = P.ObservationInfo(0, 3, 10, row, col, 0.0, 0.0, False, False, 1, 4, 1, "Visit cow")
    for field, value, reason in (("agent_row", (row + 1) % 10, r"agent at \(\d+, \d+\), its grid's at"),
                                 ("map_size", 11, "map_size 11 out of range 1..10"),
                                 ("num_instructions", 0, "num_instructions 0 out of range"),
                                 ("num_instructions", 51, "num_instructions 51 out of range 1..50"),
                                 ("current_instruction", 5, "current_instruction 5 > num_instructions 4"),
                                 ("reward", float("nan"), "reward nan is not finite")):
        msg = C.observation_msg(world.obs[0], info)
        setattr(msg, field, value)
        with pytest.raises(C.Rejected, match=reason):
            C.observation_from_msg(msg)
    assert C.action_from_msg(M.Action(action=4)) == 4  # names left empty (ros2 topic pub with the ids): fine
    with pytest.raises(C.Rejected, match=r"action_name 'move_north' does not match its id \('move_east'\)"):
        C.action_from_msg(M.Action(action=4, action_name="move_north"))
    with pytest.raises(C.Rejected, match="action probability nan outside 0..1"):
        C.action_from_msg(M.Action(action=4, probability=float("nan")))
    with pytest.raises(C.Rejected, match="action probabilities has 3 entries, expected 0 or 13"):
        C.action_from_msg(M.Action(action=4, probabilities=[0.5, 0.25, 0.25]))
    with pytest.raises(C.Rejected, match=r"action probabilities\[0\] inf outside"):
        C.action_from_msg(M.Action(action=4, probabilities=[float("inf")] * 13))
    with pytest.raises(C.Rejected, match="subtask target_name 'pig' does not match its id"):
        C.subtask_from_msg(M.SubtaskArguments(verb=0, target=0, target_name="pig"))
    with pytest.raises(C.Rejected, match="subtask update_probability 1.5 outside"):
        C.subtask_from_msg(M.SubtaskArguments(verb=0, target=0, update_probability=1.5))
    with pytest.raises(C.Rejected, match="subtask shift 5, expected -1, 0 or 1"):
        C.subtask_from_msg(M.SubtaskArguments(verb=0, target=0, shift=5))
    with pytest.raises(C.Rejected, match=r"subtask pointer_distribution\[1\] nan outside"):
        C.subtask_from_msg(M.SubtaskArguments(verb=0, target=0, pointer_distribution=[1.0, float("nan")]))
    with pytest.raises(C.Rejected, match="termination verb_name 'pick_up' does not match"):
        C.termination_from_msg(M.Termination(in_force=True, verb=0, verb_name="pick_up"))


def test_policy_registry_and_experts_match_the_world_owners_agent():
    with pytest.raises(PolicyError, match="unknown meta controller policy 'nope' \\(known: learned, scripted"):
        make_meta_policy("nope")
    with pytest.raises(PolicyError, match="known: expert"):
        make_subtask_policy("nope")
    world = BatchedWorld(1, WorldConfig(split="train"), 3)
    world.reset()
    agent = ExpertAgent("near-optimal")
    meta, sub = make_meta_policy("scripted", {"enemy_aware": True}), make_subtask_policy("expert")
    il = world.instruction_list(0)
    lst = P.InstructionList(0, "train", np.array([i.kind for i in il]), np.array([i.obj for i in il]),
                            tuple(i.text for i in il), world.max_steps)
    prev = prev_action = None
    for step in range(15):
        obs = world.obs[0].copy()
        info = P.ObservationInfo(0, step, 10, 0, 0, 0.0, 0.0, False, False, int(world.current_instruction[0]), len(lst),
                                 int(world.current_instruction[0]), "")
        d, = meta.decide([0], [obs], [info], [lst], [P.TerminationInfo(0, step, None, None, 0.0, False)],
                         np.array([step == 0]))
        action = int(sub.act([obs if prev is None else prev], [obs], *_arrays((d.verb, d.target)))[0][0])
        expected = int(agent.act(world)[0])
        assert action == expected and (d.verb, d.target) == tuple(int(x[0]) for x in agent.last_subtask)
        if prev is not None:  # the oracle's termination of the subtask in force
            p, done = _one(sub.termination([prev], [obs], np.array([prev_action]), *_arrays((d.verb, d.target))))
            assert p in (0.0, 1.0) and done == (p == 1.0)
        prev, prev_action = obs, action
        _, _, done, _ = world.step(np.array([action]))
        if done[0]:
            break


def test_learned_subtask_policy_plugs_into_the_registry(tmp_path):
    torch = pytest.importorskip("torch")
    from hcrl_ros.agents.checkpoint import save_checkpoint
    from hcrl_ros.agents.subtask_controller import SubtaskController

    with pytest.raises(PolicyError, match="needs parameter 'checkpoint'"):
        make_subtask_policy("learned")
    with pytest.raises(PolicyError, match="not found"):
        make_subtask_policy("learned", {"checkpoint": str(tmp_path / "missing.pt")})
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "sc.pt", SubtaskController())
    policy = make_subtask_policy("learned", {"checkpoint": str(path)})
    world = BatchedWorld(1, WorldConfig(split="train"), 0)
    world.reset()
    obs = world.obs[0].copy()
    obs.setflags(write=False)  # as a message buffer is
    action, p, probs = _one(policy.act([obs], [obs], *_arrays((0, 0))))
    assert 0 <= action < 13 and len(probs) == 13 and p == pytest.approx(probs[action])  # sampled
    prob, done = _one(policy.termination([obs], [obs], np.array([action]), *_arrays((0, 0))))
    assert 0.0 <= prob <= 1.0 and done == (prob >= 0.5)


def test_learned_policies_run_on_the_device_asked_for():
    """device:=cpu runs the shipped controllers on the CPU; a CUDA device this machine lacks, or a name that is
    none, is refused when the policy is made (the node's start), with the reason."""
    torch = pytest.importorskip("torch")
    for make, checkpoint in ((make_subtask_policy, "models/subtask_controller.pt"),
                             (make_meta_policy, "models/meta_controller.pt")):
        assert make("learned", {"checkpoint": checkpoint, "device": "cpu"}).device == torch.device("cpu")
        if not torch.cuda.is_available():
            with pytest.raises(PolicyError, match="no CUDA device visible to torch"):
                make("learned", {"checkpoint": checkpoint, "device": "cuda"})
        with pytest.raises(PolicyError, match="expected auto"):
            make("learned", {"checkpoint": checkpoint, "device": "gpu"})


def test_learned_policies_run_under_bf16_autocast():
    """precision:=bf16 (what auto picks on a CPU with native bf16): the shipped controllers run under bf16
    autocast and still give valid decisions, terminations and actions, and finish an episode's first lists."""
    pytest.importorskip("torch")
    meta = make_meta_policy("learned", {"checkpoint": "models/meta_controller.pt", "precision": "bf16"})
    sub = make_subtask_policy("learned", {"checkpoint": "models/subtask_controller.pt", "precision": "bf16"})
    world = BatchedWorld(1, WorldConfig(split="test1", num_instructions=(3,)), seed=3)
    world.reset()
    n = int(world.num_instructions[0])
    listing = [Instruction(int(k), int(o)) for k, o in world.instructions[0, :n]]
    instructions = P.InstructionList(episode=0, split="test1", kinds=np.array([i.kind for i in listing]),
                                     objects=np.array([i.obj for i in listing]),
                                     texts=tuple(i.text for i in listing), max_steps=int(world.max_steps))
    prev, subtask, termination = None, None, P.TerminationInfo(0, 0, None, None, 0.0, False)
    for step in range(60):
        obs = world.obs[0].copy()
        if subtask is not None:
            probability, done = _one(sub.termination([prev], [obs], np.array([-1]), *_arrays(subtask)))
            assert 0.0 <= probability <= 1.0 and done == (probability >= 0.5)
            termination = P.TerminationInfo(0, step, subtask[0], subtask[1], probability, done)
        decision, = meta.decide([0], [obs], [None], [instructions], [termination], np.array([step == 0]))
        subtask = (decision.verb, decision.target)
        action, p, probs = _one(sub.act([obs if prev is None else prev], [obs], *_arrays(subtask)))
        assert 0 <= action < 13 and p == pytest.approx(probs[action], rel=1e-5)
        prev = obs
        _, _, done, _ = world.step(np.array([action]))
        if done[0]:
            break
    assert world.current_instruction[0] >= 1 or done[0]  # it gets on with the list


# ---------------------------------------------------------------- nodes under crafted messages
NS = "/hcrl_proto"


class Harness:
    """The node under test and fake peers on one executor; `spin_until` also calls the node's tick()."""

    def __init__(self, ros_context, node):
        from rclpy.executors import SingleThreadedExecutor

        self.node = node
        self.executor = SingleThreadedExecutor(context=ros_context)
        self.executor.add_node(node)
        self.fakes = []

    def add(self, fake):
        self.executor.add_node(fake)
        return fake

    def spin_until(self, predicate, timeout=10.0) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
            self.node.tick()
        return True

    def spin_for(self, seconds):
        self.spin_until(lambda: False, seconds)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def _arrays(subtask) -> tuple[np.ndarray, np.ndarray]:
    """verb, target [1] of one subtask: a policy's inputs for a batch of one."""
    return np.array([subtask[0]]), np.array([subtask[1]])


def _one(outputs) -> tuple:
    """The first row of each of a policy's outputs."""
    return tuple(x[0] for x in outputs)


def _overrides(**values):
    from rclpy.parameter import Parameter

    return [Parameter(k, value=v) for k, v in values.items()]


RUN = "0123456789abcdef"  # the fake env's run id


def _obs_msg(world, episode, step, done=False, digest="f" * 16, run_id=RUN):
    info = P.ObservationInfo(episode, step, 10, int(world.agent[0, 0]), int(world.agent[0, 1]), -0.1, -0.1 * step,
                             done, False, 0, 1, 0, "Visit cow", run_id, digest)
    return C.observation_msg(world.obs[0], info)


@pytest.fixture
def harness(ros_context):
    made = []

    def make(node):
        h = Harness(ros_context, node)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def test_env_node_ignores_stale_duplicate_out_of_order_and_invalid_actions(ros_context, make_node, harness):
    from hcrl_ros.ros.env_node import EnvNode

    env = EnvNode(context=ros_context, namespace=NS,
                  parameter_overrides=_overrides(seed=5, action_timeout=30.0, resend_period=0.0, status_period=0.0))
    h = harness(env)
    sc, meta = h.add(make_node("fake_sc", namespace=NS)), h.add(make_node("fake_meta", namespace=NS))
    got = []
    sc.create_subscription(M.Observation, OBSERVATION_TOPIC, got.append, ROUND_QOS)
    meta.create_subscription(M.Observation, OBSERVATION_TOPIC, lambda m: None, ROUND_QOS)
    meta.create_publisher(M.SubtaskArguments, SUBTASK_TOPIC, ROUND_QOS)
    meta.create_subscription(M.Termination, TERMINATION_TOPIC, lambda m: None, ROUND_QOS)
    sc.create_subscription(M.SubtaskArguments, SUBTASK_TOPIC, lambda m: None, ROUND_QOS)
    act = sc.create_publisher(M.Action, ACTION_TOPIC, ROUND_QOS)
    assert h.spin_until(lambda: len(got) == 1), "the env never started a round with both peers matched"
    assert (got[0].episode, got[0].step) == (0, 0)

    def send(episode, step, action=1):
        act.publish(M.Action(episode=episode, step=step, action=action))

    send(0, 0, 4)
    assert h.spin_until(lambda: len(got) == 2) and (got[1].episode, got[1].step) == (0, 1)
    send(0, 0, 4)       # the same answer again: duplicate
    send(0, 7)          # a step ahead: out of order
    send(3, 0)          # a future episode: out of order
    send(0, 1, 99)      # out-of-range action id: invalid
    assert h.spin_until(lambda: env.reject.total() == 4)
    h.spin_for(0.2)
    assert len(got) == 2, "a crafted action moved the world"
    send(0, 1, 2)
    assert h.spin_until(lambda: len(got) == 3) and (got[2].episode, got[2].step) == (0, 2)
    send(0, 1, 2)       # now an old step: its copy is a duplicate; (0, 0) is stale
    send(0, 0, 2)
    assert h.spin_until(lambda: env.reject.total() == 6)
    assert dict(env.reject.counts) == {"action.duplicate": 2, "action.out_of_order": 2, "action.invalid": 1,
                                       "action.stale": 1}
    assert env.rounds == 2 and len(got) == 3


def test_env_node_resends_an_unanswered_observation(ros_context, make_node, harness):
    from hcrl_ros.ros.env_node import EnvNode

    env = EnvNode(context=ros_context, namespace=NS,
                  parameter_overrides=_overrides(seed=5, action_timeout=30.0, resend_period=0.2, status_period=0.0))
    h = harness(env)
    sc, meta = h.add(make_node("fake_sc", namespace=NS)), h.add(make_node("fake_meta", namespace=NS))
    got = []
    sc.create_subscription(M.Observation, OBSERVATION_TOPIC, got.append, ROUND_QOS)
    meta.create_subscription(M.Observation, OBSERVATION_TOPIC, lambda m: None, ROUND_QOS)
    meta.create_publisher(M.SubtaskArguments, SUBTASK_TOPIC, ROUND_QOS)
    meta.create_subscription(M.Termination, TERMINATION_TOPIC, lambda m: None, ROUND_QOS)
    sc.create_subscription(M.SubtaskArguments, SUBTASK_TOPIC, lambda m: None, ROUND_QOS)
    act = sc.create_publisher(M.Action, ACTION_TOPIC, ROUND_QOS)
    assert h.spin_until(lambda: len(got) >= 3), "no observation re-sent"
    assert {(m.episode, m.step) for m in got} == {(0, 0)} and env.resent >= 2
    assert np.array_equal(C.observation_from_msg(got[0]), C.observation_from_msg(got[-1]))
    n = len(got)
    act.publish(C.action_msg(0, 0, 1))
    assert h.spin_until(lambda: any(m.step == 1 for m in got[n:]))
    assert env.rounds == 1


def test_env_node_refuses_a_malformed_instruction_list_and_keeps_serving(ros_context, make_node, harness):
    from rclpy.parameter import Parameter

    from hcrl_ros.ros.env_node import EnvNode

    with pytest.raises(ValueError, match="unknown object 'moon'"):
        EnvNode(context=ros_context, namespace=NS, parameter_overrides=_overrides(instructions="Visit moon"))
    env = EnvNode(context=ros_context, namespace=NS,
                  parameter_overrides=_overrides(instructions="Visit cow", seed=1, resend_period=0.0,
                                                 status_period=0.0))
    h = harness(env)
    sc, meta = h.add(make_node("fake_sc", namespace=NS)), h.add(make_node("fake_meta", namespace=NS))
    got, lists = [], []
    sc.create_subscription(M.Observation, OBSERVATION_TOPIC, got.append, ROUND_QOS)
    sc.create_subscription(M.InstructionList, INSTRUCTIONS_TOPIC, lists.append, LATCHED_QOS)
    meta.create_subscription(M.Observation, OBSERVATION_TOPIC, lambda m: None, ROUND_QOS)
    meta.create_publisher(M.SubtaskArguments, SUBTASK_TOPIC, ROUND_QOS)
    meta.create_subscription(M.Termination, TERMINATION_TOPIC, lambda m: None, ROUND_QOS)
    sc.create_subscription(M.SubtaskArguments, SUBTASK_TOPIC, lambda m: None, ROUND_QOS)
    act = sc.create_publisher(M.Action, ACTION_TOPIC, ROUND_QOS)
    assert h.spin_until(lambda: len(got) == 1 and len(lists) == 1)
    for bad, reason in (("Visit moon", "unknown object 'moon'"), ("Fly cow", "unknown verb 'fly'"),
                        ("", "")):
        result = env.set_parameters([Parameter("instructions", value=bad)])[0]
        if bad:
            assert not result.successful and reason in result.reason
        else:
            assert result.successful  # '' = draw from the split again
    result = env.set_parameters([Parameter("split", value="test1")])[0]
    assert not result.successful  # read-only
    result = env.set_parameters([Parameter("instructions", value="Transform pig; Visit cow")])[0]
    assert result.successful
    # still serving: rounds go on; the accepted list applies from the next episode
    for _ in range(3):
        n = len(got)
        act.publish(C.action_msg(got[-1].episode, got[-1].step, 0))
        assert h.spin_until(lambda: len(got) == n + 1)
    assert env.rounds == 3 and [str(t) for t in lists[0].texts] == ["Visit cow"]
    env.abort("test: next episode")
    assert h.spin_until(lambda: len(lists) == 2)
    assert list(lists[1].texts) == ["Transform pig", "Visit cow"]


def _subtask_rig(node, make_node, harness):
    """A subtask controller node between a fake env and a fake meta controller, matched: (harness, observation
    and subtask publishers, terminations and actions received)."""
    h = harness(node)
    env, meta = h.add(make_node("fake_env", namespace=NS)), h.add(make_node("fake_meta", namespace=NS))
    terms, actions = [], []
    obs_pub = env.create_publisher(M.Observation, OBSERVATION_TOPIC, ROUND_QOS)
    env.create_subscription(M.Action, ACTION_TOPIC, actions.append, ROUND_QOS)
    meta.create_subscription(M.Termination, TERMINATION_TOPIC, terms.append, ROUND_QOS)
    sub_pub = meta.create_publisher(M.SubtaskArguments, SUBTASK_TOPIC, ROUND_QOS)
    assert wait_until(lambda: obs_pub.get_subscription_count() and sub_pub.get_subscription_count()
                      and node.action_pub.get_subscription_count() and node.termination_pub.get_subscription_count(),
                      10)
    return h, obs_pub, sub_pub, terms, actions


def test_a_subtask_controller_restarted_between_its_two_answers_does_not_contradict_its_predecessor(
        ros_context, make_node, harness):
    """The first controller answers step 1's termination (visit pig in force) and stops before its action (it
    is no longer spun: killed, as far as its peers can tell). Its successor hears the env's re-sent step-1
    observation and the meta controller's re-sent subtask: it says nothing on that round (it cannot know the
    subtask in force), then answers the next episode from its first step."""
    from hcrl_ros.ros.subtask_controller_node import SubtaskControllerNode

    world = BatchedWorld(1, WorldConfig(instructions=(Instruction(0, 2), Instruction(2, 0))), 2)
    world.reset()
    first = SubtaskControllerNode(context=ros_context, namespace=NS, parameter_overrides=_overrides(status_period=0.0))
    h, obs_pub, sub_pub, terms, actions = _subtask_rig(first, make_node, harness)
    obs_pub.publish(_obs_msg(world, 0, 0))
    assert h.spin_until(lambda: len(terms) == 1)
    sub_pub.publish(C.subtask_msg(0, 0, P.SubtaskDecision(0, 2)))  # visit pig
    assert h.spin_until(lambda: len(actions) == 1)
    world.step(np.array([actions[0].action]))
    obs_pub.publish(_obs_msg(world, 0, 1))
    assert h.spin_until(lambda: len(terms) == 2) and (terms[1].step, terms[1].in_force) == (1, True)
    h.executor.remove_node(first)  # killed before its action of step 1

    successor = SubtaskControllerNode(context=ros_context, namespace=NS,
                                      parameter_overrides=_overrides(status_period=0.0))
    h2, obs_pub2, sub_pub2, terms2, actions2 = _subtask_rig(successor, make_node, harness)
    obs_pub2.publish(_obs_msg(world, 0, 1))  # the env's re-send
    sub_pub2.publish(C.subtask_msg(0, 1, P.SubtaskDecision(0, 2)))  # the meta controller's re-send
    h2.spin_for(0.5)
    assert terms2 == [] and actions2 == [], "the successor answered its predecessor's round"
    world.reset()
    obs_pub2.publish(_obs_msg(world, 1, 0))  # the env aborted episode 0: the next one is answered
    assert h2.spin_until(lambda: len(terms2) == 1) and (terms2[0].episode, terms2[0].in_force) == (1, False)
    sub_pub2.publish(C.subtask_msg(1, 0, P.SubtaskDecision(0, 2)))
    assert h2.spin_until(lambda: len(actions2) == 1) and actions2[0].episode == 1
    assert successor.reject.total() == 0


def test_subtask_controller_ignores_crafted_messages(ros_context, make_node, harness):
    from hcrl_ros.ros.subtask_controller_node import SubtaskControllerNode

    node = SubtaskControllerNode(context=ros_context, namespace=NS, parameter_overrides=_overrides(status_period=0.0))
    h, obs_pub, sub_pub, terms, actions = _subtask_rig(node, make_node, harness)
    world = BatchedWorld(1, WorldConfig(split="train"), 2)
    world.reset()
    obs_pub.publish(_obs_msg(world, 4, 0))
    assert h.spin_until(lambda: len(terms) == 1)
    assert (terms[0].episode, terms[0].step, terms[0].in_force, terms[0].terminated) == (4, 0, False, False)
    sub_pub.publish(C.subtask_msg(4, 0, P.SubtaskDecision(0, 0)))  # visit cow
    assert h.spin_until(lambda: len(actions) == 1)
    expected = int(subtask_expert(world.obs, np.array([0]), np.array([0]))[0][0])
    assert (actions[0].episode, actions[0].step, actions[0].action) == (4, 0, expected)
    assert actions[0].action_name
    # crafted: the same observation again, an older episode, a skipped step, a second subtask, a bad one
    obs_pub.publish(_obs_msg(world, 4, 0))
    obs_pub.publish(_obs_msg(world, 3, 9))
    obs_pub.publish(_obs_msg(world, 4, 5))
    sub_pub.publish(C.subtask_msg(4, 0, P.SubtaskDecision(0, 0)))
    sub_pub.publish(C.subtask_msg(4, 2, P.SubtaskDecision(0, 0)))  # a round after the next one
    assert h.spin_until(lambda: node.reject.total() == 5)
    # the duplicate observation (a re-send by the env) is answered again: termination and action; the
    # duplicate subtask: the action again; all with the same key, nothing new
    assert h.spin_until(lambda: len(terms) == 2 and len(actions) == 3)
    assert [(m.episode, m.step) for m in terms + actions] == [(4, 0)] * 5 and node.resent == 3
    assert {m.action for m in actions} == {expected}
    terms.clear()
    actions.clear()
    world.step(np.array([expected]))
    # the next round's subtask before its observation (a meta controller that does not wait for the
    # termination): a bad one refused, a good one kept and answered as soon as the observation comes
    bad = C.subtask_msg(4, 1, P.SubtaskDecision(0, 0))
    bad.verb = 7
    sub_pub.publish(bad)
    assert h.spin_until(lambda: node.reject.counts.get("subtask.invalid") == 1)
    sub_pub.publish(C.subtask_msg(4, 1, P.SubtaskDecision(0, 0)))
    assert h.spin_until(lambda: (4, 1) in node.core.early)
    obs_pub.publish(_obs_msg(world, 4, 1))
    assert h.spin_until(lambda: len(terms) == 1) and terms[0].verb_name == "visit" and terms[0].target_name == "cow"
    assert h.spin_until(lambda: len(actions) == 1) and (actions[0].episode, actions[0].step) == (4, 1)
    assert actions[0].action == int(subtask_expert(world.obs, np.array([0]), np.array([0]))[0][0])
    assert dict(node.reject.counts) == {"observation.duplicate": 1, "observation.stale": 1,
                                        "observation.out_of_order": 1, "subtask.duplicate": 1,
                                        "subtask.out_of_order": 1, "subtask.invalid": 1}
    assert len(terms) == 1 and len(actions) == 1


def _meta_rig(node, make_node, harness):
    """A meta controller node between a fake env and a fake subtask controller, matched, and a one-instruction
    world (Transform cow): (harness, observation / list / termination publishers, subtasks received, world)."""
    h = harness(node)
    env, sc = h.add(make_node("fake_env", namespace=NS)), h.add(make_node("fake_sc", namespace=NS))
    subtasks = []
    obs_pub = env.create_publisher(M.Observation, OBSERVATION_TOPIC, ROUND_QOS)
    list_pub = env.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC, LATCHED_QOS)
    term_pub = sc.create_publisher(M.Termination, TERMINATION_TOPIC, ROUND_QOS)
    sc.create_subscription(M.SubtaskArguments, SUBTASK_TOPIC, subtasks.append, ROUND_QOS)
    assert wait_until(lambda: obs_pub.get_subscription_count() and term_pub.get_subscription_count()
                      and list_pub.get_subscription_count() and node.subtask_pub.get_subscription_count(), 10)
    world = BatchedWorld(1, WorldConfig(instructions=(Instruction(2, 0),)), 2)
    world.reset()
    return h, obs_pub, list_pub, term_pub, subtasks, world


def test_meta_controller_buffers_late_instructions_and_early_terminations(ros_context, make_node, harness):
    from hcrl_ros.ros.meta_controller_node import MetaControllerNode

    # decide_early off: the scripted policy then waits for the termination, as a learned one does
    node = MetaControllerNode(context=ros_context, namespace=NS,
                              parameter_overrides=_overrides(status_period=0.0, decide_early=False))
    h, obs_pub, list_pub, term_pub, subtasks, world = _meta_rig(node, make_node, harness)
    good = C.instruction_list_msg([Instruction(2, 0)], 0, "train", 60, run_id=RUN)
    digest = C.instruction_list_from_msg(good).digest
    obs_pub.publish(_obs_msg(world, 0, 0, digest=digest))
    term_pub.publish(C.termination_msg(0, 0, None, None, 0.0, False))
    h.spin_for(0.3)
    assert subtasks == [] and node.status_line().endswith("ignored: none") and "instructions" in node.status_line()
    bad = C.instruction_list_msg([Instruction(2, 0)], 0, "train", 60, run_id=RUN)
    bad.objects = [40]
    list_pub.publish(bad)
    assert h.spin_until(lambda: node.reject.counts.get("instructions.invalid") == 1)
    list_pub.publish(good)
    assert h.spin_until(lambda: len(subtasks) == 1)  # the list came after the observation: buffered
    s = subtasks[0]
    assert (s.episode, s.step, s.verb_name, s.target_name, s.instruction_text, s.pointer) == (
        0, 0, "transform", "cow", "Transform cow", 0)
    term_pub.publish(C.termination_msg(0, 1, 2, 0, 0.0, False))  # before its observation: buffered
    term_pub.publish(C.termination_msg(0, 0, None, None, 0.0, False))  # the old one again: duplicate, answer re-sent
    term_pub.publish(C.termination_msg(0, 9, 2, 0, 0.0, False))  # far ahead: out of order
    h.spin_for(0.2)
    assert h.spin_until(lambda: len(subtasks) == 2) and (subtasks[1].episode, subtasks[1].step) == (0, 0)
    obs_pub.publish(_obs_msg(world, 0, 1, digest=digest))  # its early termination was kept: answered at once
    assert h.spin_until(lambda: len(subtasks) == 3) and (subtasks[2].episode, subtasks[2].step) == (0, 1)
    obs_pub.publish(_obs_msg(world, 0, 0, digest=digest))  # stale
    bad_term = C.termination_msg(0, 2, 2, 0, 0.0, False)
    bad_term.verb = 7
    term_pub.publish(bad_term)
    assert h.spin_until(lambda: node.reject.total() == 5)
    assert dict(node.reject.counts) == {"instructions.invalid": 1, "termination.duplicate": 1,
                                        "termination.out_of_order": 1, "observation.stale": 1,
                                        "termination.invalid": 1}
    assert len(subtasks) == 3 and node.resent == 1


def test_meta_controller_that_ignores_the_termination_answers_without_it(ros_context, make_node, harness):
    """decide_early (the default) with the scripted policy: the subtask goes out on the observation and the
    list alone; the termination, when it comes, is taken (not counted as ignored), a second copy is a
    duplicate and gets the answer again."""
    from hcrl_ros.ros.meta_controller_node import MetaControllerNode

    node = MetaControllerNode(context=ros_context, namespace=NS, parameter_overrides=_overrides(status_period=0.0))
    h, obs_pub, list_pub, term_pub, subtasks, world = _meta_rig(node, make_node, harness)
    lst = C.instruction_list_msg([Instruction(2, 0)], 0, "train", 60, run_id=RUN)
    list_pub.publish(lst)
    obs_pub.publish(_obs_msg(world, 0, 0, digest=C.instruction_list_from_msg(lst).digest))
    assert h.spin_until(lambda: len(subtasks) == 1) and (subtasks[0].episode, subtasks[0].step) == (0, 0)
    assert subtasks[0].verb_name == "transform" and subtasks[0].target_name == "cow"
    term_pub.publish(C.termination_msg(0, 0, None, None, 0.0, False))
    assert h.spin_until(lambda: node.hop["termination"].n == 1)
    assert node.reject.total() == 0 and len(subtasks) == 1
    term_pub.publish(C.termination_msg(0, 0, None, None, 0.0, False))
    assert h.spin_until(lambda: len(subtasks) == 2) and node.reject.counts == {"termination.duplicate": 1}


def test_meta_controller_uses_only_the_list_its_observations_name(ros_context, make_node, harness):
    """Spoofed lists on `instructions` (same run id but another list, another run id, mismatched texts, a
    flood) are rejected; the env's list wins whatever the order of arrival; a new env run is followed."""
    from hcrl_ros.ros.meta_controller_node import KEEP_LISTS, MetaControllerNode

    node = MetaControllerNode(context=ros_context, namespace=NS, parameter_overrides=_overrides(status_period=0.0))
    h = harness(node)
    env, sc = h.add(make_node("fake_env", namespace=NS)), h.add(make_node("fake_sc", namespace=NS))
    spoofer = h.add(make_node("spoofer", namespace=NS))
    subtasks = []
    obs_pub = env.create_publisher(M.Observation, OBSERVATION_TOPIC, ROUND_QOS)
    list_pub = env.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC, LATCHED_QOS)
    spoof_pub = spoofer.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC, LATCHED_QOS)
    term_pub = sc.create_publisher(M.Termination, TERMINATION_TOPIC, ROUND_QOS)
    sc.create_subscription(M.SubtaskArguments, SUBTASK_TOPIC, subtasks.append, ROUND_QOS)
    assert wait_until(lambda: obs_pub.get_subscription_count() and term_pub.get_subscription_count()
                      and list_pub.get_subscription_count() and spoof_pub.get_subscription_count()
                      and node.subtask_pub.get_subscription_count(), 10)
    world = BatchedWorld(1, WorldConfig(instructions=(Instruction(2, 0),)), 2)
    world.reset()
    other_run = "fedcba9876543210"

    def lst(instruction, episode, run_id=RUN):
        return C.instruction_list_msg([instruction], episode, "train", 60, run_id=run_id)

    def heard():  # every list the node takes is held, bound or counted
        bound = sum(e.list is not None for e in node.core.followed.by_number.values())
        return len(node.core.candidates) + node.reject.total() + bound

    def send(pub, msg):  # one at a time: a keep_last(1) writer replaces what it has not delivered
        n = heard()
        pub.publish(msg)
        assert h.spin_until(lambda: heard() > n), f"list for episode {msg.episode} not heard"

    def round_(episode, step, digest, run_id=RUN):
        n = len(subtasks)
        obs_pub.publish(_obs_msg(world, episode, step, digest=digest, run_id=run_id))
        term_pub.publish(C.termination_msg(episode, step, None if step == 0 else 2, None if step == 0 else 0,
                                           0.0, False))
        assert h.spin_until(lambda: len(subtasks) > n), f"no answer to episode {episode} step {step}"
        return subtasks[-1]

    transform_cow, visit_pig, pick_up_milk = Instruction(2, 0), Instruction(0, 2), Instruction(1, 7)
    digest = {e: C.instruction_list_from_msg(lst(transform_cow, e)).digest for e in range(2)}
    # episode 0: spoofed lists (a list for a future episode, and another run's) come before the env's
    send(spoof_pub, lst(visit_pig, 0))
    send(spoof_pub, lst(visit_pig, 0, other_run))
    send(spoof_pub, lst(pick_up_milk, 1))
    send(list_pub, lst(transform_cow, 0))
    assert round_(0, 0, digest[0]).instruction_text == "Transform cow"
    assert node.reject.counts["instructions.mismatched"] == 2  # ruled out by the observation
    send(spoof_pub, lst(visit_pig, 0))  # for the current episode, after the env's: mismatched at once
    bad = lst(visit_pig, 1)
    bad.texts = ["Transform cow"]
    send(spoof_pub, bad)
    assert node.reject.counts["instructions.invalid"] == 1
    assert round_(0, 1, digest[0]).instruction_text == "Transform cow"
    # episode 1: its observation comes first, the env's list after the spoofer's
    obs_pub.publish(_obs_msg(world, 1, 0, digest=digest[1]))
    term_pub.publish(C.termination_msg(1, 0, None, None, 0.0, False))
    h.spin_for(0.2)
    assert len(subtasks) == 2 and "waiting for instructions" in node.status_line()
    send(spoof_pub, lst(visit_pig, 1))
    n = len(subtasks)
    list_pub.publish(lst(transform_cow, 1))
    assert h.spin_until(lambda: len(subtasks) > n) and subtasks[-1].instruction_text == "Transform cow"
    assert node.reject.counts["instructions.mismatched"] == 5  # + the episode-1 list held since episode 0
    # a flood of another run's lists for the next episode does not push out the env's, heard before it
    send(list_pub, lst(transform_cow, 2))
    for i in range(KEEP_LISTS + 4):
        send(spoof_pub, lst(Instruction(i % 5, i), 2, other_run))
    assert len(node.core.candidates) == KEEP_LISTS and node.reject.counts["instructions.out_of_order"] == 5
    assert round_(2, 0, digest[0]).instruction_text == "Transform cow"  # (the digest has no episode in it)
    # a new env run (an env restarted): followed from its first observation, with its own list
    new_run = "00112233aabbccdd"
    send(list_pub, lst(visit_pig, 0, new_run))
    d = round_(0, 0, C.instruction_list_from_msg(lst(visit_pig, 0, new_run)).digest, run_id=new_run)
    assert d.instruction_text == "Visit pig" and node.core.followed.run_changes == 1
    assert node.core.followed.run_id == new_run
    stats = node.stats()
    assert stats["ignored"]["instructions.mismatched"] >= 5 and stats["run_changes"] == 1
