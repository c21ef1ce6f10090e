"""Make a prefix (the venv) an ament prefix that holds hcrl_ros, as colcon's ament_python build lays a
package out. `pip install -e` (a PEP 660 editable wheel) installs neither setup.py's data_files nor
launchers in setup.cfg's script_dir, so `ros2 pkg executables hcrl_ros` would find nothing; this puts:

  PREFIX/share/ament_index/resource_index/packages/hcrl_ros   the package marker, and the rest of
  PREFIX/share/hcrl_ros/{package.xml, config/*.yaml}           setup.py's data_files, linked to the checkout
                                                               (edits apply at once, like the editable code)
  PREFIX/lib/hcrl_ros/<console script>                         a link to PREFIX/bin/<console script>, where
                                                               ros2cli (`ros2 run`, `ros2 pkg executables`)
                                                               and launch look for a package's executables

    python scripts/ament_install.py PREFIX      (scripts/setup runs it after `pip install -e .`)

Idempotent: the package's own share/ and lib/ folders are made anew, so a file or script removed from
setup.py goes too. setup.py is the one list of both, for colcon and for this step.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def package_layout(root: Path = ROOT) -> tuple[str, list[tuple[str, list[str]]], list[str]]:
    """(name, data_files, console script names) as root/setup.py declares them (setup.py read, not run)."""
    import setuptools  # noqa: F401  (first: distutils is setuptools' own)
    from distutils.core import run_setup

    with contextlib.chdir(root):
        dist = run_setup("setup.py", stop_after="init")
    scripts = [spec.split("=", 1)[0].strip() for spec in dist.entry_points.get("console_scripts", [])]
    return dist.get_name(), [(dest, list(files)) for dest, files in dist.data_files], scripts


def install(prefix: Path, root: Path = ROOT) -> list[Path]:
    """Install hcrl_ros's ament resources into `prefix` (see the module docstring); returns what it made.
    SystemExit with one line when a console script is missing from prefix/bin (pip install -e not run)."""
    name, data_files, scripts = package_layout(root)
    bin_dir, lib_dir = prefix / "bin", prefix / "lib" / name
    missing = [s for s in scripts if not os.access(bin_dir / s, os.X_OK)]
    if missing:
        raise SystemExit(f"ament_install: no {', '.join(missing)} in {bin_dir}: "
                         f"install {name} there first (pip install -e {root})")
    for own in (prefix / "share" / name, lib_dir):
        if own.is_symlink() or own.is_file():
            own.unlink()
        shutil.rmtree(own, ignore_errors=True)
    made = []
    for dest, files in data_files:
        (prefix / dest).mkdir(parents=True, exist_ok=True)
        for file in files:
            link = prefix / dest / Path(file).name
            link.unlink(missing_ok=True)  # the marker's folder is shared with every other package
            link.symlink_to(root / file)
            made.append(link)
    lib_dir.mkdir(parents=True)
    for script in scripts:
        link = lib_dir / script
        link.symlink_to(os.path.relpath(bin_dir / script, lib_dir))
        made.append(link)
    return made


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python scripts/ament_install.py PREFIX", file=sys.stderr)
        return 2
    made = install(Path(argv[0]).absolute())
    print(f"ament_install: {len(made)} entries: " + ", ".join(str(p) for p in made))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
