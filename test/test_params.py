"""Node parameters (hcrl_ros/ros/params.py): each declared with its own descriptor; a bad value at start is one
line on stderr and exit code 2, with nothing left behind; over the parameter services of the running nodes,
every parameter describes itself, status_period is applied when set and a read-only one is refused."""
from __future__ import annotations

import time
import uuid

import pytest
from rcl_interfaces.msg import ParameterType, ParameterValue
from rclpy.parameter import Parameter

from hcrl_ros.ros.params import declare

T = ParameterType


# ---------------------------------------------------------------- declare, in process
def test_declare_describes_the_parameter_and_takes_an_integer_for_a_float(make_node):
    node = make_node("declare_describe", parameter_overrides=[Parameter("timeout", value=3)])
    assert declare(node, "timeout", 0.5, "seconds to wait", above=0.0) == 3.0
    value = node.get_parameter("timeout")
    assert value.type_ == Parameter.Type.DOUBLE and value.value == 3.0
    d = node.describe_parameter("timeout")
    assert (d.name, d.type, d.description, d.read_only) == ("timeout", T.PARAMETER_DOUBLE, "seconds to wait", True)
    assert d.additional_constraints == "> 0" and d.floating_point_range[0].from_value == 0.0
    assert declare(node, "split", "train", "the split", choices=("train", "test1")) == "train"
    assert node.describe_parameter("split").additional_constraints == "one of: train, test1"
    assert declare(node, "steps", 0, "a limit", minimum=0, maximum=9) == 0
    r = node.describe_parameter("steps").integer_range[0]
    assert (r.from_value, r.to_value) == (0, 9)
    assert declare(node, "topics", ["a", "b"], "names") == ["a", "b"]
    assert node.describe_parameter("topics").type == T.PARAMETER_STRING_ARRAY


@pytest.mark.parametrize("default, rules, given, line", [
    (0, {"minimum": 0, "maximum": 65535}, -5, "parameter p: -5 is not allowed: must be between 0 and 65535"),
    (0, {"minimum": 0}, "abc", "parameter p: 'abc' is not allowed: must be an integer"),
    (0, {}, 1.5, "parameter p: 1.5 is not allowed: must be an integer"),
    (0, {}, True, "parameter p: true is not allowed: must be an integer"),
    (3.0, {"above": 0.0}, 0, "parameter p: 0.0 is not allowed: must be > 0"),
    (False, {}, 1, "parameter p: 1 is not allowed: must be a boolean (true or false)"),
    ("", {}, 3, "parameter p: 3 is not allowed: must be a string; quote it (YAML read it as another type)"),
    ("a", {"choices": ("a", "b")}, "c", "parameter p: 'c' is not allowed: must be one of: a, b"),
    (["a"], {}, "a", "parameter p: 'a' is not allowed: must be a non-empty list of strings, e.g. [a, b]"),
    ("", {"check": lambda v: "it is odd" if v == "x" else None}, "x", "parameter p: 'x' is not allowed: it is odd"),
])
def test_declare_refuses_a_bad_value_with_one_line(make_node, default, rules, given, line):
    node = make_node("declare_refuses", parameter_overrides=[Parameter("p", value=given)])
    with pytest.raises(ValueError) as err:
        declare(node, "p", default, "a parameter", **rules)
    assert str(err.value) == line
    assert not node.has_parameter("p")


def test_a_settable_parameter_is_checked_and_applied_when_set(make_node):
    node = make_node("declare_settable")
    applied = []
    assert declare(node, "period", 5.0, "seconds", read_only=False, minimum=0.0, on_change=applied.append) == 5.0
    declare(node, "fixed", 1, "read-only")
    declare(node, "mode", "a", "settable", read_only=False, choices=("a", "b"))
    assert applied == []  # declaring is not a change
    result = node.set_parameters([Parameter("period", value=2)])[0]  # an integer, as `ros2 param set` sends 2
    assert result.successful and applied == [2.0] and node.get_parameter("period").value == 2.0
    result = node.set_parameters([Parameter("period", value=-1.0)])[0]  # (rclpy's range check words it)
    assert not result.successful and result.reason == "Parameter period out of range Min: 0.0, Max: inf, value: -1.0"
    assert not node.set_parameters([Parameter("period", value="often")])[0].successful
    result = node.set_parameters([Parameter("mode", value="c")])[0]  # (our on-set check words it)
    assert not result.successful and result.reason == "parameter mode: 'c' is not allowed: must be one of: a, b"
    assert node.set_parameters([Parameter("mode", value="b")])[0].successful
    assert not node.set_parameters([Parameter("fixed", value=2)])[0].successful
    assert applied == [2.0] and node.get_parameter("period").value == 2.0 and node.get_parameter("fixed").value == 1


def test_bag_writer_refuses_an_unknown_compression_before_creating_anything(tmp_path):
    from hcrl_ros.bags import BagWriter

    with pytest.raises(ValueError, match=r"unknown compression 'nonsense' \(one of: zstd, lz4, none\)"):
        BagWriter(tmp_path / "bag", compression="nonsense")
    assert not (tmp_path / "bag").exists()


# ---------------------------------------------------------------- the nodes as processes
def _node(process, module, ns, *params, name=None):
    args = ["--ros-args", "-r", f"__ns:={ns}"]
    for p in params:
        args += ["-p", p]
    return process.python("-m", f"hcrl_ros.ros.{module}", *args, name=name or module)


def test_a_bad_parameter_exits_2_with_one_line_and_leaves_nothing_behind(process, tmp_path):
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep").write_text("")
    cases = [  # (module, -p values, the one line)
        ("env_node", ["max_steps:=-5"], "parameter max_steps: -5 is not allowed: must be between 0 and 65535"),
        ("env_node", ["split:=tset1"],
         "parameter split: 'tset1' is not allowed: must be one of: train, validation, test1, test2, test3, test4"),
        ("env_node", ["seed:=abc"], "parameter seed: 'abc' is not allowed: must be an integer"),
        ("env_node", ["action_timeout:=0"], "parameter action_timeout: 0.0 is not allowed: must be > 0"),
        ("subtask_controller_node", ["status_period:=-1"],
         "parameter status_period: -1.0 is not allowed: must be >= 0"),
        ("meta_controller_node", ["policy:=nope"], "parameter policy: 'nope' is not allowed: must be one of: "
                                                  "learned, scripted"),
        ("recorder_node", [f"bag_path:={full}"],
         f"parameter bag_path: '{full}' is not allowed: it exists and is not an empty directory"),
        ("recorder_node", [f"bag_path:={tmp_path / 'compression'}", "compression:=nonsense"],
         "parameter compression: 'nonsense' is not allowed: must be one of: zstd, lz4, none"),
        ("recorder_node", [f"bag_path:={tmp_path / 'topic'}", "topics:=[observation, nonsense]"],
         "parameter topics: ['observation', 'nonsense'] is not allowed: unknown topic 'nonsense' (known: "
         "observation, instructions, termination, subtask, action, episode_summary, observation_batch, "
         "termination_batch, subtask_batch, action_batch, view/image, camera/image_raw, or "
         "their full names under /hcrl_bad_params)"),
    ]
    # all at once: each is mostly the start of a Python process with rclpy
    procs = [_node(process, module, "/hcrl_bad_params", *params, name=f"{i}-{module}")
             for i, (module, params, _) in enumerate(cases)]
    for proc, (module, params, line) in zip(procs, cases):
        assert proc.wait(90) == 2, f"{module} {params}:\n{proc.output()}"
        assert proc.output() == f"error: {line}\n", f"{module} {params}"
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir() and p.name != "full") == [], \
        "a refused recorder left a bag directory behind"
    assert [p.name for p in full.iterdir()] == ["keep"]


# Every parameter of each node, with its type (the ones rclpy declares itself are left out).
NODE_PARAMETERS = {
    "env": {"split": T.PARAMETER_STRING, "seed": T.PARAMETER_INTEGER, "episodes": T.PARAMETER_INTEGER,
            "first_episode": T.PARAMETER_INTEGER, "batch": T.PARAMETER_INTEGER,
            "world": T.PARAMETER_STRING, "instructions": T.PARAMETER_STRING,
            "num_instructions": T.PARAMETER_INTEGER, "max_steps": T.PARAMETER_INTEGER,
            "action_timeout": T.PARAMETER_DOUBLE, "resend_period": T.PARAMETER_DOUBLE,
            "observers": T.PARAMETER_INTEGER, "summary_subscribers": T.PARAMETER_INTEGER,
            "peer_timeout": T.PARAMETER_DOUBLE,
            "trajectory_log": T.PARAMETER_STRING, "image_rate": T.PARAMETER_DOUBLE,
            "status_period": T.PARAMETER_DOUBLE},
    "meta_controller": {"policy": T.PARAMETER_STRING, "enemy_aware": T.PARAMETER_BOOL,
                        "checkpoint": T.PARAMETER_STRING, "match_timeout": T.PARAMETER_DOUBLE,
                        "startup_match_timeout": T.PARAMETER_DOUBLE, "observers": T.PARAMETER_INTEGER,
                        "decide_early": T.PARAMETER_BOOL, "precision": T.PARAMETER_STRING,
                        "device": T.PARAMETER_STRING, "max_batch": T.PARAMETER_INTEGER,
                        "status_period": T.PARAMETER_DOUBLE},
    "subtask_controller": {"policy": T.PARAMETER_STRING, "checkpoint": T.PARAMETER_STRING,
                           "match_timeout": T.PARAMETER_DOUBLE, "startup_match_timeout": T.PARAMETER_DOUBLE,
                           "observers": T.PARAMETER_INTEGER,
                           "compute_ahead": T.PARAMETER_BOOL, "precision": T.PARAMETER_STRING,
                           "device": T.PARAMETER_STRING, "status_period": T.PARAMETER_DOUBLE},
    "recorder": {"bag_path": T.PARAMETER_STRING, "compression": T.PARAMETER_STRING,
                 "chunk_size": T.PARAMETER_INTEGER, "flush_period": T.PARAMETER_DOUBLE,
                 "metadata_period": T.PARAMETER_DOUBLE, "topics": T.PARAMETER_STRING_ARRAY,
                 "status_period": T.PARAMETER_DOUBLE, "drain_quiet": T.PARAMETER_DOUBLE,
                 "drain_timeout": T.PARAMETER_DOUBLE},
}
RCLPY_OWN = {"use_sim_time", "start_type_description_service"}


class ParameterClient:
    """Calls a node's parameter services (rcl_interfaces/srv/*) from a node of the test, spinning for replies."""

    def __init__(self, node, executor, target: str):
        from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters

        self.executor = executor
        self.clients = {kind: node.create_client(srv, f"{target}/{kind}") for kind, srv in (
            ("list_parameters", ListParameters), ("describe_parameters", DescribeParameters),
            ("get_parameters", GetParameters), ("set_parameters", SetParameters))}

    def wait(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(c.service_is_ready() for c in self.clients.values()):
                return True
            self.executor.spin_once(timeout_sec=0.1)
        return False

    def call(self, kind: str, **fields):
        """The service's answer. Asked again when none comes: Fast DDS drops a reply whose writer has not yet
        matched this client's reader ("client will not receive response"), which on a loaded machine can
        trail service_is_ready(); every call here may be repeated."""
        client = self.clients[kind]
        for _ in range(3):
            future = client.call_async(client.srv_type.Request(**fields))
            self.executor.spin_until_future_complete(future, timeout_sec=10.0)
            if future.done():
                return future.result()
        raise AssertionError(f"no answer from {kind} in 3 tries of 10 s")

    def set(self, name: str, value: ParameterValue):
        from rcl_interfaces.msg import Parameter as ParameterMsg

        return self.call("set_parameters", parameters=[ParameterMsg(name=name, value=value)]).results[0]


def test_each_node_describes_its_parameters_and_applies_status_period_when_set(process, ros_context, make_node,
                                                                              tmp_path):
    from rclpy.executors import SingleThreadedExecutor

    # a namespace each: the nodes stay idle (no episodes run) and only their parameters are exercised
    ns = {name: f"/hcrl_params_{uuid.uuid4().hex[:6]}" for name in NODE_PARAMETERS}
    procs = {"env": _node(process, "env_node", ns["env"], "status_period:=0.0", "action_timeout:=3"),
             "meta_controller": _node(process, "meta_controller_node", ns["meta_controller"], "status_period:=0.0"),
             "subtask_controller": _node(process, "subtask_controller_node", ns["subtask_controller"],
                                         "status_period:=0.0"),
             "recorder": _node(process, "recorder_node", ns["recorder"], f"bag_path:={tmp_path / 'bag'}")}
    node = make_node("parameter_client")
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    clients = {name: ParameterClient(node, executor, f"{ns[name]}/{name}") for name in procs}
    for name, client in clients.items():
        assert client.wait(60), f"no parameter services from {name}:\n{procs[name].output()[-2000:]}"

    for name, client in clients.items():
        names = set(client.call("list_parameters").result.names)
        assert names - RCLPY_OWN == set(NODE_PARAMETERS[name]), name
        ours = sorted(NODE_PARAMETERS[name])
        for d in client.call("describe_parameters", names=ours).descriptors:
            assert d.type == NODE_PARAMETERS[name][d.name], f"{name}.{d.name}: type {d.type}"
            assert d.description.strip(), f"{name}.{d.name} has no description"
            assert d.read_only == (d.name not in ("status_period", "instructions")), f"{name}.{d.name}"
        # status_period is applied when set (an integer, as `ros2 param set NODE status_period 1` sends it)
        result = client.set("status_period", ParameterValue(type=T.PARAMETER_INTEGER, integer_value=1))
        assert result.successful, f"{name}: {result.reason}"
        value = client.call("get_parameters", names=["status_period"]).values[0]
        assert (value.type, value.double_value) == (T.PARAMETER_DOUBLE, 1.0), name
        result = client.set("status_period", ParameterValue(type=T.PARAMETER_DOUBLE, double_value=-2.0))
        assert not result.successful and "status_period out of range Min: 0.0" in result.reason, name
    status_lines = {"env": r"\(waiting_peers\); episodes done 0", "meta_controller": r"episodes 0 rounds 0",
                    "subtask_controller": r"episodes 0 rounds 0", "recorder": r"recorded \d+ messages"}
    for name, pattern in status_lines.items():
        procs[name].wait_for_output(pattern, timeout=30)

    env = clients["env"]
    value = env.call("get_parameters", names=["action_timeout"]).values[0]
    assert (value.type, value.double_value) == (T.PARAMETER_DOUBLE, 3.0)  # `-p action_timeout:=3`
    result = env.set("split", ParameterValue(type=T.PARAMETER_STRING, string_value="test1"))
    assert not result.successful and "read-only" in result.reason
    assert env.call("get_parameters", names=["split"]).values[0].string_value == "train"
    executor.shutdown()
