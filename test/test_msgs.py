"""hcrl_msgs: the generated interface package, its QoS profiles, and the test-session ROS isolation.

Real DDS, no mocks: nodes in one process talk over Fast DDS on the session's private domain.
"""
from __future__ import annotations

import os
import signal
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message, serialize_message

import hcrl_msgs.msg as M
from hcrl_ros.ros.qos import (
    LATCHED_QOS, ROUND_QOS, SUMMARY_QOS, TOPICS, spin_until, wait_for_publishers, wait_for_subscribers,
    wait_until,
)
from hcrl_ros.world import objects as W
from hcrl_ros.world import tasks as T

# Field names and (rosidl) types, in order, exactly as the other packages code against them.
EXPECTED_FIELDS = {
    "Observation": [
        ("header", "std_msgs/Header"), ("run_id", "string"), ("world", "string"), ("episode", "uint32"),
        ("step", "uint32"), ("channels", "uint8"), ("height", "uint8"), ("width", "uint8"), ("grid", "sequence<uint8>"),
        ("map_size", "uint8"), ("agent_row", "uint8"), ("agent_col", "uint8"), ("agent_yaw", "uint8"),
        ("agent_pitch", "int8"), ("camera", "sensor_msgs/Image"), ("reward", "float"), ("episode_return", "float"),
        ("done", "boolean"), ("success", "boolean"), ("instructions_completed", "uint8"),
        ("num_instructions", "uint8"), ("current_instruction", "uint8"), ("current_instruction_text", "string"),
        ("instructions_digest", "string"),
    ],
    "InstructionList": [
        ("header", "std_msgs/Header"), ("run_id", "string"), ("episode", "uint32"), ("split", "string"), ("kinds", "sequence<uint8>"),
        ("objects", "sequence<uint8>"), ("texts", "sequence<string>"), ("max_steps", "uint16"),
    ],
    "SubtaskArguments": [
        ("header", "std_msgs/Header"), ("episode", "uint32"), ("step", "uint32"), ("verb", "uint8"),
        ("verb_name", "string"), ("target", "uint8"), ("target_name", "string"), ("pointer", "int16"),
        ("pointer_distribution", "sequence<float>"), ("update", "boolean"), ("update_probability", "float"),
        ("shift", "int8"), ("instruction_text", "string"),
    ],
    "Termination": [
        ("header", "std_msgs/Header"), ("episode", "uint32"), ("step", "uint32"), ("in_force", "boolean"),
        ("verb", "uint8"), ("verb_name", "string"), ("target", "uint8"), ("target_name", "string"), ("probability", "float"),
        ("terminated", "boolean"),
    ],
    "Action": [
        ("header", "std_msgs/Header"), ("episode", "uint32"), ("step", "uint32"), ("action", "uint8"),
        ("action_name", "string"), ("probability", "float"), ("probabilities", "sequence<float>"),
    ],
    "EpisodeSummary": [
        ("header", "std_msgs/Header"), ("episode", "uint32"), ("steps", "uint32"), ("episode_return", "float"),
        ("success", "boolean"), ("aborted", "boolean"), ("abort_reason", "string"),
        ("instructions_completed", "uint8"), ("num_instructions", "uint8"), ("split", "string"),
        ("seed", "uint64"),
    ],
}
NAMES = sorted(EXPECTED_FIELDS)


def _header(msg, sec=12, nanosec=345):
    msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nanosec, "hcrl_grid"
    return msg


def sample(name: str):
    """A message of type `name` with every field set to a non-default value (floats exact in float32)."""
    rng = np.random.default_rng(0)
    if name == "Observation":
        grid = (rng.random((W.NUM_CHANNELS, W.GRID_SIZE, W.GRID_SIZE)) < 0.2).astype(np.uint8)
        return _header(M.Observation(
            world="original", episode=7, step=42, channels=W.NUM_CHANNELS, height=W.GRID_SIZE, width=W.GRID_SIZE,
            grid=grid.ravel().tobytes(), map_size=9, agent_row=3, agent_col=4, reward=-0.375,
            episode_return=-4.25, done=True, success=True, instructions_completed=2, num_instructions=4,
            current_instruction=2, current_instruction_text="Pick up all milk", run_id="5f0c2a9e81d34b77",
            instructions_digest="0123456789abcdef"))
    if name == "InstructionList":
        lst = [T.parse_instruction(t) for t in ("Visit cow", "Transform all pig", "Pick up wood")]
        return _header(M.InstructionList(
            run_id="5f0c2a9e81d34b77", episode=7, split="test2", kinds=[i.kind for i in lst], objects=[i.obj for i in lst],
            texts=[i.text for i in lst], max_steps=250))
    if name == "SubtaskArguments":
        return _header(M.SubtaskArguments(
            episode=7, step=42, verb=W.TRANSFORM, verb_name="transform", target=W.OBJECT_ID["pig"],
            target_name="pig", pointer=1, pointer_distribution=[0.05, 0.9, 0.05], update=True,
            update_probability=0.75, shift=-1, instruction_text="Transform all pig"))
    if name == "Termination":
        return _header(M.Termination(
            episode=7, step=42, in_force=True, verb=W.VISIT, verb_name="visit", target=W.OBJECT_ID["cow"], target_name="cow",
            probability=0.875, terminated=True))
    if name == "Action":
        p = rng.random(W.NUM_ACTIONS).astype(np.float32)
        p /= p.sum()
        return _header(M.Action(
            episode=7, step=42, action=W.FIRST_TRANSFORM + 3, action_name=W.ACTIONS[W.FIRST_TRANSFORM + 3],
            probability=float(p[12]), probabilities=p.tolist()))
    if name == "EpisodeSummary":
        return _header(M.EpisodeSummary(
            episode=7, steps=60, episode_return=-6.5, success=False, aborted=True,
            abort_reason="controller timeout", instructions_completed=3, num_instructions=4, split="train",
            seed=2**63 + 5))
    raise KeyError(name)


# ---------------------------------------------------------------- the generated package
@pytest.mark.parametrize("name", NAMES)
def test_fields_and_types(name):
    cls = getattr(M, name)
    assert list(cls.get_fields_and_field_types().items()) == EXPECTED_FIELDS[name]
    msg = cls()
    assert msg.header.stamp.sec == 0 and msg.header.frame_id == ""
    for field, _ in EXPECTED_FIELDS[name]:
        assert hasattr(msg, field)


def test_field_types_are_checked_when_asked():
    """Jazzy checks field types and ranges only with check_fields=True or ROS_PYTHON_CHECK_FIELDS=1."""
    with pytest.raises(AssertionError):
        M.Observation(step=-1, check_fields=True)  # uint32
    with pytest.raises(AssertionError):
        M.SubtaskArguments(shift=200, check_fields=True)  # int8
    with pytest.raises(AssertionError):
        M.Action(action_name=3, check_fields=True)
    with pytest.raises((AssertionError, OverflowError)):
        M.InstructionList(kinds=[256], check_fields=True)  # uint8[] (array('B') itself refuses 256)
    M.Observation(**{f: getattr(sample("Observation"), f) for f, _ in EXPECTED_FIELDS["Observation"]},
                  check_fields=True)


def test_float32_fields_round_to_float32():
    """float32 fields hold a Python float until serialised: -0.1 comes back as float32(-0.1). Compare
    received rewards and probabilities with np.float32(...) or a tolerance, not ==."""
    back = deserialize_message(serialize_message(M.Observation(reward=-0.1)), M.Observation)
    assert back.reward != -0.1 and back.reward == float(np.float32(-0.1))


def test_constants_match_world_vocabulary():
    assert M.Observation.NUM_CHANNELS == W.NUM_CHANNELS and M.Observation.GRID_SIZE == W.GRID_SIZE
    assert M.Action.NUM_ACTIONS == W.NUM_ACTIONS
    for i, action in enumerate(W.ACTIONS):
        assert getattr(M.Action, action.upper()) == i
    for cls in (M.SubtaskArguments, M.Termination):
        for i, verb in enumerate(W.VERBS):
            assert getattr(cls, f"VERB_{verb.upper()}") == i
    for i, kind in enumerate(T.INSTRUCTION_KINDS):
        assert getattr(M.InstructionList, f"KIND_{kind.upper()}") == i


def test_msg_files_installed_for_bag_schemas():
    """The .msg texts (needed for MCAP schemas) are installed beside the package, under share/."""
    share = Path(sys.prefix) / "share" / "hcrl_msgs" / "msg"
    for name in NAMES:
        text = (share / f"{name}.msg").read_text()
        assert text.splitlines()[0].startswith("#") and "std_msgs/Header header" in text


def test_imports_without_extra_environment(tmp_path):
    """A plain `python -c 'import hcrl_msgs.msg'` in the venv works with no ROS variables at all."""
    import subprocess

    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    code = ("import hcrl_msgs.msg as m, rclpy.serialization as s; "
            "print(len(s.serialize_message(m.Observation(grid=bytes(1800)))))")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) > 1800


@pytest.mark.parametrize("name", NAMES)
def test_serialize_round_trip(name):
    msg = sample(name)
    data = serialize_message(msg)
    assert isinstance(data, bytes) and len(data) > 4
    back = deserialize_message(data, type(msg))
    assert back == msg
    # Compare decoded messages, never CDR bytes: the serializer leaves alignment padding uninitialised, so
    # the same message can serialise to different bytes (seen: the 2 pad bytes after header.frame_id).
    assert deserialize_message(serialize_message(back), type(msg)) == msg
    assert len(serialize_message(back)) == len(data)


# ---------------------------------------------------------------- over DDS
def test_publish_subscribe_round_trip_all_types(ros_context, make_node):
    """Every message type travels between two nodes over real DDS, and names itself hcrl_msgs/msg/X."""
    talker, listener = make_node("hcrl_test_talker"), make_node("hcrl_test_listener")
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(talker)
    executor.add_node(listener)
    received: dict[str, object] = {}
    pubs, subs = {}, {}
    for name in NAMES:
        topic = f"/hcrl_test/{name.lower()}"
        cls = getattr(M, name)
        pubs[name] = talker.create_publisher(cls, topic, ROUND_QOS)
        subs[name] = listener.create_subscription(cls, topic, lambda m, n=name: received.setdefault(n, m),
                                                  ROUND_QOS)
    try:
        for name in NAMES:
            assert wait_for_subscribers(pubs[name], 1, timeout=15), f"{name}: no subscriber matched"
            assert wait_for_publishers(subs[name], 1, timeout=15), f"{name}: no publisher matched"
        sent = {name: sample(name) for name in NAMES}
        for name in NAMES:
            pubs[name].publish(sent[name])
        assert spin_until(executor, lambda: len(received) == len(NAMES), 10), f"got only {sorted(received)}"
        for name in NAMES:
            assert received[name] == sent[name], name
        types = dict(listener.get_topic_names_and_types())
        for name in NAMES:
            assert types[f"/hcrl_test/{name.lower()}"] == [f"hcrl_msgs/msg/{name}"]
    finally:
        executor.shutdown()


def test_latched_instruction_list_reaches_late_subscriber(ros_context, make_node):
    """LATCHED_QOS: a subscriber that starts after the instruction list was published still receives the
    latest one (and only it: depth 1)."""
    env_node = make_node("hcrl_test_env")
    pub = env_node.create_publisher(M.InstructionList, "/hcrl_test/instructions", LATCHED_QOS)
    first, latest = sample("InstructionList"), sample("InstructionList")
    first.episode, latest.episode = 1, 2
    pub.publish(first)
    pub.publish(latest)

    late = make_node("hcrl_test_late_controller")
    got = []
    sub = late.create_subscription(M.InstructionList, "/hcrl_test/instructions", got.append, LATCHED_QOS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(late)
    try:
        assert wait_for_publishers(sub, 1, timeout=15)
        assert spin_until(executor, lambda: len(got) >= 1, 10)
        executor.spin_once(timeout_sec=0.2)  # a second (stale) message would arrive now
        assert [m.episode for m in got] == [2]
        assert got[0] == latest
    finally:
        executor.shutdown()


def test_qos_profiles_are_explicit():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    assert (ROUND_QOS.reliability, ROUND_QOS.durability, ROUND_QOS.history, ROUND_QOS.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE, HistoryPolicy.KEEP_LAST, 100)
    assert (LATCHED_QOS.reliability, LATCHED_QOS.durability, LATCHED_QOS.history, LATCHED_QOS.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, HistoryPolicy.KEEP_LAST, 1)
    assert (SUMMARY_QOS.reliability, SUMMARY_QOS.durability, SUMMARY_QOS.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, 100)
    for topic, (type_name, _) in TOPICS.items():
        assert not topic.startswith("/") and topic == topic.lower()  # relative, resolved in the namespace
        assert hasattr(M, type_name.split("/")[-1]) and type_name.startswith("hcrl_msgs/msg/")


# ---------------------------------------------------------------- session isolation and the process fixture
def test_ros_isolation_environment(ros_domain_id):
    assert 1 <= ros_domain_id <= 101  # (conftest.py: valid ids on every platform)
    assert os.environ["ROS_DOMAIN_ID"] == str(ros_domain_id)
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert os.environ["OMP_NUM_THREADS"]


def test_subprocess_node_talks_on_the_session_domain(ros_context, make_node, process, ros_domain_id):
    """A node in a subprocess inherits the domain id and discovery range and is heard in this process."""
    script = textwrap.dedent("""
        import os, rclpy
        from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
        import hcrl_msgs.msg as M
        from hcrl_ros.ros.qos import ROUND_QOS, wait_for_subscribers
        rclpy.init()
        node = rclpy.create_node("hcrl_test_subprocess_talker")
        pub = node.create_publisher(M.Termination, "/hcrl_test/sub_termination", ROUND_QOS)
        print("domain", os.environ["ROS_DOMAIN_ID"], os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"], flush=True)
        assert wait_for_subscribers(pub, 1, timeout=30)
        pub.publish(M.Termination(episode=3, step=9, verb_name="visit", probability=0.5, terminated=True))
        print("published", flush=True)
        ex = SingleThreadedExecutor(); ex.add_node(node)
        try:
            while rclpy.ok():
                ex.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):  # SIGINT: either, depending on where it lands
            print("interrupted", flush=True)
    """)
    got = []
    listener = make_node("hcrl_test_subprocess_listener")
    listener.create_subscription(M.Termination, "/hcrl_test/sub_termination", got.append, ROUND_QOS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(listener)
    talker = process.python("-c", script, name="talker")
    try:
        talker.wait_for_output(r"domain (\d+) LOCALHOST", timeout=30)
        assert f"domain {ros_domain_id} " in talker.output()
        assert spin_until(executor, lambda: len(got) == 1, 30), talker.output()
        assert (got[0].episode, got[0].step, got[0].verb_name, got[0].terminated) == (3, 9, "visit", True)
    finally:
        executor.shutdown()
    talker.wait_for_output("published", timeout=10)
    # SIGINT ends it cleanly (rclpy's handler shuts the context down: exit 0, or -SIGINT if it lands in the
    # middle of a call); -SIGKILL would mean it ignored SIGINT for 10 s.
    assert talker.stop(timeout=10) in (0, -signal.SIGINT), talker.output()
    assert not talker.running()


def test_process_fixture_kills_a_group_that_ignores_sigint(process):
    """SIGINT first, SIGKILL after the timeout, for the whole process group (grandchildren included)."""
    script = textwrap.dedent("""
        import signal, subprocess, sys, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        child = subprocess.Popen([sys.executable, "-c",
            "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); time.sleep(600)"])
        print("child", child.pid, flush=True)
        time.sleep(600)
    """)
    proc = process.python("-c", script, name="stubborn", stop_timeout=0.5)
    child_pid = int(proc.wait_for_output(r"child (\d+)", timeout=30).group(1))
    assert os.getpgid(child_pid) == proc.pgid != os.getpgid(0)
    t0 = time.monotonic()
    assert proc.stop() == -signal.SIGKILL
    assert time.monotonic() - t0 < 5
    assert wait_until(lambda: not _alive(child_pid), timeout=5), "grandchild survived"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (already dead, not yet reaped by init) counts as dead.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False
