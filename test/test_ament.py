"""hcrl_ros as an ament package: its manifest; the venv that scripts/setup made, as an ament prefix that holds
it, searched the way ros2cli searches (`ros2 pkg prefix|executables`, `ros2 run`).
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

REPO_ROOT = Path(__file__).resolve().parent.parent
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
    from ament_index_python import get_package_prefix

    found = []
    for folder, subfolders, files in os.walk(Path(get_package_prefix(package)) / "lib" / package):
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
    assert {"share/ament_index/resource_index/packages/hcrl_ros", "share/hcrl_ros/package.xml"} <= installed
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
    _, _, scripts = _package_layout()
    names = [p.name for p in executable_paths("hcrl_ros")]
    assert sorted(names) == sorted(scripts), f"`ros2 pkg executables hcrl_ros` would list {names}: {SETUP_HINT}"
