"""The layers import one way (docs/design.md §1): world -> protocol -> agents / bags -> training -> commands /
ros, no two modules of hcrl_ros import each other (directly or round a circle), and nothing below ros/ needs
rclpy or the message package."""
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
    "precision": set(),  # --precision / the nodes' precision parameter (standard library; torch when it runs)
    "device": set(),  # --device: where the networks run (standard library; torch when a device is resolved)
    "command_table": set(),  # the commands' names, code and help lines (no imports at all)
    "processes": set(),  # stop signals and children that die with their parent (standard library only)
    "world": set(),
    "world3d": {"world"},  # the 3D block world: shares the 2D world's rewards and StepInfo
    "protocol": {"world"},
    "batches": set(),  # the batch messages' arrays (NumPy only)
    "agents": {"world", "protocol"},
    "bags": {"world", "protocol", "batches"},
    "training": {"options", "precision", "device", "world", "world3d", "protocol", "batches", "agents", "bags"},
    # the round core: what the nodes do with a round, on the protocol dataclasses (no rclpy, no messages)
    "rounds": {"precision", "device", "world", "world3d", "protocol", "batches", "agents"},
    # the commands and reports over the trainers (`hcrl train-*`, the tables and figures, render, bench train)
    "commands": {"options", "precision", "device", "world", "world3d", "protocol", "batches", "agents", "bags",
                 "training"},
    "ros": {"options", "precision", "device", "processes", "world", "world3d", "protocol", "batches", "agents", "bags",
            "training", "rounds"},
    # `hcrl reproduce` drives the commands as subprocesses (their flags through the command table); never the
    # nodes
    "pipeline": {"options", "command_table", "processes", "world", "protocol", "batches", "agents", "bags",
                 "training"},
}

def _layer(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    return ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)


MODULES = {_module_name(path): path for path in PACKAGE.rglob("*.py")}


def _imported_modules(path: Path) -> list[tuple[str, int]]:
    """(dotted name, line) of every import in the file, lazy ones inside functions included: the module each
    one loads (`from hcrl_ros.training import paper_results` the submodule, `from hcrl_ros.bags import
    iter_episodes` the package)."""
    rel = path.relative_to(PACKAGE)
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ["hcrl_ros", *rel.parts[:-1]][: len(rel.parts) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found += [(f"{module}.{a.name}" if f"{module}.{a.name}" in MODULES else module, node.lineno)
                      for a in node.names]
    return found


def _imported_layers(path: Path) -> set[tuple[str, int]]:
    """(layer, line) of every hcrl_ros import in the file, lazy ones inside functions included."""
    found = set()
    for name, line in _imported_modules(path):
        parts = name.split(".")
        if parts[0] == "hcrl_ros" and len(parts) > 1:
            found.add((parts[1], line))
    return found


def _import_graph() -> dict[str, dict[str, int]]:
    """{module of hcrl_ros: {module of hcrl_ros it imports: the first line}}. The parent packages that
    importing a submodule runs first are no edges: a package may import its own submodules, and those may
    import each other, while the package is still being imported."""
    graph = {}
    for name, path in MODULES.items():
        imports = graph.setdefault(name, {})
        for imported, line in _imported_modules(path):
            if imported in MODULES and imported != name:
                imports.setdefault(imported, line)
    return graph


def _circles(graph: dict[str, dict[str, int]]) -> list[set[str]]:
    """The sets of modules that import each other round a circle (strongly connected, more than one)."""
    order, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(module):
        order[module] = low[module] = len(order)
        stack.append(module)
        on_stack.add(module)
        for imported in graph[module]:
            if imported not in order:
                visit(imported)
                low[module] = min(low[module], low[imported])
            elif imported in on_stack:
                low[module] = min(low[module], order[imported])
        if low[module] == order[module]:
            members = set()
            while module not in members:
                members.add(stack.pop())
            on_stack.difference_update(members)
            if len(members) > 1:
                circles.append(members)

    for module in sorted(graph):
        if module not in order:
            visit(module)
    return circles


def _modules_below_ros() -> list[str]:
    return sorted(name for name, path in MODULES.items() if _layer(path) != "ros")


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


def test_no_import_circle():
    graph = _import_graph()
    assert "hcrl_ros.training.paper_results" in graph["hcrl_ros.training.evaluation"]  # `from . import x`
    assert "hcrl_ros.pipeline.reproduce" in graph["hcrl_ros.cli"]  # an import inside a function
    wrong = []
    for members in _circles(graph):
        edges = [f"  {MODULES[a].relative_to(PACKAGE.parent)}:{line} imports {b}" for a in sorted(members)
                 for b, line in sorted(graph[a].items()) if b in members]
        wrong.append(", ".join(sorted(members)) + ":\n" + "\n".join(edges))
    assert not wrong, "modules that import each other (lazy imports included):\n" + "\n".join(wrong)


def test_the_circle_check_finds_circles_and_only_those():
    assert _circles({"a": {"b": 1}, "b": {"c": 3}, "c": {"a": 7}, "d": {"a": 2}}) == [{"a", "b", "c"}]
    assert _circles({"a": {"b": 1, "c": 2}, "b": {"c": 1}, "c": {}}) == []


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
