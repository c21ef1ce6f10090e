"""The `hcrl` commands: each one's code and help line, in the order `hcrl --help` lists them.

No imports, so that what needs the commands' names (cli.py, the pipeline checking a phase's command) reads
them without loading anything. A command's code is "package.module[:function]" (default `main`): the
function takes the parsed arguments and returns the exit status. Its flags are added by the function
registered for it in cli.py (`@arguments(name)`).
"""

COMMANDS: dict[str, tuple[str, str]] = {
    "eval": ("hcrl_ros.training.evaluation",
        "evaluate an agent on a task split: reward, success, steps, instructions done, beside the paper's Table 2"),
    "train-subtask": ("hcrl_ros.commands.subtask_commands:train",
        "train the subtask controller: distillation then actor-critic on the 30 seen subtasks (Table 1)"),
    "train-teachers": ("hcrl_ros.commands.subtask_commands:train_teachers",
        "train the paper's distillation teachers: one actor-critic network per seen subtask (appendix F)"),
    "combine-subtask": ("hcrl_ros.commands.subtask_commands:combine",
        "one subtask controller from two: the actions of one, the termination signal of the other "
        "(or the average of several)"),
    "eval-subtask": ("hcrl_ros.commands.subtask_commands:evaluate",
        "evaluate a subtask controller checkpoint: reward, success, termination accuracy beside Table 1"),
    "table1": ("hcrl_ros.commands.subtask_commands:table1",
        "Table 1: evaluate the subtask controller with and without analogy on seen and unseen subtasks"),
    "table4": ("hcrl_ros.commands.subtask_commands:table4",
        "Table 4 (appendix B): the `interact` controllers with and without analogy on their Train and Unseen "
        "subtasks"),
    "render": ("hcrl_ros.commands.render_commands",
        "play one episode with a batch-1 world (or draw one recorded in a bag: --bag) and write an animated GIF"),
    "bench": ("hcrl_ros.bench",
        "throughput benchmarks with same-run baselines (targets: world, nodes, recorder, train)"),
    "demo": ("hcrl_ros.commands.render_commands",
        "the Near-Optimal expert on a Test #1 instruction list: final frame, figures, and a GIF in out/"),
    "bag": ("hcrl_ros.bags.cli",
        "bag tools: info (episodes, steps, success, topics), repair"),
    "replay": ("hcrl_ros.ros.replay",
        "republish a bag with its recorded QoS and timing (--rate X, --fast), optionally in another namespace, "
        "--loop until Ctrl-C, with the recorded time on /clock (--clock HZ)"),
    "run": ("hcrl_ros.ros.run",
        "run the ROS system (env, meta controller, subtask controller, recorder with --bag) for N episodes"),
    "soak": ("hcrl_ros.ros.soak",
        "soak test: N episodes through the nodes and the recorder, each kind of node killed and restarted once, "
        "then every recorded episode checked with rosbags"),
    "send": ("hcrl_ros.ros.send",
        "give the agent a task: one episode with an instruction list through the env node's action, "
        "feedback every step"),
    "train-meta": ("hcrl_ros.commands.meta_commands:train",
        "train the meta controller on a frozen subtask controller (imitation warm start, then actor-critic)"),
    "train-flat": ("hcrl_ros.commands.meta_commands:train_flat",
        "train the flat baseline (pre-training on single instructions, memory fine-tuning, then actor-critic)"),
    "ship": ("hcrl_ros.training.ship:main",
        "copy a training checkpoint for models/: float16 weights, no optimizer state, training record kept"),
    "diagnose-meta": ("hcrl_ros.training.meta_diagnosis:main",
        "where a meta controller's episodes first go wrong against the scripted one (ahead, behind, enemy, ...)"),
    "table2": ("hcrl_ros.commands.meta_commands:table2",
        "Table 2: the experts and each given hierarchical or flat checkpoint on every split, beside the paper"),
    "table3": ("hcrl_ros.commands.table3:main",
        "Table 3: the 3D block world's Shortest-Path and Near-Optimal experts on its splits, beside the paper"),
    "figure4": ("hcrl_ros.commands.meta_commands:figure4",
        "Figure 4: reward, success, steps and instructions done against list length (seen and unseen), as PNG"),
    "figure7": ("hcrl_ros.commands.figure7:main",
        "Figure 7 (appendix A): the subtask controller's value for every agent position on a map, for seen and "
        "unseen subtasks, as PNG"),
    "train-offline": ("hcrl_ros.training.offline:main",
        "train from recorded bags: the subtask controller by distillation of the recorded actions, then "
        "off-policy actor-critic (V-trace) on the recorded rewards"),
    "reproduce": ("hcrl_ros.pipeline.reproduce",
        "the declared pipeline (pipelines/reproduce.toml) from nothing to every shipped model and table: "
        "resumable, skips what is done, several seeds, a report; on Ray with --workers / --ray-address"),
}

# Commands that run trained networks without training them: `--precision`, the trainers' rule (auto: bf16 only
# on a CPU with native bf16; hcrl_ros/precision.py), applied to the whole command, and `--device`, where the
# networks run (the trainers' RunOptions field; hcrl_ros/device.py).
INFERENCE_COMMANDS = ("eval", "eval-subtask", "table1", "table4", "table2", "figure4", "diagnose-meta", "render",
                      "demo")

# The function, as "module:function", that gives the flags of `hcrl NAME` as {flag: takes a value}: cli.py
# builds the parsers, and the pipeline checks a phase's flags through this name without importing cli.py.
COMMAND_FLAGS = "hcrl_ros.cli:command_flags"
