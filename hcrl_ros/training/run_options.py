"""How each trainer's run is carried out: one dataclass per trainer, and the command-line flags of its `hcrl`
command generated from it (`hcrl_ros.options`). Each default is declared here once.

The method's hyperparameters are not here: appendix F's and ours are `SubtaskTrainingConfig` (and the network
configs) in `hcrl_ros/agents/config.py` for the subtask controller and its teachers, and `MetaTrainingConfig`
in `hcrl_ros/training/meta.py` for the meta controller and the flat baseline.

This module imports no torch, so `hcrl <command> --help` stays light.
"""
from __future__ import annotations

from dataclasses import dataclass

from hcrl_ros.device import DEVICES
from hcrl_ros.options import option
from hcrl_ros.precision import PRECISIONS

OFFLINE_CONTROLLERS = ("subtask", "meta")


@dataclass(kw_only=True)
class RunOptions:
    """What every trainer's run has. Each trainer sets the defaults that have no common value."""
    out_dir: str = option(help="run directory (resumes from its latest.pt)", flag="--out")
    seed: int = option(0, "seed")
    eval_every: int = option(help="iterations between evaluations (the one that picks best.pt; 0: never)")
    eval_episodes: int = option(help="episodes per evaluation")
    checkpoint_every: int = option(help="iterations between resumable checkpoints (latest.pt)")
    threads: int = option(1, "torch threads")
    precision: str = option("auto", "float precision of the networks: auto = bf16 autocast only where the CPU "
                                    "runs bf16 natively (AMX / AVX512_BF16), else fp32 (docs/design.md §6)",
                            choices=PRECISIONS)
    device: str = option("auto", f"where the networks run: {DEVICES}")
    log: bool = option(True, "no periodic status line and no TensorBoard (RUN/tb)")
    log_every: int = option(20, "iterations between status lines")


@dataclass(kw_only=True)
class ConvTrunkOptions:
    """The shape of a new run's conv trunk (`ConvTrunkConfig`) where it differs from older checkpoints'."""
    pool_stride: int = option(1, "stride of Pool(2): 1 keeps the agent's position, 2 halves the map",
                              choices=(1, 2))
    conv1_activation: str = option("linear", "what follows the 3-channel Conv1 (under ReLU blocks went unseen)",
                                   choices=("linear", "relu"))


@dataclass(kw_only=True)
class SubtaskRunOptions(ConvTrunkOptions, RunOptions):
    """`hcrl train-subtask`: distillation, then actor-critic, of the subtask controller."""
    out_dir: str = "runs/subtask"
    distillation_iterations: int | None = option(
        None, "distillation iterations (default: appendix F's 10K); one = --num-envs episodes x 1 step")
    actor_critic_iterations: int | None = option(
        None, "actor-critic iterations (default: appendix F's 10K); one = --num-envs episodes x --rollout-steps")
    num_envs: int = option(1024, "episodes stepped in parallel (many envs x few steps decorrelate a batch)")
    distillation_rollout_steps: int = option(1, "steps per env per distillation update")
    rollout_steps: int = option(4, "steps per env per actor-critic update (A2C's n-step horizon)")
    eval_every: int = 250
    eval_episodes: int = 300
    checkpoint_every: int = 100
    analogy: bool = option(True, "train without the analogy-making regularizer")
    analogy_pretrain_steps: int = option(1500, "steps fitting the embedding to L_AM alone first (ours)")
    architecture: str = option("parameter_prediction", "network: the paper's, or its 'Concat' baseline",
                               choices=("parameter_prediction", "concat"))
    separate_termination: bool = option(
        False, "beta from a termination network of its own (stride 2) instead of the policy's FC1")
    init_checkpoint: str | None = option(
        None, "start from this subtask controller (its weights and config; iteration 0)", flag="--init",
        metavar="CHECKPOINT")
    termination_only: bool = option(
        False, "train only the separate termination network, on the frozen policy's own episodes")
    termination_list_share: float = option(
        0.0, "with --termination-only: this share of the episodes are instruction lists of the train split, "
             "subtasks chosen by the scripted Near-Optimal meta controller", metavar="SHARE")
    actor_critic_list_share: float = option(
        0.0, "in actor-critic, this share of the rows are instruction lists of the train split, each subtask the "
             "scripted Near-Optimal meta controller asks an episode (the single-subtask batch is that much smaller "
             "throughout)", metavar="SHARE")
    max_block_density: float | None = option(
        None, "upper end of the share of cells that are blocks in the training worlds, drawn per world from 0 "
              "to it (default: appendix F's 0.1; validation keeps 0.1): more worlds whose way goes round a block",
        metavar="SHARE")
    termination_positive_weight: float = option(
        1.0, "weight of the terminal states in the termination loss (a missed end stalls a hard meta "
             "controller, a false alarm only makes it decide again)", metavar="W")
    teacher_checkpoint: str | None = option(
        None, "distil from this teacher bank (hcrl train-teachers) instead of the subtask expert", flag="--teacher",
        metavar="BANK")
    lr: float | None = option(None, "learning rate of both phases (default: appendix F's, 1e-3 and 1e-4)")
    optimizer: str = option("adam", "optimizer (ours: adam; appendix F's: rmsprop)", choices=("adam", "rmsprop"))
    teacher_action_prob: float = option(
        0.5, "distillation's behaviour policy: the teacher's action on this share of steps and a random one on "
             "as many, decayed to 0 over --teacher-action-iterations (ours)")
    teacher_action_iterations: int = option(2000, "iterations over which --teacher-action-prob decays to 0")
    table4: bool = option(
        False, "appendix B / Table 4's task set: a fourth verb `interact` (pick up for group A, transform for group "
               "B), seen on half of each group's objects; analogy only within each group")

    def __post_init__(self):
        if not 0.0 <= self.termination_list_share < 1.0:
            raise ValueError(f"termination_list_share must be in [0, 1), got {self.termination_list_share}")
        if self.termination_list_share and not self.termination_only:
            raise ValueError("termination_list_share applies to termination_only runs (the policy is frozen there)")
        if not 0.0 <= self.actor_critic_list_share < 1.0:
            raise ValueError(f"actor_critic_list_share must be in [0, 1), got {self.actor_critic_list_share}")
        if self.actor_critic_list_share and (self.termination_only or self.table4):
            raise ValueError("actor_critic_list_share trains the policy on the 3-verb train split's lists: not with "
                             "termination_only or table4")


@dataclass(kw_only=True)
class TeacherRunOptions(RunOptions):
    """`hcrl train-teachers`: the paper's actor-critic teacher per seen subtask."""
    out_dir: str = "runs/teachers"
    subtasks: tuple[tuple[int, int], ...] | None = option(
        None, "(verb, object) pairs; default: the 30 seen ones", cli=False)
    iterations: int = option(3000, "actor-critic iterations; one = --num-envs episodes x --rollout-steps steps")
    num_envs: int = option(1024, "rows stepped together (about 34 per teacher)")
    rollout_steps: int = option(4, "A2C's n-step horizon, as the student's actor-critic")
    eval_every: int = 250
    eval_episodes: int = 600
    checkpoint_every: int = 100


@dataclass(kw_only=True)
class MetaRunOptions(RunOptions):
    """`hcrl train-meta`: imitation warm start, then actor-critic, of the meta controller."""
    out_dir: str = "runs/meta"
    subtask_checkpoint: str = option("models/subtask_controller.pt", "the frozen subtask controller")
    update_scheme: str = option("hard", "update scheme: hard (Algorithm 1), soft (Algorithm 2), none (no temporal "
                                        "abstraction)", flag="--scheme", choices=("hard", "soft", "none"))
    analogy: bool = option(True, "train without the analogy-making regularizer")
    analogy_pretrain_steps: int = option(1500, "steps fitting the subtask embedding to L_AM alone first (ours)")
    imitation_iterations: int = option(2800, "imitation iterations (the shipped hard model's; the ablations: 400)")
    actor_critic_iterations: int = option(0, "actor-critic iterations after imitation")
    num_envs: int = option(1024, "rows stepped together during imitation")
    rollout_steps: int = option(2, "steps per row per imitation update")
    actor_critic_num_envs: int = option(256, "rows during actor-critic")
    actor_critic_rollout_steps: int = option(8, "steps per row per actor-critic update")
    max_objects_per_type: int = option(
        0, "training worlds: at most this many instances of a type beyond what the list needs (0: no cap, as "
           "the paper; the 400-iteration ablation files were trained with 2; evaluation worlds keep 2)")
    eval_every: int = 100
    eval_episodes: int = 500
    log_every: int = 10
    select_split: str = option(
        "validation", "split whose evaluation (--select-metric) picks best.pt (the ablation files were picked on "
                      "train)",
        choices=("validation", "train"))
    select_metric: str = option(
        "success", "what on --select-split picks best.pt: greedy success, or mean reward (for actor-critic on "
                   "reward)", choices=("success", "reward"))
    checkpoint_every: int = 50
    init_checkpoint: str | None = option(
        None, "initialise from this meta controller checkpoint (e.g. hard from soft, as the paper)", flag="--init")


@dataclass(kw_only=True)
class FlatRunOptions(ConvTrunkOptions, RunOptions):
    """`hcrl train-flat`: the flat baseline (single instructions, then lists, then actor-critic)."""
    out_dir: str = "runs/flat"
    pretrain_iterations: int = option(800, "pre-training iterations on single instructions")
    imitation_iterations: int = option(1700, "imitation iterations on lists of 1-4 instructions")
    actor_critic_iterations: int = option(0, "actor-critic iterations on lists of 4")
    num_envs: int = option(1024, "rows stepped together")
    rollout_steps: int = option(2, "steps per row per update")
    imitation_world: str = option(
        "original",
        "world of pre-training and imitation (the shipped flat_controller.pt: original)",
        choices=("original", "forgiving"))
    max_objects_per_type: int = option(
        0, "training worlds: at most this many instances of a type beyond what the list needs (0: no cap)")
    init_checkpoint: str | None = option(
        None, "start from this flat controller (its weights and shape, so the trunk options do not apply; "
              "iteration 0)", flag="--init", metavar="CHECKPOINT")
    lr: float | None = option(None, "learning rate of pre-training and imitation (default: the training config's "
                                    "lr_imitation)")
    teacher_share_floor: float = option(
        0.0, "share of rows the expert drives in imitation after DAgger's hand-over (which falls from 0.5 to this "
             "over the training config's teacher_drive_iterations)")
    eval_every: int = 100
    eval_episodes: int = 500
    checkpoint_every: int = 50
    log_every: int = 10

    def __post_init__(self):
        if self.imitation_world not in ("original", "forgiving"):
            raise ValueError(f"imitation_world {self.imitation_world!r}: expected 'original' or 'forgiving'")
        if not 0.0 <= self.teacher_share_floor <= 0.5:
            raise ValueError(f"teacher_share_floor {self.teacher_share_floor}: expected 0 to 0.5 "
                             "(the hand-over's start)")

    @property
    def total(self) -> int:
        return self.pretrain_iterations + self.imitation_iterations + self.actor_critic_iterations

    def phase(self, iteration: int) -> str:
        if iteration < self.pretrain_iterations:
            return "pretrain"
        return "imitation" if iteration < self.pretrain_iterations + self.imitation_iterations else "actor_critic"


@dataclass(kw_only=True)
class OfflineOptions(RunOptions):
    """`hcrl train-offline`: the subtask or the meta controller from recorded bags (distillation, then V-trace)."""
    out_dir: str = "runs/offline"
    controller: str = option("subtask", "what to train: the subtask controller, or the (hard) meta controller over "
                                    "the frozen --subtask-checkpoint", choices=OFFLINE_CONTROLLERS)
    subtask_checkpoint: str = option("models/subtask_controller.pt",
                                     "--controller meta: the frozen subtask controller (validation; recorded in the "
                                     "checkpoints for hcrl eval)")
    iterations: int = option(2000, "distillation iterations")
    ac_iterations: int = option(0, "V-trace actor-critic iterations after distillation")
    batch_size: int = option(512, "samples per iteration (actor-critic: batch-size // horizon windows)")
    horizon: int = option(8, "actor-critic window length (steps)")
    init: str | None = option(None, "start from this checkpoint (of that controller)", metavar="CHECKPOINT")
    subtasks: str = option("seen", "--controller subtask: use the steps of these subtasks: seen, all, or another "
                                   "subtask set")
    labels: str = option("recomputed", "--controller subtask: termination labels: recomputed by the world's rules, "
                                       "or as recorded", choices=("recomputed", "recorded"))
    max_episodes: int | None = option(None, "read at most this many episodes")
    analogy: bool = option(True, "train without the analogy-making regularizer")
    analogy_pretrain_steps: int = option(1500, "steps fitting a fresh model's subtask embedding to L_AM alone "
                                               "first (ours, as the online trainers; not with --init)")
    lr: float | None = option(None, "learning rate (default: the training config's: subtask 1e-3 distillation, "
                                    "1e-4 actor-critic; meta 1e-3, 1e-5)")
    rho_bar: float = option(1.0, "V-trace truncation of the importance weights rho")
    c_bar: float = option(1.0, "V-trace truncation of the traces c")
    eval_every: int = option(500, "iterations between validations (the one that picks best.pt; 0: never)")
    eval_episodes: int = 300
    checkpoint_every: int = 250
    log_every: int = 50
