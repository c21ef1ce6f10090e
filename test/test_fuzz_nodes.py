"""Fuzzed inputs for every node: the env, meta controller, subtask controller and recorder run
as processes (scripted policies) while a node of this process publishes, after every real observation it hears,
a batch of bad messages drawn by hypothesis on every input topic: out-of-range ids and enums, wrong array sizes,
NaN / inf probabilities, huge strings, malformed and spoofed run ids and digests, stale, replayed (duplicated)
and far-future steps. Checked: no node crashes (alive, no traceback in its log); every bad message is counted
as ignored by each node that subscribes its topic (`final stats`); the episodes are those of the same seed
without the fuzzer (the in-process experts, as test_ros_faithful shows the nodes reproduce); the recorder wrote
every fuzzed message (marked by its frame_id) and every observation of the env.

Not fuzzed, because no check can tell them from the env's own (anyone may publish on these topics; docs/design.md
§2): a well-formed observation of the next step, of step 0 of a later episode, or of another valid run id.
"""
from __future__ import annotations

import copy
import json
import math
import re
import time
from collections import Counter
from functools import partial

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

import hcrl_msgs.msg as M
from hcrl_ros.bags import iter_messages
from hcrl_ros.ros.bench_nodes import reference_episodes
from hcrl_ros.ros.qos import spin_until as qos_spin_until
from hcrl_ros.ros.qos import (
    ACTION_TOPIC, EPISODE_SUMMARY_TOPIC, INSTRUCTIONS_TOPIC, OBSERVATION_TOPIC,
    SUBTASK_TOPIC, SUMMARY_QOS, TERMINATION_TOPIC,
)
from hcrl_ros.world.objects import NUM_ACTIONS, NUM_OBJECTS
from hcrl_ros.world.tasks import MAX_LIST_LENGTH, NUM_KINDS

NS = "/hcrl_fuzz"
FUZZ = "fuzz"       # header.frame_id of every fuzzed message (the real ones have "hcrl_grid" or "")
FAR = 1_000_000     # a step or episode offset no real round reaches while the test runs
ROUND_TOPICS = {OBSERVATION_TOPIC: M.Observation, TERMINATION_TOPIC: M.Termination, SUBTASK_TOPIC: M.SubtaskArguments,
                ACTION_TOPIC: M.Action}
# which node subscribes which fuzzed topic
INPUTS = {"env": (ACTION_TOPIC,), "meta_controller": (OBSERVATION_TOPIC, INSTRUCTIONS_TOPIC, TERMINATION_TOPIC),
          "subtask_controller": (OBSERVATION_TOPIC, SUBTASK_TOPIC)}
# The fuzzer's publishers and readers: deep enough that nothing is replaced before a reader that falls behind
# has it (with the round topics' depth of 100, a reader sometimes lost 2-4 fuzzed observations, 20 kB each,
# for good: gone from the publisher's history before it was acknowledged). keep_last, not keep_all: with keep_all
# readers here the env counted ~120 more duplicate actions than were published or re-sent (probably
# publish_with_retry's second copies, after a publish this slow reader had blocked)
FUZZ_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
                      history=HistoryPolicy.KEEP_LAST, depth=10_000)
FUZZ_LIST_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                           history=HistoryPolicy.KEEP_LAST, depth=10_000)  # latched, as the env's lists

# ---------------------------------------------------------------- what to send (hypothesis strategies)
BAD_FLOATS = st.sampled_from([math.nan, math.inf, -math.inf, -0.5, 1.5, 1e30])
HUGE = 20_000  # bytes: ~1000 times a field's size
HUGE_TEXT = st.integers(1, HUGE).map(lambda n: "x" * n)
BAD_HEX = st.one_of(st.text(max_size=40).filter(lambda s: not re.fullmatch(r"[0-9a-f]{16}", s)), HUGE_TEXT,
                    st.just("0123456789ABCDEF"))
BAD_NAME = st.one_of(st.text(min_size=1, max_size=30), HUGE_TEXT)
KEY_MUTATIONS = st.one_of(
    st.tuples(st.just("stale"), st.integers(1, 50)),     # that many steps back (or an earlier episode)
    st.tuples(st.just("future_step"), st.integers(0, 1000)),
    st.tuples(st.just("future_episode"), st.integers(0, 1000)),
    st.tuples(st.just("replay"), st.just(0)),            # a copy of the last real message: a duplicate
)


def _field(name, values):
    return st.tuples(st.just(name), values)


ACTION_FIELDS = st.one_of(
    _field("action", st.integers(NUM_ACTIONS, 255)),
    _field("probability", BAD_FLOATS),
    _field("probabilities", st.one_of(
        st.lists(st.floats(0, 1), max_size=40).filter(lambda p: len(p) not in (0, NUM_ACTIONS)),
        st.lists(BAD_FLOATS, min_size=NUM_ACTIONS, max_size=NUM_ACTIONS))),
    _field("action_name", BAD_NAME),
)
SUBTASK_FIELDS = st.one_of(
    _field("verb", st.integers(3, 255)), _field("target", st.integers(NUM_OBJECTS, 255)),
    _field("verb_name", BAD_NAME), _field("target_name", BAD_NAME), _field("update_probability", BAD_FLOATS),
    _field("shift", st.integers(-128, 127).filter(lambda s: abs(s) > 1)),
    _field("pointer_distribution", st.lists(BAD_FLOATS, min_size=1, max_size=2 * MAX_LIST_LENGTH)),
)
TERMINATION_FIELDS = st.one_of(
    _field("verb", st.integers(3, 255)), _field("target", st.integers(NUM_OBJECTS, 255)),
    _field("probability", BAD_FLOATS), _field("verb_name", BAD_NAME), _field("target_name", BAD_NAME),
)
OBSERVATION_FIELDS = st.one_of(
    _field("shape", st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255))
           .filter(lambda s: s != (18, 10, 10))),
    _field("grid_size", st.integers(0, HUGE).filter(lambda n: n != 1800)),
    _field("grid_value", st.tuples(st.integers(0, 1799), st.integers(2, 255))),
    _field("agents", st.sampled_from([0, 2])),
    _field("run_id", BAD_HEX), _field("instructions_digest", BAD_HEX),
    _field("spoofed_digest", st.text("0123456789abcdef", min_size=16, max_size=16)),
    _field("map_size", st.integers(11, 255)), _field("agent_row", st.integers(0, 255)),
    _field("num_instructions", st.sampled_from([0, MAX_LIST_LENGTH + 1, 255])),
    _field("current_instruction", st.integers(MAX_LIST_LENGTH + 1, 255)),
    _field("reward", BAD_FLOATS.filter(lambda x: not math.isfinite(x))),
)
INSTRUCTION_FIELDS = st.one_of(
    _field("kinds", st.binary(max_size=40)), _field("objects", st.binary(max_size=40)),
    _field("kind", st.integers(NUM_KINDS, 255)), _field("object", st.integers(NUM_OBJECTS, 255)),
    _field("texts", st.lists(st.one_of(st.text(max_size=30), HUGE_TEXT), max_size=12)),
    _field("max_steps", st.just(0)), _field("run_id", BAD_HEX),
    _field("spoofed_run_id", st.text("0123456789abcdef", min_size=16, max_size=16)),
    _field("episode", st.integers(-3, 3)),  # the env's run id, another list, an episode near the current one
)
# A bad field goes on a message keyed `lead` steps after the last observation the fuzzer heard: the nodes are
# often a round or two ahead of it, and a bad message is worth most when its key is the one they wait for.
ANSWER_LEAD, OBSERVATION_LEAD = st.integers(0, 2), st.integers(1, 3)
SPEC = st.one_of(
    *(st.tuples(st.just(topic), KEY_MUTATIONS, st.just(0)) for topic in ROUND_TOPICS),
    st.tuples(st.just(ACTION_TOPIC), ACTION_FIELDS, ANSWER_LEAD),
    st.tuples(st.just(SUBTASK_TOPIC), SUBTASK_FIELDS, ANSWER_LEAD),
    st.tuples(st.just(TERMINATION_TOPIC), TERMINATION_FIELDS, ANSWER_LEAD),
    st.tuples(st.just(OBSERVATION_TOPIC), OBSERVATION_FIELDS, OBSERVATION_LEAD),
    st.tuples(st.just(INSTRUCTIONS_TOPIC), INSTRUCTION_FIELDS, st.just(0)),
)


def draw_plan(batches: int) -> list[list[tuple]]:
    """`batches` lists of 1..6 specs (topic, (mutation, value), lead), drawn once by hypothesis (derandomized: the
    same plan every run)."""
    plan = []

    @settings(max_examples=batches, deadline=None, derandomize=True, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(st.lists(SPEC, min_size=1, max_size=6))
    def collect(batch):
        plan.append(batch)

    collect()
    return plan


# ---------------------------------------------------------------- building a message from a spec
def _rekey(msg, mutation: str, offset: int):
    """A copy of real round message `msg` with a key no node may act on."""
    msg = copy.deepcopy(msg)
    e, s = msg.episode, msg.step
    if mutation == "stale":
        msg.episode, msg.step = (e, s - offset) if s >= offset else (max(0, e - 1), s)
    elif mutation == "future_step":
        msg.step = s + FAR + offset
    elif mutation == "future_episode":  # an observation of a later episode's step 0 would start it; an answer's
        msg.episode, msg.step = e + FAR + offset, 1 + offset if isinstance(msg, M.Observation) else 0
    return msg


def _bad_round_message(topic: str, msg, field: str, value):
    """A copy of real message `msg` with one field made bad."""
    msg = copy.deepcopy(msg)
    if topic == OBSERVATION_TOPIC:
        grid = bytearray(msg.grid)
        if field == "shape":
            msg.channels, msg.height, msg.width = value
        elif field == "grid_size":
            grid = bytearray(b"\x00" * value)
        elif field == "grid_value":
            grid[value[0]] = value[1]
        elif field == "agents":
            agent = grid.index(1)
            grid[agent] = 0
            if value == 2:
                grid[agent] = grid[(agent + 1) % 100] = 1
        elif field == "spoofed_digest":
            msg.instructions_digest = value if value != msg.instructions_digest else "f" * 16
        elif field == "agent_row":
            msg.agent_row = value if value != msg.agent_row else (value + 1) % 256
        else:
            setattr(msg, field, value)
        msg.grid = bytes(grid)
    else:
        if topic == TERMINATION_TOPIC and field in ("verb", "target"):
            msg.in_force = True
        setattr(msg, field, value)
    return msg


def _bad_list(real, field: str, value, run_id: str):
    msg = copy.deepcopy(real)
    if field in ("kinds", "objects"):
        setattr(msg, field, value if value != bytes(getattr(msg, field)) else value + b"\x00")
    elif field in ("kind", "object"):
        data = bytearray(getattr(msg, field + "s"))
        data[0] = value
        setattr(msg, field + "s", bytes(data))
    elif field == "texts":
        msg.texts = value if value != list(msg.texts) else value + ["Visit cow"]
    elif field == "spoofed_run_id":
        msg.run_id = value if value != run_id else "f" * 16
    elif field == "episode":  # the env's run, another (valid) list: mismatched, stale or waiting as a candidate
        msg.episode = max(0, msg.episode + value)
        msg.texts, msg.kinds, msg.objects = ["Visit cow"], bytes([0]), bytes([0])
        if list(real.texts) == ["Visit cow"]:
            msg.texts, msg.objects = ["Visit pig"], bytes([2])
    else:
        setattr(msg, field, value)
    return msg


class Fuzzer:
    """A node of this process: hears every topic; after every real observation, publishes the plan's next batch."""

    def __init__(self, node, plan):
        self.node, self.plan, self.next_batch = node, list(plan), 0
        self.sent: Counter = Counter()           # per topic, fuzzed
        self.mutations: Counter = Counter()      # per (topic, mutation)
        self.last: dict = {}                     # topic -> the last real message
        self.summaries = []
        self._ready = False
        self.pubs = {t: node.create_publisher(k, t, FUZZ_QOS) for t, k in ROUND_TOPICS.items()}
        self.pubs[INSTRUCTIONS_TOPIC] = node.create_publisher(M.InstructionList, INSTRUCTIONS_TOPIC, FUZZ_LIST_QOS)
        for topic, kind in ROUND_TOPICS.items():
            node.create_subscription(kind, topic, partial(self._on_message, topic), FUZZ_QOS)
        node.create_subscription(M.InstructionList, INSTRUCTIONS_TOPIC, partial(self._on_message, INSTRUCTIONS_TOPIC),
                                 FUZZ_LIST_QOS)
        node.create_subscription(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, self.summaries.append, SUMMARY_QOS)

    def _on_message(self, topic, msg):
        if msg.header.frame_id == FUZZ:
            return
        self.last[topic] = msg
        if topic == OBSERVATION_TOPIC and self.next_batch < len(self.plan) and self._matched():
            batch, self.next_batch = self.plan[self.next_batch], self.next_batch + 1
            for topic_, spec, lead in batch:
                self._send(topic_, *spec, lead)

    def _matched(self) -> bool:
        """Every reader of each fuzzed topic (the recorder among them) has matched our writer: a message sent
        before a reader matched would be missing from its counts and from the bag (seen under load)."""
        if self._ready:
            return True
        for topic, pub in self.pubs.items():
            readers = self.node.get_subscriptions_info_by_topic(_topic(topic))
            if not any(r.node_name == "recorder" for r in readers) or pub.get_subscription_count() < len(readers):
                return False
        self._ready = True
        return True

    def _send(self, topic, mutation, value, lead):
        real = self.last.get(topic)
        if real is None:
            return  # nothing of that topic heard yet to start from
        if topic == INSTRUCTIONS_TOPIC:
            msg = _bad_list(real, mutation, value, self.last[OBSERVATION_TOPIC].run_id)
        elif mutation in ("stale", "future_step", "future_episode", "replay"):
            msg = _rekey(real, mutation, value)
            if mutation == "stale" and (msg.episode, msg.step) == (real.episode, real.step):
                return  # episode 0, near its start: no earlier key to send
        else:
            obs = self.last[OBSERVATION_TOPIC]
            msg = _bad_round_message(topic, real, mutation, value)
            msg.episode, msg.step = obs.episode, obs.step + lead
        msg.header.frame_id = FUZZ  # a replay too: the nodes classify it by its key, the bag's reader by this
        self.pubs[topic].publish(msg)
        self.sent[topic] += 1
        self.mutations[f"{topic}.{mutation}"] += 1


def _node(process, module, **params):
    args = ["--ros-args", "-r", f"__ns:={NS}", "-p", "status_period:=0.0"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    return process.python("-m", f"hcrl_ros.ros.{module}", *args, name=module)


def _topic(name: str) -> str:
    return f"{NS}/{name}"


def _final_stats(proc) -> dict:
    return json.loads(re.search(r"final stats (\{.*\})", proc.output()).group(1))


def run_fuzzed(process, ros_context, make_node, tmp_path, *, episodes: int, batches: int, seed: int = 4) -> dict:
    plan = draw_plan(batches)
    # observers=2: the fuzzer and the recorder, passive subscribers of every round topic
    nodes = {"recorder": process.python("-m", "hcrl_ros.ros.recorder_node", "--ros-args", "-r", f"__ns:={NS}",
                                        "-p", f"bag_path:={tmp_path / 'bag'}", name="recorder"),
             "meta_controller": _node(process, "meta_controller_node", observers=2),
             "subtask_controller": _node(process, "subtask_controller_node", observers=2)}
    log = tmp_path / "trajectories.jsonl"
    nodes["env"] = _node(process, "env_node", seed=seed, episodes=episodes, observers=2, image_rate=0.0,
                         trajectory_log=log)
    fuzzer = Fuzzer(make_node("fuzzer", namespace=NS), plan)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(fuzzer.node)
    t0 = time.monotonic()
    assert qos_spin_until(executor, lambda: len(fuzzer.summaries) >= episodes, 150), \
        f"{len(fuzzer.summaries)} episodes ran:\n{nodes['env'].output()[-3000:]}"
    # every fuzzed message is in its readers' histories, and then taken, before the nodes are stopped
    assert all(pub.wait_for_all_acked(Duration(seconds=30)) for pub in fuzzer.pubs.values())
    qos_spin_until(executor, lambda: False, 2.0)
    executor.shutdown()
    seconds = time.monotonic() - t0

    for name in ("env", "meta_controller", "subtask_controller", "recorder"):  # the recorder last: it drains
        proc = nodes[name]
        assert proc.running(), f"{name} died:\n{proc.output()[-3000:]}"
        assert proc.stop(30) == 0, f"{name}:\n{proc.output()[-3000:]}"
        assert "Traceback" not in proc.output(), f"{name}:\n{proc.output()[-3000:]}"
    stats = {name: _final_stats(nodes[name]) for name in INPUTS}

    # the episodes are those of the same seed without the fuzzer
    got = [json.loads(line) for line in log.read_text().splitlines()]
    expected = reference_episodes(episodes, seed=seed)
    assert [(e["actions"], e["steps"], e["success"], e["aborted"]) for e in got] == \
        [(e["actions"], e["steps"], e["success"], False) for e in expected]
    assert stats["env"]["episodes"] == episodes and stats["env"]["aborted"] == 0

    # every fuzzed message is counted as ignored by each node that subscribes its topic; beyond those, only
    # the copies the nodes sent again themselves (answers to a replayed observation) are counted
    resent = sum(s["resent"] for s in stats.values())
    for name, topics in INPUTS.items():
        for topic in topics:
            ignored = sum(v for k, v in stats[name]["ignored"].items() if k.split(".")[0] == topic)
            if topic == INSTRUCTIONS_TOPIC:
                ignored += stats[name]["lists_waiting"]  # candidates for an episode yet to come: never used
            assert fuzzer.sent[topic] <= ignored <= fuzzer.sent[topic] + resent, (name, topic, stats[name])

    # the recorder wrote every fuzzed message, and every observation the env published
    recorded = Counter((m.topic.rsplit("/", 1)[-1], m.message.header.frame_id == FUZZ)
                       for m in iter_messages(tmp_path / "bag", list(map(_topic, (*ROUND_TOPICS, INSTRUCTIONS_TOPIC)))))
    assert {t: recorded[t, True] for t in fuzzer.sent} == fuzzer.sent
    env = stats["env"]
    assert recorded[OBSERVATION_TOPIC, False] >= env["rounds"] + env["episodes"] + env["resent"]
    return {"seconds": round(seconds, 1), "rounds": stats["env"]["rounds"], "batches": fuzzer.next_batch,
            "sent": dict(fuzzer.sent), "mutations": dict(sorted(fuzzer.mutations.items())),
            "ignored": {name: s["ignored"] for name, s in stats.items()}, "resent": resent}


def test_fuzzed_inputs_change_no_episode(process, ros_context, make_node, tmp_path):
    figures = run_fuzzed(process, ros_context, make_node, tmp_path, episodes=3, batches=80)
    print(json.dumps(figures))
    assert sum(figures["sent"].values()) >= 100


@pytest.mark.slow
def test_fuzzed_inputs_change_no_episode_long(process, ros_context, make_node, tmp_path):
    figures = run_fuzzed(process, ros_context, make_node, tmp_path, episodes=20, batches=800, seed=9)
    print(json.dumps(figures))
    assert sum(figures["sent"].values()) >= 1000
