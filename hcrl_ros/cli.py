"""`hcrl`: the project's command line. Each subcommand's code is imported only when it runs, so
`hcrl eval` never loads rclpy and `hcrl run` never loads torch unless it needs it.

To add a command: write `add_<name>_arguments(parser)` in this file's COMMANDS table entry and a
`main(args) -> int` function in the module named there.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module with `main(args)`, help line, function that adds the command's arguments)
COMMANDS: dict[str, tuple[str, str, callable]] = {}


def command(name: str, module: str, help: str):
    def register(add_arguments):
        COMMANDS[name] = (module, help, add_arguments)
        return add_arguments
    return register


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hcrl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, help_text, add_arguments) in COMMANDS.items():
        add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(module.main(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


# ---------------------------------------------------------------------------------------------- commands
# (each engineer adds the block for their command below, one decorated function per command)


if __name__ == "__main__":
    sys.exit(main())
