"""Replay: republishes a bag with the recorded QoS (latched topics stay transient_local), in order, in another
namespace, fast (acknowledged windows) or at the recorded timing scaled by --rate; `hcrl replay` into the
recorder gives the same messages back; --loop until Ctrl-C, and the recorded time on /clock."""
from __future__ import annotations

import re
import threading
import time
import uuid

import hcrl_msgs.msg as M
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from hcrl_ros import bags as B
from hcrl_ros.ros.qos import TOPICS, wait_until
from hcrl_ros.ros.replay import adapted_qos, remap_topic

from test_bag import synthetic_episodes, write_bag


def _namespace(prefix: str) -> str:
    return f"/{prefix}_{uuid.uuid4().hex[:6]}"


def _subscribe_all(node, sink: dict):
    """Subscribe to every hcrl topic as a recorder would: the topic's reliability and durability, a deep
    history. (A keep_last(1) reader -- e.g. of the latched instruction list -- keeps only the latest of
    messages that arrive faster than its callback takes them; that is latching, and --fast cannot help it.)"""
    for name, (type_name, profile) in TOPICS.items():
        cls = getattr(M, type_name.rsplit("/", 1)[-1])
        topic = node.resolve_topic_name(name)
        qos = QoSProfile(depth=1000, reliability=profile.reliability, durability=profile.durability)
        node.create_subscription(cls, name, lambda msg, topic=topic: sink.setdefault(topic, []).append(msg), qos)


def _spin_until(executor, done, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not done():
        executor.spin_once(timeout_sec=0.02)


def _expected(messages, ns):
    """{topic in ns: [message as it comes off the wire]} (float32 fields rounded, as received)."""
    out = {}
    for m in messages:
        out.setdefault(remap_topic(m.topic, "/hcrl", ns), []).append(deserialize_message(m.data, type(m.msg)))
    return out


def test_adapted_qos_follows_rosbag2_playback():
    from hcrl_ros.ros.qos import LATCHED_QOS, ROUND_QOS

    offered = dict(B.qos_to_dict(LATCHED_QOS), history="unknown", depth=0)  # as discovery reports it
    q = adapted_qos([offered, offered], default_depth=1)
    assert (q.durability, q.reliability, q.depth) == (DurabilityPolicy.TRANSIENT_LOCAL, ReliabilityPolicy.RELIABLE, 1)
    mixed = adapted_qos([offered, B.qos_to_dict(ROUND_QOS)], default_depth=10)  # not all the same: default
    assert (mixed.durability, mixed.depth) == (DurabilityPolicy.VOLATILE, 10)
    assert remap_topic("/hcrl/observation", "/hcrl", "/x/y") == "/x/y/observation"
    assert remap_topic("/other/observation", "/hcrl", "/x") == "/other/observation"
    assert remap_topic("/hcrl/observation", "/hcrl", None) == "/hcrl/observation"


def test_fast_replay_in_process_with_recorded_qos_namespace_and_topic_filter(ros_context, make_node, tmp_path):
    from hcrl_ros.ros.replay import replay

    messages = synthetic_episodes(episodes=3, steps=6)
    bag = write_bag(tmp_path / "bag", messages, namespace="/hcrl")
    ns = _namespace("rp_fast")
    first, second = {}, {}
    sub_a = make_node("sub_a", namespace=ns)
    _subscribe_all(sub_a, first)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(sub_a)
    result = {}
    worker = threading.Thread(target=lambda: result.update(replay(
        str(bag), fast=True, namespace=ns, wait_subscribers=2, wait_timeout=30, window=10, context=ros_context,
        log=lambda _t: None)))
    worker.start()
    try:
        # replay waits for 2 subscriptions per topic: meanwhile its publishers offer the recorded QoS
        probe = make_node("probe", namespace=ns)
        assert wait_until(lambda: all(probe.get_publishers_info_by_topic(f"{ns}/{n}") for n in TOPICS), 20)
        for name, (_, profile) in TOPICS.items():
            (info,) = probe.get_publishers_info_by_topic(f"{ns}/{name}")
            assert info.qos_profile.durability == profile.durability, name
            assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
        sub_b = make_node("sub_b", namespace=ns)
        _subscribe_all(sub_b, second)
        executor.add_node(sub_b)
        _spin_until(executor, lambda: not worker.is_alive() and
                    min(sum(map(len, sink.values())) for sink in (first, second)) >= len(messages))
    finally:
        worker.join(30)
    expected = _expected(messages, ns)
    assert result["messages"] == len(messages) and not result["publish_failures"] and not result["unmatched"]
    assert second == expected  # every message, per topic in order, nothing lost
    assert first == expected

    # only some topics
    only = {}
    sub_c = make_node("sub_c", namespace=ns + "_obs")
    _subscribe_all(sub_c, only)
    executor.add_node(sub_c)
    result = {}
    worker = threading.Thread(target=lambda: result.update(replay(
        str(bag), fast=True, namespace=ns + "_obs", topics=["observation", "/hcrl/action"], wait_timeout=20,
        context=ros_context, log=lambda _t: None)))
    worker.start()
    _spin_until(executor, lambda: not worker.is_alive() and sum(map(len, only.values())) >= result["messages"])
    worker.join(30)
    assert set(result["published"]) == {f"{ns}_obs/observation", f"{ns}_obs/action"}
    assert set(only) == set(result["published"]) and len(only[f"{ns}_obs/observation"]) == 21


def test_hcrl_replay_keeps_the_timing_scaled_by_rate_into_the_recorder(process, tmp_path):
    messages = synthetic_episodes(episodes=2, steps=5, dt=100_000_000)  # 100 ms apart
    span = (messages[-1].log_time - messages[0].log_time) / 1e9  # 4.5 s
    bag = write_bag(tmp_path / "bag", messages, namespace="/hcrl")
    ns = _namespace("rp_rate")
    out = tmp_path / "recorded"
    rec = process.python("-m", "hcrl_ros.ros.recorder_node", "--ros-args", "-r", f"__ns:={ns}",
                         "-p", f"bag_path:={out}", name="recorder")
    rec.wait_for_output("recorder: recording to", timeout=30)
    rep = process.python("-m", "hcrl_ros.cli", "replay", str(bag), "--rate", "2", "--namespace", ns,
                         "--wait-subscribers", "1", name="replay")
    assert rep.wait(60) == 0, rep.output()
    match = re.search(r"replayed (\d+) messages in ([0-9.]+) s", rep.output())
    assert match and int(match.group(1)) == len(messages), rep.output()
    assert span / 2 - 0.05 <= float(match.group(2)) <= span / 2 + 1.0, (match.group(2), span)
    # a sync point only (the recorder rewrites its metadata every metadata_period, later on a loaded machine):
    # what it holds is checked on the closed bag below
    wait_until(lambda: (B.read_metadata(out) or {}).get("message_count") == len(messages), 20)
    rec.interrupt()
    assert rec.wait(20) == 0, rec.output()

    got = list(B.BagReader(out))
    assert len(got) == len(messages)
    recorded_span = (got[-1].log_time - got[0].log_time) / 1e9
    # The recorder stamps on receipt. Its reader can match the replay's writers after the first samples went
    # out; those then arrive together when it does (0.16 s of them under CI load), which shortens the span.
    assert span / 2 - 0.3 <= recorded_span <= span / 2 + 0.5, (recorded_span, span)
    # each message's delay from the first, halved, within a few tens of ms
    recorded, original = {}, {}
    for g in got:
        recorded.setdefault(g.topic, []).append(g.log_time - got[0].log_time)
    for m in messages:
        original.setdefault(remap_topic(m.topic, "/hcrl", ns), []).append((m.log_time - messages[0].log_time) / 2)
    # (the recorder's receive times: on a loaded machine one late delivery took 0.27 s, so the bound is on nine
    # messages in ten; a replay at rate 1 would be off by more than 0.25 s on the later half of them)
    late = sorted(abs(r - o) / 1e9 for t in original for r, o in zip(recorded[t], original[t]))
    assert late[int(0.9 * (len(late) - 1))] < 0.25 and late[-1] < 1.0, late[-5:]
    # same messages back, per topic in order, in the new namespace
    by_topic = {}
    for g in got:
        by_topic.setdefault(g.topic, []).append(deserialize_message(g.data, getattr(M, g.type.rsplit("/", 1)[-1])))
    assert by_topic == _expected(messages, ns)


def test_hcrl_replay_loops_until_ctrl_c_and_publishes_the_recorded_time_on_clock(process, ros_context, make_node,
                                                                                 tmp_path):
    """--loop plays the bag again from its start until SIGINT (then exits 0, as that is how it ends); --clock
    HZ publishes, as `ros2 bag play --clock HZ`, rosgraph_msgs/Clock on /clock (best effort, volatile) at HZ,
    reading the recorded time of the playback: each message goes out when the clock reads its log time, the
    clock advances at --rate x the wall time and jumps back at each pass, and a use_sim_time node follows it.
    (/clock is one topic for the whole ROS domain: the session's own, conftest.py.)"""
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    from hcrl_ros.ros.qos import CLOCK_QOS

    messages = synthetic_episodes(episodes=2, steps=5, dt=40_000_000)  # 1.8 s recorded, 0.9 s a pass at rate 2
    log_time = {(m.msg.episode, m.msg.step): m.log_time for m in messages if m.topic.endswith("/observation")}
    first, last = min(log_time.values()), max(log_time.values())
    bag = write_bag(tmp_path / "bag", messages, namespace="/hcrl")
    ns = _namespace("rp_loop")
    node = make_node("loop_listener", namespace=ns)
    ticks, observations = [], []  # (wall s, recorded ns); (wall s, log time of the observation, latest tick)
    node.create_subscription(Clock, "/clock", lambda m: ticks.append(
        (time.monotonic(), m.clock.sec * 10**9 + m.clock.nanosec)), CLOCK_QOS)
    node.create_subscription(M.Observation, "observation", lambda m: observations.append(
        (time.monotonic(), log_time[(m.episode, m.step)], ticks[-1][1] if ticks else None)),
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    sim = make_node("sim_time_listener", parameter_overrides=[Parameter("use_sim_time", value=True)])
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    executor.add_node(sim)
    rep = process.python("-m", "hcrl_ros.cli", "replay", str(bag), "--loop", "--clock", "20", "--rate", "2",
                         "--topics", "observation", "--namespace", ns, "--wait-timeout", "30", name="replay")
    per_pass = len(log_time)
    _spin_until(executor, lambda: len(observations) >= 3 * per_pass + 2, timeout=60)
    assert len(observations) >= 3 * per_pass + 2, (len(observations), rep.output()[-2000:])
    (info,) = node.get_publishers_info_by_topic("/clock")
    assert (info.qos_profile.reliability, info.qos_profile.durability) == (ReliabilityPolicy.BEST_EFFORT,
                                                                           DurabilityPolicy.VOLATILE)
    sim_now = sim.get_clock().now().nanoseconds
    rep.interrupt()
    assert rep.wait(30) == 0, rep.output()
    passes = int(re.search(r"; (\d+) whole passes", rep.output()).group(1))
    assert passes >= 3 and "/clock messages at 20 Hz; interrupted" in rep.output(), rep.output()

    assert first - 10**8 <= sim_now <= last + 2 * 10**8, (sim_now - first) / 1e9  # the node runs on the bag's time
    outside = [(t - first) / 1e9 for _, t in ticks if not first <= t <= last + 2 * 10**8]
    assert not outside, ((last - first) / 1e9, outside)  # within the bag's time (its end held between passes)
    rate_hz = (len(ticks) - 1) / (ticks[-1][0] - ticks[0][0])
    assert 12 <= rate_hz <= 26, rate_hz
    # passes: the clock jumps back to the start; within one it runs at 2x the wall time
    starts = [0] + [i for i in range(1, len(ticks)) if ticks[i][1] < ticks[i - 1][1]]
    assert len(starts) >= 3 and all(ticks[i][1] - first < 2.5 * 10**8 for i in starts[1:]), starts
    for a, b in zip(starts[1:], starts[2:]):  # whole passes
        (w0, t0), (w1, t1) = ticks[a], ticks[b - 1]
        assert 1.5 <= (t1 - t0) / 1e9 / (w1 - w0) <= 2.5, (t1 - t0, w1 - w0)
    # each observation was published when the clock read its log time (the latest tick is <= 0.1 s behind)
    lag = sorted(abs(tick - t) / 1e9 for _, t, tick in observations if tick is not None)
    assert lag[len(lag) // 2] < 0.15, lag
