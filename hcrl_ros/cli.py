"""`hcrl`: the project's command line. Each subcommand's code is imported only when it runs, so
`hcrl eval` never loads rclpy and `hcrl run` never loads torch unless it needs it.

To add a command: decorate an `add_<name>_arguments(parser)` function below with
`@command(name, "package.module[:function]", help)`; the function named (default `main`) takes the parsed
arguments and returns the exit status.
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
    module_name, _, function = COMMANDS[args.command][0].partition(":")
    run = getattr(importlib.import_module(module_name), function or "main")
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


# ---------------------------------------------------------------------------------------------- commands
# (each engineer adds the block for their command below, one decorated function per command)


@command("eval", "hcrl_ros.training.evaluation",
         "evaluate an agent on a task split: reward, success, steps, instructions done, beside the paper's Table 2")
def add_eval_arguments(parser):
    parser.add_argument("--agent", default="near-optimal",
                        help="agent name or a comma list: random, shortest-path, near-optimal (learned agents, "
                             "e.g. hierarchical / flat, with --checkpoint once registered)")
    parser.add_argument("--split", default="test1",
                        help="train, validation, test1, test2, test3, test4, a comma list, or 'all' (default test1)")
    parser.add_argument("--episodes", type=int, default=1000, help="episodes per cell (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--world", default="original", help="original, forgiving, or 'both' (default original)")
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
    parser.add_argument("--json", action="store_true",
                        help="print JSON: one object, or {\"results\": [...]} for several cells")
    parser.add_argument("--no-progress", action="store_true", help="no progress output on stderr")


@command("train-subtask", "hcrl_ros.training.subtask_commands:train",
         "train the subtask controller: distillation then actor-critic on the 30 seen subtasks (Table 1)")
def add_train_subtask_arguments(parser):
    parser.add_argument("--out", default="runs/subtask", help="run directory (resumes from its latest.pt)")
    parser.add_argument("--distillation-iterations", type=int, default=None,
                        help="default: appendix F's 10K; one iteration = 1024 episodes x 1 step")
    parser.add_argument("--actor-critic-iterations", type=int, default=None,
                        help="default: appendix F's 10K; one iteration = 1024 episodes x --rollout-steps steps")
    parser.add_argument("--rollout-steps", type=int, default=4)
    parser.add_argument("--pool-stride", type=int, default=1, choices=(1, 2),
                        help="stride of Pool(2) (default 1: keeps the agent's position; 2: 10x10 -> 5x5)")
    parser.add_argument("--conv1-activation", default="linear", choices=("linear", "relu"),
                        help="what follows the 3-channel Conv1 (default linear: under ReLU blocks went unseen)")
    parser.add_argument("--separate-termination", action="store_true",
                        help="beta from a termination network of its own (stride 2) instead of the policy's FC1")
    parser.add_argument("--init", default=None, metavar="CHECKPOINT",
                        help="start from this subtask controller (its weights and config; iteration 0)")
    parser.add_argument("--termination-only", action="store_true",
                        help="train only the separate termination network, on the frozen policy's own episodes")
    parser.add_argument("--termination-list-share", type=float, default=0.0, metavar="SHARE",
                        help="with --termination-only: this share of the episodes are instruction lists of the "
                             "train split, subtasks chosen by the scripted Near-Optimal meta controller")
    parser.add_argument("--lr", type=float, default=None,
                        help="learning rate of both phases (default: appendix F's, 1e-3 and 1e-4)")
    parser.add_argument("--termination-list-objects-cap", type=int, default=0, metavar="N",
                        help="in those lists, at most N copies of a type beyond what the list needs "
                             "(default 0: no cap, as the meta controller's training worlds)")
    parser.add_argument("--termination-positive-weight", type=float, default=1.0, metavar="W",
                        help="weight of the terminal states in the termination loss (default 1)")
    parser.add_argument("--teacher", default=None, metavar="BANK",
                        help="distil from this teacher bank (hcrl train-teachers) instead of the subtask expert")
    parser.add_argument("--no-analogy", action="store_true", help="train without the analogy-making regularizer")
    parser.add_argument("--architecture", default="parameter_prediction", choices=("parameter_prediction", "concat"))
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, see docs/design.md §6)")


@command("train-teachers", "hcrl_ros.training.subtask_commands:train_teachers",
         "train the paper's distillation teachers: one actor-critic network per seen subtask (appendix F)")
def add_train_teachers_arguments(parser):
    parser.add_argument("--out", default="runs/teachers", help="run directory (resumes from its latest.pt)")
    parser.add_argument("--iterations", type=int, default=3000,
                        help="actor-critic iterations; one iteration = 1024 episodes x 4 steps (default 3000)")
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, see docs/design.md §6)")


@command("combine-subtask", "hcrl_ros.training.subtask_commands:combine",
         "one subtask controller from two: the actions of one, the termination signal of the other "
         "(or the average of several)")
def add_combine_subtask_arguments(parser):
    parser.add_argument("--actions", required=True, help="controller whose policy and value are kept (stride 1)")
    parser.add_argument("--termination", required=True, nargs="+", metavar="CHECKPOINT",
                        help="controller whose termination network (its own, or else its termination head, trunk "
                             "and embedding) becomes the termination network; several: their weights averaged")
    parser.add_argument("--out", required=True)
    parser.add_argument("--eval-episodes", type=int, default=300, help="validation episodes recorded in the file")


@command("eval-subtask", "hcrl_ros.training.subtask_commands:evaluate",
         "evaluate a subtask controller checkpoint: reward, success, termination accuracy beside Table 1")
def add_eval_subtask_arguments(parser):
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--set", default="seen", choices=("seen", "unseen", "validation", "all"))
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


@command("table1", "hcrl_ros.training.subtask_commands:table1",
         "Table 1: evaluate the subtask controller with and without analogy on seen and unseen subtasks")
def add_table1_arguments(parser):
    parser.add_argument("--with-analogy", default="models/subtask_controller.pt", help="checkpoint (w/ analogy)")
    parser.add_argument("--without-analogy", default="models/subtask_controller_no_analogy.pt",
                        help="checkpoint (w/o analogy)")
    parser.add_argument("--train", action="store_true",
                        help="train both variants first (into runs/table1/...), then evaluate those")
    parser.add_argument("--distillation-iterations", type=int, default=None, help="with --train")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")


@command("render", "hcrl_ros.training.render_commands", "play one episode with a batch-1 world and write an animated GIF")
def add_render_arguments(parser):
    parser.add_argument("--agent", default="near-optimal", help="agent name, as for `hcrl eval` (default near-optimal)")
    parser.add_argument("--split", default="test1", help="task split (default test1)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--world", default="original", choices=("original", "forgiving"))
    parser.add_argument("--num-instructions", type=int, default=None, metavar="K",
                        help="list length (default: the split's maximum)")
    parser.add_argument("--instructions", default=None, metavar="LIST",
                        help="a fixed instruction list instead of the split's, e.g. 'Visit cow; Pick up all milk'")
    parser.add_argument("--checkpoint", default=None, help="checkpoint file of a learned agent")
    parser.add_argument("--out", default="out/episode.gif", help="GIF to write (default out/episode.gif)")
    parser.add_argument("--png", default=None, metavar="PATH", help="also save the last frame as a PNG")
    parser.add_argument("--max-steps", type=int, default=None, metavar="N", help="stop after N steps")
    parser.add_argument("--fps", type=float, default=4.0, help="frames per second (default 4)")


@command("bench", "hcrl_ros.bench", "throughput benchmarks with same-run baselines (targets: world, nodes, recorder)")
def add_bench_arguments(parser):
    parser.add_argument("target", help="what to measure: world (batched world steps/s), nodes (lock-step rounds/s "
                                       "through the ROS nodes), recorder (messages/s the recorder node writes)")
    parser.add_argument("--seconds", type=float, default=1.0, help="least time per measured cell (default 1)")
    parser.add_argument("--batch-sizes", default="1,128,1024,8192", help="world: batch sizes (default 1,128,1024,8192)")
    parser.add_argument("--splits", default="train,test1", help="world: splits (default train,test1)")
    parser.add_argument("--rounds", type=int, default=2000,
                        help="nodes: lock-step rounds measured per configuration (default 2000)")
    parser.add_argument("--recorder", default="auto", choices=("auto", "on", "off", "both"),
                        help="nodes: with the recorder node, without, or both (auto: both when it exists)")
    parser.add_argument("--modes", default="acked,flood",
                        help="recorder: acked (a publisher that waits for acknowledgements: lossless), flood")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="recorder: pace the flood at this many msg/s (default 0: as fast as it goes)")
    parser.add_argument("--compression", default="zstd", help="recorder: zstd, lz4 or none (default zstd)")
    parser.add_argument("--keep", action="store_true", help="recorder: keep the bags (their directory is printed)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


@command("demo", "hcrl_ros.training.render_commands",
         "the Near-Optimal expert on a Test #1 instruction list: final frame, figures, and a GIF in out/")
def add_demo_arguments(parser):
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--out", default="out/demo.gif", help="GIF to write (default out/demo.gif)")
    parser.add_argument("--fps", type=float, default=6.0, help="frames per second (default 6)")


@command("bag", "hcrl_ros.bags.cli", "bag tools: info (episodes, steps, success, topics), repair")
def add_bag_arguments(parser):
    from hcrl_ros.bags.cli import add_arguments  # no rclpy, no torch

    add_arguments(parser)


@command("replay", "hcrl_ros.ros.replay",
         "republish a bag with its recorded QoS and timing (--rate X, --fast), optionally in another namespace")
def add_replay_arguments(parser):
    from hcrl_ros.ros.replay import add_arguments

    add_arguments(parser)


@command("run", "hcrl_ros.ros.run",
         "run the ROS system (env, meta controller, subtask controller, recorder with --bag) for N episodes")
def add_run_arguments(parser):
    from hcrl_ros.ros.run import add_arguments  # no rclpy import: run.py imports it only when running

    add_arguments(parser)


@command("train-meta", "hcrl_ros.training.meta_commands:train",
         "train the meta controller on a frozen subtask controller (imitation warm start, then actor-critic)")
def add_train_meta_arguments(parser):
    parser.add_argument("--out", default="runs/meta", help="run directory (resumes from its latest.pt)")
    parser.add_argument("--subtask-checkpoint", default="models/subtask_controller.pt")
    parser.add_argument("--scheme", default="hard", choices=("hard", "soft", "none"),
                        help="update scheme: hard (Algorithm 1), soft (Algorithm 2), none (no temporal abstraction)")
    parser.add_argument("--no-analogy", action="store_true")
    parser.add_argument("--imitation-iterations", type=int, default=2800,
                        help="default 2800, as the shipped hard model (the ablations: 400)")
    parser.add_argument("--actor-critic-iterations", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=1024, help="rows stepped together during imitation")
    parser.add_argument("--actor-critic-num-envs", type=int, default=256,
                        help="rows during actor-critic (default 256, each for 8 steps per update)")
    parser.add_argument("--eval-every", type=int, default=100)
    parser.add_argument("--init", default=None, help="initialise from this meta checkpoint (e.g. hard from soft)")
    parser.add_argument("--select-split", default="validation", choices=("validation", "train"),
                        help="split whose greedy success picks best.pt (default validation: 7 instructions, some unseen)")
    parser.add_argument("--imitation-world", default="original", choices=("original", "forgiving"),
                        help="world of the imitation phase (default original; the paper's curriculum: forgiving)")
    parser.add_argument("--max-objects-per-type", type=int, default=0,
                        help="training worlds: at most this many instances of a type beyond what the list needs "
                             "(default 0: no cap; evaluation worlds keep 2)")
    parser.add_argument("--curriculum-success", type=float, default=0.0,
                        help="pace the imitation lists (1, then up to 2, 3, 4 instructions) by this greedy success "
                             "rate (paper; default 0: all lengths from the start)")
    parser.add_argument("--seed", type=int, default=0)


@command("train-flat", "hcrl_ros.training.meta_commands:train_flat",
         "train the flat baseline (pre-training on single instructions, memory fine-tuning, then actor-critic)")
def add_train_flat_arguments(parser):
    parser.add_argument("--out", default="runs/flat", help="run directory (resumes from its latest.pt)")
    parser.add_argument("--pretrain-iterations", type=int, default=800, help="single instructions (default 800)")
    parser.add_argument("--imitation-world", default="original", choices=("original", "forgiving"),
                        help="world of pre-training and imitation (default original; the paper's curriculum: forgiving)")
    parser.add_argument("--max-objects-per-type", type=int, default=0,
                        help="training worlds: at most this many instances of a type beyond what the list needs "
                             "(default 0: no cap; evaluation worlds keep 2)")
    parser.add_argument("--imitation-iterations", type=int, default=1700,
                        help="lists of 1-4 instructions (default 1700; with 800, the shipped model's run)")
    parser.add_argument("--actor-critic-iterations", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--eval-every", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)


@command("ship", "hcrl_ros.training.ship:main",
         "copy a training checkpoint for models/: float16 weights, no optimizer state, training record kept")
def add_ship_arguments(parser):
    parser.add_argument("--checkpoint", required=True, help="a subtask, meta or flat controller checkpoint")
    parser.add_argument("--out", required=True)
    parser.add_argument("--subtask-checkpoint", default=None,
                        help="meta controller: the subtask controller it runs with, as recorded in the file")


@command("diagnose-meta", "hcrl_ros.training.meta_diagnosis:main",
         "where a meta controller's episodes first go wrong against the scripted one (ahead, behind, enemy, ...)")
def add_diagnose_meta_arguments(parser):
    parser.add_argument("--checkpoint", required=True, help="meta controller checkpoint")
    parser.add_argument("--subtask-checkpoint", default=None, help="default: the one recorded in the checkpoint")
    parser.add_argument("--split", default="test1")
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--world", choices=("original", "forgiving"), default="original")
    parser.add_argument("--seed", type=int, default=0)


@command("table2", "hcrl_ros.training.meta_commands:table2",
         "Table 2: the experts and each given hierarchical or flat checkpoint on every split, beside the paper")
def add_table2_arguments(parser):
    parser.add_argument("--checkpoint", action="append", metavar="ROW=PATH",
                        help="a meta (or flat) controller checkpoint and its Table 2 row, e.g. "
                             "'Hierarchical-TA-Analogy (hard)=models/meta_controller.pt' or "
                             "'Flat=models/flat_controller.pt' (repeatable)")
    parser.add_argument("--world", default="original", choices=("original", "forgiving", "both"))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--no-progress", action="store_true")


@command("figure4", "hcrl_ros.training.meta_commands:figure4",
         "Figure 4: reward, success, steps and instructions done against list length (seen and unseen), as PNG")
def add_figure4_arguments(parser):
    parser.add_argument("--checkpoint", default="models/meta_controller.pt")
    parser.add_argument("--episodes", type=int, default=2000, help="episodes per split, lengths 1-20 drawn uniformly")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="out/figure4.png")
    parser.add_argument("--no-progress", action="store_true")


@command("train-offline", "hcrl_ros.training.offline:main",
         "train from recorded bags: the subtask controller by distillation of the recorded actions, then "
         "off-policy actor-critic (V-trace) on the recorded rewards")
def add_train_offline_arguments(parser):
    parser.add_argument("--bags", nargs="+", required=True, metavar="BAG",
                        help="bag directories or .mcap files (read as a stream; broken episodes are skipped)")
    parser.add_argument("--target", default="subtask", choices=("subtask", "meta"),
                        help="what to train (default subtask; meta: not implemented yet)")
    parser.add_argument("--out", default="runs/offline", help="run directory (resumes from its latest.pt)")
    parser.add_argument("--iterations", type=int, default=2000, help="distillation iterations (default 2000)")
    parser.add_argument("--ac-iterations", type=int, default=0,
                        help="V-trace actor-critic iterations after distillation (default 0)")
    parser.add_argument("--init", default=None, metavar="CHECKPOINT", help="start from this subtask controller")
    parser.add_argument("--batch-size", type=int, default=512, help="samples per iteration (default 512)")
    parser.add_argument("--horizon", type=int, default=8, help="actor-critic window length (default 8)")
    parser.add_argument("--subtasks", default="seen", help="use steps of these subtasks: seen (default), all, ...")
    parser.add_argument("--labels", default="recomputed", choices=("recomputed", "recorded"),
                        help="termination labels: recomputed by the world's rules (default) or as recorded")
    parser.add_argument("--max-episodes", type=int, default=None, help="read at most this many episodes")
    parser.add_argument("--no-analogy", action="store_true", help="without the analogy-making regularizer")
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default 1e-3 distill, 1e-4 a-c)")
    parser.add_argument("--eval-every", type=int, default=500, help="validation every N iterations (0: never)")
    parser.add_argument("--eval-episodes", type=int, default=300)
    parser.add_argument("--log-every", type=int, default=50)
    parser.add_argument("--checkpoint-every", type=int, default=250)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, see docs/design.md §6)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")


if __name__ == "__main__":
    sys.exit(main())
