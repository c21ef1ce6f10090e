"""The layers import one way (docs/design.md §1): world -> protocol -> agents / bags -> training -> ros, and
nothing below ros/ needs rclpy or the message package."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "hcrl_ros"

# What each layer may import from the others (a layer may always import itself; cli.py and bench.py, the
# command line, may import anything, each command's module only when it runs).
ALLOWED = {
    "options": set(),  # the flag generator: dataclass fields -> argparse flags (standard library only)
    "world": set(),
    "world3d": {"world"},  # the 3D block world: shares the 2D world's rewards and StepInfo
    "protocol": {"world"},
    "batches": set(),  # the batch messages' arrays (NumPy only)
    "agents": {"world", "protocol"},
    "bags": {"world", "protocol", "batches"},
    "training": {"options", "world", "world3d", "protocol", "batches", "agents", "bags"},
    # the round core: what the nodes do with a round, on the protocol dataclasses (no rclpy, no messages)
    "rounds": {"world", "world3d", "protocol", "batches", "agents"},
    # the commands and reports over the trainers (`hcrl train-*`, the tables and figures, render, bench train)
    "commands": {"options", "world", "world3d", "protocol", "batches", "agents", "bags", "training"},
    "ros": {"options", "world", "world3d", "protocol", "batches", "agents", "bags", "training", "rounds"},
    # `hcrl reproduce` drives the commands (it reads their parsers from cli.py); never the nodes
    "pipeline": {"options", "world", "protocol", "batches", "agents", "bags", "training", "cli"},
}


def _layer(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_layers(path: Path) -> set[tuple[str, int]]:
    """(layer, line) of every hcrl_ros import in the file, lazy ones inside functions included."""
    rel = path.relative_to(PACKAGE)
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ["hcrl_ros", *rel.parts[:-1]][: len(rel.parts) - node.level + 1]
                names = [".".join(base + ([node.module] if node.module else []))]
            else:
                names = [node.module or ""]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "hcrl_ros" and len(parts) > 1:
                found.add((parts[1], node.lineno))
    return found


def _modules_below_ros() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if _layer(path) == "ros":
            continue
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        names.append(".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts))
    return names


def test_each_layer_imports_only_the_layers_below_it():
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        layer = _layer(path)
        if layer not in ALLOWED:
            continue
        for imported, line in sorted(_imported_layers(path)):
            if imported != layer and imported not in ALLOWED[layer]:
                wrong.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports hcrl_ros.{imported}")
    assert not wrong, "imports against the layer order:\n" + "\n".join(wrong)


def test_every_module_below_ros_imports_without_rclpy():
    modules = _modules_below_ros()
    assert "hcrl_ros.bags.episodes" in modules and "hcrl_ros.training.offline" in modules
    blocker = (
        "import sys, importlib.abc\n"
        "class NoROS(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('rclpy', 'hcrl_msgs', 'rosidl_runtime_py', 'rosbag2_py'):\n"
        "            raise ImportError(f'{name} is made unimportable by this test')\n"
        "sys.meta_path.insert(0, NoROS())\n"
        "import importlib\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "assert 'rclpy' not in sys.modules\n"
        "print(len(sys.modules))\n"
    )
    done = subprocess.run([sys.executable, "-c", blocker], capture_output=True, text=True, timeout=240,
                          cwd=PACKAGE.parent)
    assert done.returncode == 0, done.stderr[-3000:]
