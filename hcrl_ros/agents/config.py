"""Hyperparameters of the subtask controller, its teachers and its training, in one visible place.

Numbers marked (paper) come from appendix F of the paper; the others are ours, with the reason beside them
(the measurements behind them: docs/experiments.md). The meta controller's and the flat baseline's are
`MetaTrainingConfig` (hcrl_ros/training/meta.py) and their model configs; how a training run is carried out
(iterations, rows, cadence) is each trainer's options in hcrl_ros/training/run_options.py.
Every config is a plain dataclass of primitives so that it round-trips through a checkpoint as a dict
(`asdict` / `from_dict`) and can be printed or logged as JSON.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from hcrl_ros.world.objects import GRID_SIZE, NUM_ACTIONS, NUM_CHANNELS, NUM_OBJECTS, NUM_VERBS


class _DictMixin:
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict):
        """Build from a dict (e.g. a checkpoint's); unknown keys are an error, missing keys take defaults."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown field(s) {', '.join(unknown)}")
        nested = {f.name: f.default_factory for f in fields(cls)
                  if isinstance(f.default_factory, type) and issubclass(f.default_factory, _DictMixin)}
        values = {k: (nested[k].from_dict(v) if k in nested and isinstance(v, dict)
                      else tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        return cls(**values)


@dataclass(frozen=True)
class ConvTrunkConfig(_DictMixin):
    """Conv1(3x1x1)-Conv2(64x1x1)-Pool(2)-Conv3(128x3x3)-FC1(256) on the last two observations, Conv1 and
    FC1 predicted from a condition vector: the trunk appendix F gives both the subtask controller
    (condition: the subtask embedding) and the flat controller (condition: the retrieved instruction)."""

    obs_channels: int = NUM_CHANNELS     # channels of one observation; the input is two of them
    grid_size: int = GRID_SIZE
    conv1_channels: int = 3              # Conv1(3x1x1), weight predicted from the condition (paper)
    # What follows Conv1: "relu" or "linear" (none; the paper names no activation). Under ReLU the 3-channel
    # bottleneck can map a cell type to an empty cell for good; "relu" is older checkpoints' (see SubtaskRunOptions).
    conv1_activation: str = "relu"
    conv2_channels: int = 64             # Conv2(64x1x1) (paper)
    conv3_channels: int = 128            # Conv3(128x3x3, padding 1), after Pool(2) (paper)
    pool: int = 2                        # Pool(2): 2x2 max-pooling window (paper)
    # Pool(2)'s stride (not given by the paper): 2 (10x10 -> 5x5) loses where the agent stands within a 2x2
    # cell, 1 (10x10 -> 9x9) keeps it; 2 is older checkpoints' (see SubtaskRunOptions).
    pool_stride: int = 2
    fc1_units: int = 256                 # FC1(256), factorized weight predicted from the condition (paper)
    # Factor dimension of FC1's factorization y = W' diag(u) W x + b. Not given by the paper; 256
    # (= FC1's width) keeps FC1 close to a full layer in capacity at a fraction of the cost.
    fc1_factors: int = 256

    def __post_init__(self):
        if self.conv1_activation not in ("relu", "linear"):
            raise ValueError(f"conv1_activation {self.conv1_activation!r}: expected 'relu' or 'linear'")
        if self.pool_stride not in (1, self.pool):
            raise ValueError(f"pool_stride {self.pool_stride}: expected 1 or pool ({self.pool})")
        if self.pool_stride == self.pool and self.grid_size % self.pool:
            raise ValueError(f"grid_size {self.grid_size} is not a multiple of pool {self.pool}")

    @property
    def in_channels(self) -> int:
        return 2 * self.obs_channels

    @property
    def pooled_size(self) -> int:
        """Side of the feature map after Pool: 5 with stride 2 on 10x10, 9 with stride 1."""
        return (self.grid_size - self.pool) // self.pool_stride + 1


@dataclass(frozen=True)
class SubtaskControllerConfig(ConvTrunkConfig):
    """Shape of the subtask controller network (paper appendix F, Figure 9)."""

    # "parameter_prediction" (the paper's architecture) or "concat" (the paper's 'Concat' baseline).
    architecture: str = "parameter_prediction"
    num_verbs: int = NUM_VERBS
    num_objects: int = NUM_OBJECTS
    num_actions: int = NUM_ACTIONS
    # Size of the joint subtask embedding ReLU(W1 g1 * W2 g2). Not given by the paper; 128 is half of FC1
    # and ample for 45 subtasks (an additive, analogy-exact embedding needs only 3 + 15 dimensions).
    embedding_dim: int = 128
    concat_channels: int = NUM_CHANNELS  # 'Concat': embedding -> 18 extra input channels (paper)
    concat_fc_units: int = 256           # 'Concat': embedding -> 256-d vector concatenated at FC1 (paper)
    # Ours: beta from a termination network of its own (the same layers, its own subtask embedding, Pool
    # stride `termination_pool_stride`) instead of a third head on the policy's FC1: a stride-1 policy acts
    # better, a stride-2 termination network recognises unseen subtasks' ends better.
    separate_termination: bool = False
    termination_pool_stride: int = 2
    termination_conv1_activation: str = "relu"

    def __post_init__(self):
        super().__post_init__()
        if self.architecture not in ("parameter_prediction", "concat"):
            raise ValueError(f"architecture {self.architecture!r}: expected 'parameter_prediction' or 'concat'")
        if self.separate_termination:
            self.termination_network_config()  # validates the termination network's stride

    def termination_network_config(self) -> "SubtaskControllerConfig":
        """The shape of the separate termination network: this one's, with its own Pool stride and Conv1
        activation."""
        return replace(self, pool_stride=self.termination_pool_stride,
                       conv1_activation=self.termination_conv1_activation, separate_termination=False)


@dataclass(frozen=True)
class TeacherConfig(_DictMixin):
    """Per-subtask teacher for policy distillation: Conv1(32x3x3-1)-Pool(2)-Conv2(64x3x3-1)-FC1(256),
    with action and baseline heads (paper). The paper does not say what the teacher sees; we give it the
    same input as the student (the last two observations), so one rollout pipeline serves both."""

    obs_channels: int = NUM_CHANNELS
    frames: int = 2
    grid_size: int = GRID_SIZE
    num_actions: int = NUM_ACTIONS
    conv1_channels: int = 32
    conv2_channels: int = 64
    pool: int = 2
    fc1_units: int = 256

    @property
    def in_channels(self) -> int:
        return self.frames * self.obs_channels


@dataclass(frozen=True)
class AnalogyConfig(_DictMixin):
    """The analogy-making regularizer L_AM = L_sim + rho1 L_dis + rho2 L_diff, added with weight xi (Eq. 1-6, 10)."""

    tau_dis: float = 3.0                 # (paper)
    tau_diff: float = 3.0                # (paper)
    # rho1, rho2, xi are NOT given by the paper. rho1 = rho2 = 1: the hinge terms are bounded by tau^2 = 9
    # each and only guard against collapse, so equal weight with L_sim is enough for them to hold.
    rho1: float = 1.0
    rho2: float = 1.0
    # xi = 0.1: the regularizer touches only the embedding's parameters, and the RL/distillation losses are
    # O(1); 0.1 lets it dominate the embedding early (L_sim is ~100 at initialisation) without swamping
    # the policy's gradient on the embedding once analogies hold (L_AM -> ~0).
    xi: float = 0.1
    # Samples per loss evaluation of each kind (the paper's expectations are estimated by these means).
    sim_samples: int = 128
    dis_samples: int = 128
    diff_samples: int = 128
    # Share of G_dis drawn as "near misses": a valid analogy with one of its four subtasks replaced
    # (the rest are uniformly random quadruples that are not analogies). Near misses are the informative
    # negatives; uniform ones are almost always far apart already.
    dis_near_miss_fraction: float = 0.5


@dataclass(frozen=True)
class SubtaskTrainingConfig(_DictMixin):
    """Every subtask-controller training hyperparameter of appendix F (and E.1) in one place."""

    # RMSProp (paper): learning rate 1e-3 for distillation and for the teachers' actor-critic,
    # 1e-4 for the student's actor-critic fine-tuning; smoothing 0.97 (torch's `alpha`); epsilon 1e-6.
    lr_distillation: float = 1e-3
    lr_actor_critic: float = 1e-4
    lr_teacher: float = 1e-3
    rmsprop_alpha: float = 0.97
    rmsprop_eps: float = 1e-6
    termination_weight: float = 0.1      # alpha in Eq. 8-9 (paper)
    gamma: float = 0.99                  # (paper)
    gae_lambda: float = 0.96             # (paper)
    # (paper) 16 threads x batch 8 = 128 episodes per iteration; recorded only: SubtaskRunOptions.num_envs
    # sets the episodes of an iteration here.
    threads: int = 16
    episodes_per_thread: int = 8         # (paper; recorded only)
    entropy_weight: float = 0.01         # (paper) linearly decayed to 0 ...
    entropy_decay_iterations: int = 7500  # ... over the first 7500 iterations (paper)
    distillation_iterations: int = 10_000  # (paper)
    actor_critic_iterations: int = 10_000  # (paper)
    # Curriculum (paper section 6.2 / appendix F): map sizes, block/water density, object density ranges.
    curriculum_map_sizes: tuple[int, ...] = (7, 8, 9, 10)
    block_density: tuple[float, float] = (0.0, 0.1)
    water_density: tuple[float, float] = (0.0, 0.1)
    object_density: tuple[float, float] = (0.0, 0.6)
    analogy: AnalogyConfig = field(default_factory=AnalogyConfig)

    @property
    def episodes_per_iteration(self) -> int:
        return self.threads * self.episodes_per_thread

    def entropy_at(self, iteration: int) -> float:
        """Entropy weight at a 0-based iteration: linear from entropy_weight down to 0 at entropy_decay_iterations."""
        frac = min(max(iteration, 0) / self.entropy_decay_iterations, 1.0) if self.entropy_decay_iterations else 1.0
        return self.entropy_weight * (1.0 - frac)

