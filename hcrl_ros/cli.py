"""`hcrl`: the project's command line: train and evaluate the subtask and meta controllers (and the flat
baseline) beside the paper's tables, run the ROS system, record, inspect and replay its bags.

A command's code is imported only when that command is used (run, or asked for its `--help`), so `hcrl
--help` and `hcrl eval` never load rclpy and the trainers' `--help` never loads torch.

To add a command: its name, code and help line in hcrl_ros/command_table.py, and a function below that adds
its arguments, decorated with `@arguments(name)`. A trainer's flags are generated from its options dataclass
(`hcrl_ros/training/run_options.py`, by `hcrl_ros.options`): declare a knob there, once.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from hcrl_ros.command_table import COMMANDS, INFERENCE_COMMANDS
from hcrl_ros.options import WORLDS, WORLDS_2D

# name -> the function that adds the command's arguments to its parser
ARGUMENTS: dict[str, callable] = {}


def arguments(name: str):
    def register(add_arguments):
        ARGUMENTS[name] = add_arguments
        return add_arguments
    return register


def _add_command_arguments(name: str, parser: argparse.ArgumentParser) -> None:
    ARGUMENTS[name](parser)
    if name in INFERENCE_COMMANDS:
        from hcrl_ros.precision import PRECISIONS
        parser.add_argument(
            "--precision", default="auto", choices=PRECISIONS,
            help="float precision of the networks (default auto: bf16 autocast only where the CPU runs "
                 "bf16 natively, else fp32; docs/design.md §6)")
        _add_options(parser, "RunOptions", only=("device",))


def _refused_device(args) -> str | None:
    """Why the command's --device (with its --precision) cannot be used on this machine (one line), or None.
    An inference command's device and precision are kept resolved in `args` (e.g. 'cuda:0' and 'fp32' for
    auto: the bf16 autocast is the CPU's); a trainer resolves and prints its own. An evaluation of the experts
    alone (no --checkpoint; `hcrl demo`) runs no network: its device is left alone, and torch unloaded."""
    if getattr(args, "device", None) is None or args.command == "demo" or getattr(args, "checkpoint", "") is None:
        return None
    from hcrl_ros.device import resolve_device
    from hcrl_ros.precision import resolve_precision
    try:
        device, _ = resolve_device(args.device)
        precision = resolve_precision(getattr(args, "precision", "auto"), device.type)
    except ValueError as err:
        return str(err)
    if args.command in INFERENCE_COMMANDS:
        args.device, args.precision = str(device), precision
    return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or, with `only`, one whose other commands have no arguments yet (what
    `main` uses: adding a command's arguments may import its module)."""
    # The docstring's first paragraph, however it is wrapped (its first line alone ended mid-sentence).
    parser = argparse.ArgumentParser(prog="hcrl", description=" ".join(__doc__.split("\n\n")[0].split()))
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or name == only:
            _add_command_arguments(name, command_parser)
    return parser


def command_parser(name: str) -> argparse.ArgumentParser:
    """The parser of `hcrl NAME` alone, as `hcrl NAME` parses and prints its --help."""
    help_text = COMMANDS[name][1]
    parser = argparse.ArgumentParser(prog=f"hcrl {name}", description=help_text)
    _add_command_arguments(name, parser)
    return parser


def command_flags(name: str) -> dict[str, bool]:
    """{flag: takes a value} of `hcrl NAME` (command_table.COMMAND_FLAGS names this function)."""
    return {flag: action.nargs != 0 for action in command_parser(name)._actions for flag in action.option_strings}


def _command_in(argv: list[str]) -> str | None:
    """The command named on the command line: its first word that is not an option."""
    return next((word for word in argv if not word.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    name = _command_in(argv)
    # No command (`hcrl --help`) or an unknown one: no command's arguments are needed.
    args = build_parser(only=name if name in COMMANDS else "").parse_args(argv)
    # One OpenMP thread per process unless the environment says otherwise (docs/design.md §6): with torch's
    # default of one per core, `hcrl eval` ran 5.6x slower on a 2-core machine (spin-waiting threads).
    # Trainers set their own count (--threads); results do not depend on it.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    refused = _refused_device(args)
    if refused:
        print(f"hcrl {args.command}: {refused}", file=sys.stderr)
        return 2
    module_name, _, function = COMMANDS[args.command][0].partition(":")
    run = getattr(importlib.import_module(module_name), function or "main")
    try:
        if args.command in INFERENCE_COMMANDS:
            from hcrl_ros.precision import autocast
            with autocast(args.precision):
                return int(run(args) or 0)
        return int(run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _add_options(parser, options_class: str, only=None):
    """Add the flags of a dataclass of hcrl_ros.training.run_options (all, or those named in `only`)."""
    from hcrl_ros.options import add_arguments
    from hcrl_ros.training import run_options

    add_arguments(parser, getattr(run_options, options_class), only=only)


# ---------------------------------------------------------------------------------------------- commands
# (one decorated function per command of hcrl_ros/command_table.py, in its order)


@arguments("eval")
def add_eval_arguments(parser):
    parser.add_argument("--agent", default="near-optimal",
                        help="agent name or a comma list: random, shortest-path, near-optimal (learned agents, "
                             "e.g. hierarchical / flat, with --checkpoint once registered)")
    parser.add_argument("--split", default="test1",
                        help="train, validation, test1, test2, test3, test4, a comma list, or 'all' (default test1)")
    parser.add_argument("--episodes", type=int, default=1000, help="episodes per cell (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--world", default="original", choices=(*WORLDS, "both"),
                        help="original, forgiving, 'both' (the two 2D worlds), or 3d (the 3D block world's experts "
                             "on its splits train, test1, test2; docs/design.md §8). Default original")
    parser.add_argument("--num-instructions", default=None, metavar="K",
                        help="list length K, a range A-B or a comma list, drawn uniformly "
                             "(default: the split's maximum, Table 8, as in the paper)")
    parser.add_argument("--checkpoint", default=None, help="checkpoint file of a learned agent")
    parser.add_argument("--subtask-checkpoint", default=None,
                        help="hierarchical: run the meta controller over this subtask controller instead of the one "
                             "recorded in its checkpoint")
    parser.add_argument("--batch-size", type=int, default=1000,
                        help="most episodes run in parallel (default 1000); results depend on it, like the seed")
    parser.add_argument("--by-length", action="store_true", help="also break results down by list length (Figure 4)")
    parser.add_argument("--reward-parts", action="store_true",
                        help="also split each cell's mean reward into its parts: steps, water, enemies transformed, "
                             "lists done")
    parser.add_argument("--json", action="store_true",
                        help="print JSON: one object, or {\"results\": [...]} for several cells")
    parser.add_argument("--no-progress", action="store_true", help="no progress output on stderr")


@arguments("train-subtask")
def add_train_subtask_arguments(parser):
    _add_options(parser, "SubtaskRunOptions")


@arguments("train-teachers")
def add_train_teachers_arguments(parser):
    _add_options(parser, "TeacherRunOptions")


@arguments("combine-subtask")
def add_combine_subtask_arguments(parser):
    parser.add_argument("--actions", required=True, help="controller whose policy and value are kept (stride 1)")
    parser.add_argument("--termination", required=True, nargs="+", metavar="CHECKPOINT",
                        help="controller whose termination network (its own, or else its termination head, trunk "
                             "and embedding) becomes the termination network; several: their weights averaged")
    parser.add_argument("--out", required=True)
    parser.add_argument("--eval-episodes", type=int, default=300,
                        help="validation episodes recorded in the file (0: none)")


@arguments("eval-subtask")
def add_eval_subtask_arguments(parser):
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--set", default="seen", choices=("seen", "unseen", "validation", "all", "table4_train",
                                                          "table4_unseen", "table4_all"),
                        help="subtask set (table4_*: a controller of `hcrl train-subtask --table4`)")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--per-subtask", action="store_true",
                        help="also break the figures down by subtask, with false alarms and missed ends")
    parser.add_argument("--action-quality", action="store_true",
                        help="also the policy's probability on the expert's optimal actions and on moves into blocks")
    parser.add_argument("--lists", default=None, metavar="SPLIT",
                        help="instead: the termination signal in instruction lists of SPLIT (e.g. test4), the "
                             "scripted Near-Optimal meta controller choosing the subtasks: missed ends, false alarms")
    parser.add_argument("--json", action="store_true")


@arguments("table1")
def add_table1_arguments(parser):
    parser.add_argument("--with-analogy", default="models/subtask_controller.pt", help="checkpoint (w/ analogy)")
    parser.add_argument("--without-analogy", default="models/subtask_controller_no_analogy.pt",
                        help="checkpoint (w/o analogy)")
    parser.add_argument("--train", action="store_true",
                        help="train both variants first (into runs/table1/...), then evaluate those")
    _add_options(parser, "SubtaskRunOptions", only=("distillation_iterations",))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")


@arguments("table4")
def add_table4_arguments(parser):
    parser.add_argument("--with-analogy", default="models/subtask_controller_table4.pt",
                        help="checkpoint (w/ analogy; hcrl train-subtask --table4)")
    parser.add_argument("--without-analogy", default="models/subtask_controller_table4_no_analogy.pt",
                        help="checkpoint (w/o analogy; hcrl train-subtask --table4 --no-analogy)")
    parser.add_argument("--episodes", type=int, default=1000, help="episodes per column and agent")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")


@arguments("render")
def add_render_arguments(parser):
    parser.add_argument("--bag", default=None, metavar="DIR",
                        help="draw a recorded episode of this bag (directory or .mcap) from its observations "
                             "instead of playing one (the agent and world flags are then not used)")
    parser.add_argument("--episode", type=int, default=None, metavar="N",
                        help="with --bag: the episode number to draw (default 0)")
    parser.add_argument("--agent", default="near-optimal", help="agent name, as for `hcrl eval` (default near-optimal)")
    parser.add_argument("--split", default="test1", help="task split (default test1)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--world", default="original", choices=WORLDS,
                        help="the 2D world (original or forgiving) or the 3D block world (docs/design.md §8: "
                             "first-person image, top-down view and list; experts only)")
    parser.add_argument("--num-instructions", type=int, default=None, metavar="K",
                        help="list length (default: the split's maximum)")
    parser.add_argument("--instructions", default=None, metavar="LIST",
                        help="a fixed instruction list instead of the split's, e.g. 'Visit cow; Pick up all milk'")
    parser.add_argument("--checkpoint", default=None, help="checkpoint file of a learned agent")
    parser.add_argument("--out", default="out/episode.gif", help="GIF to write (default out/episode.gif)")
    parser.add_argument("--png", default=None, metavar="PATH", help="also save the last frame as a PNG")
    parser.add_argument("--max-steps", type=int, default=None, metavar="N", help="stop after N steps")
    parser.add_argument("--fps", type=float, default=4.0, help="frames per second (default 4)")


@arguments("bench")
def add_bench_arguments(parser):
    parser.add_argument("target", help="what to measure: world (batched world steps/s), nodes (lock-step rounds/s "
                                       "through the ROS nodes), recorder (messages/s the recorder node writes), "
                                       "train (each trainer's samples/s per precision beside its bare network's)")
    parser.add_argument("--seconds", type=float, default=1.0, help="least time per measured cell (default 1)")
    parser.add_argument("--batch-sizes", default=None,
                        help="world: batch sizes (default 1,128,1024,8192; with --world 3d: 256); nodes: environment "
                             "steps/s at each of these env batch sizes (e.g. 1,64; must include 1) and the ratio of "
                             "the largest to 1, instead of the rounds benchmark (recorder off unless --recorder on)")
    parser.add_argument("--world", default="original", choices=WORLDS,
                        help="world: original or forgiving, the 2D grid world; 3d, the 3D block world (docs/design.md "
                             "§8; default original)")
    parser.add_argument("--splits", default="train,test1", help="world: splits (default train,test1; 3D: train, test1, test2)")
    parser.add_argument("--rounds", type=int, default=2000,
                        help="nodes: lock-step rounds measured per configuration (default 2000)")
    parser.add_argument("--recorder", default="auto", choices=("auto", "on", "off", "both"),
                        help="nodes: with the recorder node, without, or both (auto: both when it exists)")
    parser.add_argument("--agents", default="experts,learned",
                        help="nodes: the experts (scripted meta, subtask expert), the shipped learned agent, or both")
    parser.add_argument("--modes", default="acked,flood",
                        help="recorder: acked (a publisher that waits for acknowledgements: lossless), flood")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="recorder: pace the flood at this many msg/s (default 0: as fast as it goes)")
    parser.add_argument("--compression", default="zstd", help="recorder: zstd, lz4 or none (default zstd)")
    parser.add_argument("--keep", action="store_true", help="recorder: keep the bags (their directory is printed)")
    parser.add_argument("--trainers", default="all",
                        help="train: comma-separated subset of subtask_distillation, subtask_actor_critic, "
                             "meta_imitation, meta_actor_critic, flat (default all)")
    parser.add_argument("--precisions", default="fp32,bf16", help="train: precisions to time (default fp32,bf16)")
    parser.add_argument("--batch", type=int, default=256, help="train: rows per update (default 256)")
    parser.add_argument("--iterations", type=int, default=6,
                        help="train: iterations per trainer cell, the first not timed (default 6)")
    parser.add_argument("--device", default="cpu",
                        help="train: with --check, the device (auto, cuda, cuda:N) each trainer also runs on, beside "
                             "the CPU (default cpu: the CPU alone)")
    parser.add_argument("--check", action="store_true",
                        help="train: a device check: each trainer a few iterations on --device and on the CPU from "
                             "one seed, samples/s on each and how far apart the trained weights are")
    parser.add_argument("--threads", default="",
                        help="train: also compare torch threads per trainer, e.g. 1,2,all, with as many one-thread "
                             "trainers side by side as the machine has cores: samples/s per machine (default: off)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


@arguments("demo")
def add_demo_arguments(parser):
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--out", default="out/demo.gif", help="GIF to write (default out/demo.gif)")
    parser.add_argument("--fps", type=float, default=6.0, help="frames per second (default 6)")


@arguments("bag")
def add_bag_arguments(parser):
    from hcrl_ros.bags.cli import add_arguments  # no rclpy, no torch

    add_arguments(parser)


@arguments("replay")
def add_replay_arguments(parser):
    from hcrl_ros.ros.replay import add_arguments

    add_arguments(parser)


@arguments("run")
def add_run_arguments(parser):
    from hcrl_ros.ros.run import add_arguments  # no rclpy import: run.py imports it only when running

    add_arguments(parser)


@arguments("soak")
def add_soak_arguments(parser):
    from hcrl_ros.ros.soak import add_arguments  # no rclpy import: soak.py imports it only when running

    add_arguments(parser)


@arguments("send")
def add_send_arguments(parser):
    from hcrl_ros.ros.send import add_arguments  # no rclpy import: send.py imports it only when running

    add_arguments(parser)


@arguments("train-meta")
def add_train_meta_arguments(parser):
    _add_options(parser, "MetaRunOptions")


@arguments("train-flat")
def add_train_flat_arguments(parser):
    _add_options(parser, "FlatRunOptions")


@arguments("ship")
def add_ship_arguments(parser):
    parser.add_argument("--checkpoint", required=True, help="a subtask, meta or flat controller checkpoint")
    parser.add_argument("--out", required=True)
    parser.add_argument("--subtask-checkpoint", default=None,
                        help="meta controller: the subtask controller it runs with, as recorded in the file")


@arguments("diagnose-meta")
def add_diagnose_meta_arguments(parser):
    parser.add_argument("--checkpoint", required=True, help="meta controller checkpoint")
    parser.add_argument("--subtask-checkpoint", default=None, help="default: the one recorded in the checkpoint")
    parser.add_argument("--split", default="test1")
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--world", choices=WORLDS_2D, default="original")
    parser.add_argument("--seed", type=int, default=0)


@arguments("table2")
def add_table2_arguments(parser):
    parser.add_argument("--checkpoint", action="append", metavar="ROW=PATH",
                        help="a meta (or flat) controller checkpoint and its Table 2 row, e.g. "
                             "'Hierarchical-TA-Analogy (hard)=models/meta_controller.pt' or "
                             "'Flat=models/flat_controller.pt' (repeatable)")
    parser.add_argument("--world", default="original", choices=(*WORLDS_2D, "both"))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--no-progress", action="store_true")


@arguments("table3")
def add_table3_arguments(parser):
    parser.add_argument("--episodes", type=int, default=1000, help="episodes a cell (default 1000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")


@arguments("figure4")
def add_figure4_arguments(parser):
    parser.add_argument("--checkpoint", default="models/meta_controller_ac.pt")
    parser.add_argument("--lengths", default="1,5,10,15,20,30,40,50",
                        help="list lengths, each a point (K, A-B or a comma list; 1..50)")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per length and split (default 100)")
    parser.add_argument("--no-expert", action="store_true", help="leave out the Near-Optimal expert's curves")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="out/figure4.png")
    parser.add_argument("--no-progress", action="store_true")


@arguments("figure7")
def add_figure7_arguments(parser):
    parser.add_argument("--checkpoint", default="models/subtask_controller.pt", help="a subtask controller")
    parser.add_argument("--subtasks", default=None,
                        help="e.g. 'Visit cow; Pick up pig' (default: 2 seen and 2 unseen ones whose target is on "
                             "the map)")
    parser.add_argument("--seed", type=int, default=0, help="the map: a generated Test #1 episode (default 0)")
    parser.add_argument("--out", default="out/figure7.png")


@arguments("train-offline")
def add_train_offline_arguments(parser):
    parser.add_argument("--bags", nargs="+", required=True, metavar="BAG",
                        help="bag directories or .mcap files (read as a stream; broken episodes are skipped)")
    _add_options(parser, "OfflineOptions")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")


@arguments("reproduce")
def add_reproduce_arguments(parser):
    from hcrl_ros.pipeline.reproduce import add_arguments  # standard library only until it runs

    add_arguments(parser)


if __name__ == "__main__":
    sys.exit(main())
