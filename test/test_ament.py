"""hcrl_ros as an ament package: its manifest; the venv that scripts/setup made, as an ament prefix that holds
it, searched the way ros2cli searches (`ros2 pkg prefix|executables`, `ros2 run`); and the parameters file
config/system.yaml, with which the real nodes start and whose every parameter they declare.
"""
from __future__ import annotations

import ast
import configparser
import importlib.util
import os
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO_ROOT = Path(__file__).resolve().parent.parent
PARAMS_FILE = REPO_ROOT / "config" / "system.yaml"
SETUP_HINT = "run scripts/setup: it enters hcrl_ros in the venv's ament index (scripts/ament_install.py)"
SYSTEM = {"/hcrl/env": "env_node", "/hcrl/meta_controller": "meta_controller_node",
          "/hcrl/subtask_controller": "subtask_controller_node", "/hcrl/recorder": "recorder_node"}


def _package_layout():
    """(name, data_files, console scripts) of setup.py, read by the set-up step's own code."""
    spec = importlib.util.spec_from_file_location("ament_install", REPO_ROOT / "scripts" / "ament_install.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.package_layout(REPO_ROOT)


@pytest.fixture
def ament_prefix(monkeypatch) -> Path:
    """This venv first on AMENT_PREFIX_PATH (as sourcing a workspace's setup.bash puts it), for the lookups
    here and for the processes the test starts."""
    others = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p and p != sys.prefix]
    monkeypatch.setenv("AMENT_PREFIX_PATH", os.pathsep.join([sys.prefix, *others]))
    return Path(sys.prefix)


def executable_paths(package: str) -> list[Path]:
    """What `ros2 pkg executables` lists (ros2pkg.api.get_executable_paths): the executable files under
    <package prefix>/lib/<package>, in folders not starting with a dot."""
    from ament_index_python import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix(package))
    except PackageNotFoundError as err:
        pytest.fail(f"{err}: {SETUP_HINT}")
    found = []
    for folder, subfolders, files in os.walk(prefix / "lib" / package):
        subfolders[:] = sorted(d for d in subfolders if not d.startswith("."))
        found += [Path(folder, f) for f in sorted(files) if os.access(Path(folder, f), os.X_OK)]
    return found


def _imported_top_modules(package_dir: Path) -> set[str]:
    names = set()
    for path in package_dir.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def test_package_xml_is_a_format_3_ament_python_manifest_with_its_ros_dependencies(ament_prefix):
    from ament_index_python import get_packages_with_prefixes
    from catkin_pkg.package import parse_package

    from hcrl_ros.ros.qos import TOPICS

    package = parse_package(REPO_ROOT / "package.xml")  # raises InvalidPackage for a broken manifest
    package.validate()
    assert (package.package_format, package.name, package.get_build_type()) == (3, "hcrl_ros", "ament_python")
    exec_depends = {d.name for d in package.exec_depends}
    indexed = set(get_packages_with_prefixes())  # the ROS packages in this venv: rclpy, std_msgs, hcrl_msgs, ...
    # imported by name, or by the type names of the topics (the recorder imports those message modules)
    used = ((_imported_top_modules(REPO_ROOT / "hcrl_ros") | {t.split("/")[0] for t, _ in TOPICS.values()})
            & indexed) - {package.name}
    assert {"rclpy", "rcl_interfaces", "hcrl_msgs"} <= used
    assert used <= exec_depends, f"ROS packages the code uses but package.xml omits: {sorted(used - exec_depends)}"
    ros_depends = {d for d in exec_depends if not d.startswith("python3-")}  # the others are rosdep keys
    assert ros_depends <= indexed, f"exec_depends that are no ROS package here: {sorted(ros_depends - indexed)}"

    # what colcon installs: the resource marker and the manifest (setup.py), executables in lib/ (setup.cfg)
    assert (REPO_ROOT / "resource" / "hcrl_ros").is_file()
    name, data_files, scripts = _package_layout()
    installed = {f"{dest}/{Path(f).name}" for dest, files in data_files for f in files}
    assert name == package.name
    assert {"share/ament_index/resource_index/packages/hcrl_ros", "share/hcrl_ros/package.xml",
            "share/hcrl_ros/config/system.yaml"} <= installed
    assert {"hcrl", *SYSTEM.values()} <= set(scripts)
    setup_cfg = configparser.ConfigParser(interpolation=None)
    setup_cfg.read(REPO_ROOT / "setup.cfg")
    assert setup_cfg["develop"]["script_dir"] == setup_cfg["install"]["install_scripts"] == "$base/lib/hcrl_ros"


def test_the_venv_is_an_ament_prefix_holding_hcrl_ros_and_its_executables(ament_prefix):
    from ament_index_python import get_package_prefix, get_package_share_directory, get_packages_with_prefixes
    from catkin_pkg.package import parse_package

    assert "hcrl_ros" in get_packages_with_prefixes(), f"hcrl_ros is not in {ament_prefix}'s ament index: {SETUP_HINT}"
    assert Path(get_package_prefix("hcrl_ros")) == ament_prefix
    share = Path(get_package_share_directory("hcrl_ros"))
    assert parse_package(share / "package.xml").name == "hcrl_ros"
    assert "/hcrl/env" in yaml.safe_load((share / "config" / "system.yaml").read_text())
    _, _, scripts = _package_layout()
    names = [p.name for p in executable_paths("hcrl_ros")]
    assert sorted(names) == sorted(scripts), f"`ros2 pkg executables hcrl_ros` would list {names}: {SETUP_HINT}"


def test_an_executable_found_in_the_index_starts_a_node_with_the_installed_params_file(ament_prefix, process):
    from ament_index_python import get_package_share_directory

    env_node = next(p for p in executable_paths("hcrl_ros") if p.name == "env_node")  # `ros2 run hcrl_ros env_node`
    params_file = Path(get_package_share_directory("hcrl_ros")) / "config" / "system.yaml"
    env = yaml.safe_load(params_file.read_text())["/hcrl/env"]["ros__parameters"]
    node = process([env_node, "--ros-args", "--params-file", params_file, "-p", "episodes:=2", "-p",
                    "status_period:=0.0"], name="env_node")
    # the file's split and seed; the -p given after it overrides its episodes
    node.wait_for_output(rf"env ready: split={env['split']} seed={env['seed']} episodes=2 ", timeout=90)
    node.interrupt()
    assert node.wait(30) == 0, node.output()[-2000:]
    assert "final stats" in node.output()


def test_every_parameter_of_the_params_file_is_declared_by_its_node_and_the_system_runs(
        process, ros_context, make_node, tmp_path):
    from rcl_interfaces.srv import GetParameters, ListParameters
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import parameter_value_to_python

    import hcrl_msgs.msg as M
    from hcrl_ros.ros.qos import EPISODE_SUMMARY_TOPIC, SUMMARY_QOS

    sections = yaml.safe_load(PARAMS_FILE.read_text())
    assert sorted(sections) == sorted(SYSTEM), "each section must be keyed by the name of a node of the system"
    # the recorder's default bag path is relative to the working directory: tmp_path
    nodes = {fqn: process.python("-m", f"hcrl_ros.ros.{module}", "--ros-args", "--params-file", PARAMS_FILE,
                                 name=module, cwd=tmp_path)
             for fqn, module in SYSTEM.items()}
    client = make_node("params_file_check", namespace="/hcrl")
    summaries = []
    client.create_subscription(M.EpisodeSummary, EPISODE_SUMMARY_TOPIC, summaries.append, SUMMARY_QOS)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(client)

    def call(fqn: str, srv_type, service: str, request, timeout: float = 90.0):
        """Call the node's parameter service, failing at once (with its output) if the node has exited."""
        proxy = client.create_client(srv_type, f"{fqn}/{service}")
        deadline = time.monotonic() + timeout
        while not proxy.wait_for_service(timeout_sec=0.2):
            assert nodes[fqn].running(), f"{fqn} exited with {nodes[fqn].returncode}:\n{nodes[fqn].output()[-3000:]}"
            assert time.monotonic() < deadline, f"no {fqn}/{service} service after {timeout:g} s"
        future = proxy.call_async(request)
        while not future.done():
            assert time.monotonic() < deadline, f"{fqn}/{service} did not answer in {timeout:g} s"
            executor.spin_once(timeout_sec=0.05)
        return future.result()

    for fqn, section in sections.items():
        wanted = section["ros__parameters"]
        declared = set(call(fqn, ListParameters, "list_parameters", ListParameters.Request()).result.names)
        # rclpy ignores an override of a parameter that its node does not declare: a misspelt name is lost
        assert set(wanted) <= declared, f"{PARAMS_FILE.name}: {fqn} declares no {sorted(set(wanted) - declared)}"
        values = call(fqn, GetParameters, "get_parameters", GetParameters.Request(names=list(wanted))).values
        got = {name: parameter_value_to_python(v) for name, v in zip(wanted, values)}
        assert got == wanted and all(type(got[n]) is type(wanted[n]) for n in wanted), (fqn, got, wanted)

    env = sections["/hcrl/env"]["ros__parameters"]
    deadline = time.monotonic() + 90
    while not any(not s.aborted for s in summaries) and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    finished = [s for s in summaries if not s.aborted]
    assert finished, f"no finished episode in 90 s:\n{nodes['/hcrl/env'].output()[-3000:]}"
    assert (finished[0].split, finished[0].seed) == (env["split"], env["seed"])
    recorder = nodes["/hcrl/recorder"]
    recorder.interrupt()
    assert recorder.wait(30) == 0, recorder.output()[-2000:]
    assert list(tmp_path.glob("hcrl_bag_*/metadata.yaml")), recorder.output()[-2000:]
