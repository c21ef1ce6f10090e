"""The subtask controller (paper section 4, appendix F) and the per-subtask teachers used to distil it.

SubtaskController maps (last two observations, subtask arguments [verb, object]) to
    - policy logits over the 13 primitive actions,
    - the termination logit: sigmoid(logit) = beta(s_t, g) = P(s_t is terminal for g),
    - a value (baseline) estimate.

Architecture "parameter_prediction" (the paper's):

    subtask embedding  e = ReLU(W1 onehot(verb) * W2 onehot(target))                        [B, E]
    x  [B, 36, 10, 10]  (two observations of 18 channels, previous first)
    Conv1  3x1x1, kernel predicted from e            -> ReLU or none (config.conv1_activation)  [B, 3, 10, 10]
    Conv2  64x1x1                                     -> ReLU  [B, 64, 10, 10]
    MaxPool 2, stride s (config.pool_stride)                   [B, 64, P, P]   P = 5 (s = 2) or 9 (s = 1)
    Conv3  128x3x3, padding 1                         -> ReLU  [B, 128, P, P]
    FC1    256, factorized weight gated by e          -> ReLU  [B, 256]
    heads  policy [B, 13], termination [B], value [B]

The paper writes Conv1(3x1x1-1) and Conv2(64x1x1-1), where "-1" is a padding; zero padding around a 1x1
convolution only adds border cells that see nothing but the bias, so we leave it out (and cells outside a
small map are blocks already, docs/design.md §3).

Architecture "concat" (the paper's 'Concat' baseline): e is linearly mapped to 18 channels broadcast over
the grid and concatenated to the input (54 channels into an ordinary Conv1), and linearly mapped to a
256-d vector concatenated to FC1's input (an ordinary FC1 of 128 P^2 + 256 inputs).

Separate termination network (ours, config.separate_termination): beta comes from a `TerminationNetwork` of
its own — the same embedding - trunk layers with their own parameters and Pool stride (2), and the
termination head — while policy and value keep the stride-1 trunk above. See the config field for why.
`SubtaskController.with_termination_network(actor, terminator)` builds one from two trained controllers.

The Conv1-Conv2-Pool-Conv3-FC1 trunk is `PredictedConvTrunk`, shared with the flat controller.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable, NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .config import ConvTrunkConfig, SubtaskControllerConfig, TeacherConfig
from .layers import FactorizedPredictedLinear, PredictedConv2d

ObsInput = "torch.Tensor | tuple[torch.Tensor, torch.Tensor]"


class SubtaskOutput(NamedTuple):
    logits: torch.Tensor             # [B, num_actions] unnormalised policy logits
    termination_logit: torch.Tensor  # [B] sigmoid of it is beta = P(state is terminal for the subtask)
    value: torch.Tensor              # [B]

    @property
    def termination_prob(self) -> torch.Tensor:
        return torch.sigmoid(self.termination_logit)


class TeacherOutput(NamedTuple):
    logits: torch.Tensor  # [B, num_actions]
    value: torch.Tensor   # [B]


def stack_observations(obs: ObsInput, channels: int, channels_last: bool = False) -> torch.Tensor:
    """[B, 2C, H, W] tensor, or a pair (previous, current) of [B, C, H, W] -> float32 [B, 2C, H, W]
    (in channels-last memory if asked: the same logical tensor, laid out channel-fastest)."""
    if isinstance(obs, (tuple, list)):
        if len(obs) != 2:
            raise ValueError(f"expected a pair (previous, current) of observations, got {len(obs)}")
        obs = torch.cat([torch.as_tensor(o) for o in obs], dim=1)
    obs = torch.as_tensor(obs)
    if obs.dim() != 4 or obs.shape[1] != channels:
        raise ValueError(f"expected observations of shape [B, {channels}, H, W], got {tuple(obs.shape)}")
    if channels_last:
        # permute the (1-byte) input first, then convert contiguously: ~2x faster than one strided .to()
        return obs.permute(0, 2, 3, 1).contiguous().float().permute(0, 3, 1, 2)
    return obs.float()


class PredictedConvTrunk(nn.Module):
    """Conv1 (predicted) - Conv2 - Pool - Conv3 - FC1 (factorized, predicted) over two stacked observations,
    conditioned on a vector c: the subtask embedding here, the retrieved instruction in the flat controller.
    Subclasses call `_init_trunk`; the attribute names are the checkpoints' parameter names."""

    def _init_trunk(self, cfg: ConvTrunkConfig, condition_dim: int) -> None:
        # In this order (it fixes the order of the optimizer's state and of the random initialisation).
        self.conv1 = PredictedConv2d(condition_dim, cfg.in_channels, cfg.conv1_channels, 1)
        self.fc1 = FactorizedPredictedLinear(condition_dim, self._flat_features(cfg), cfg.fc1_units, cfg.fc1_factors)
        self.conv2 = nn.Conv2d(cfg.conv1_channels, cfg.conv2_channels, 1)
        self.conv3 = nn.Conv2d(cfg.conv2_channels, cfg.conv3_channels, 3, padding=1)

    @staticmethod
    def _flat_features(cfg: ConvTrunkConfig) -> int:
        return cfg.conv3_channels * cfg.pooled_size ** 2

    def _pooled_features(self, h: torch.Tensor, cfg: ConvTrunkConfig) -> torch.Tensor:
        """Conv1's output [B, 3, G, G] -> Conv2 - Pool - Conv3, flattened: [B, 128 P^2]."""
        # ReLU and max commute, so pool first: one pass fewer over the large tensor.
        h = F.relu(F.max_pool2d(self.conv2(h), cfg.pool, cfg.pool_stride))       # [B, 64, P, P] (P = 5 or 9)
        h = F.relu(self.conv3(h))                                                # [B, 128, P, P]
        # Flatten in (row, column, channel) order, a view of channels-last memory (no copy); FC1's input
        # features are simply indexed in that order.
        return h.permute(0, 2, 3, 1).flatten(1)

    @staticmethod
    def _conv1_activation(h: torch.Tensor, cfg: ConvTrunkConfig) -> torch.Tensor:
        return F.relu(h) if cfg.conv1_activation == "relu" else h

    def _trunk(self, x: torch.Tensor, condition: torch.Tensor, cfg: ConvTrunkConfig) -> torch.Tensor:
        """x [B, 36, G, G] (channels-last), condition [B, C] -> h [B, 256]."""
        h = self._conv1_activation(self.conv1(x, condition), cfg)                # [B, 3, G, G]
        return F.relu(self.fc1(self._pooled_features(h, cfg), condition))        # [B, 256]


class _SubtaskConditioned(PredictedConvTrunk):
    """The joint subtask embedding and a trunk conditioned on it (subtask controller, termination network)."""

    def _init_embedding(self, cfg: SubtaskControllerConfig) -> None:
        e = cfg.embedding_dim
        # W1 onehot(verb) and W2 onehot(target) are column look-ups: [num_verbs, E] and [num_objects, E].
        # Unit-normal entries: the product has unit variance, its ReLU second moment 0.5 (see layers.py).
        self.verb_embedding = nn.Parameter(torch.randn(cfg.num_verbs, e))
        self.object_embedding = nn.Parameter(torch.randn(cfg.num_objects, e))

    def embed(self, verb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Joint subtask embedding ReLU(W1 onehot(verb) * W2 onehot(target)): long [B], long [B] -> [B, E]."""
        device = self.verb_embedding.device
        verb, target = torch.as_tensor(verb, device=device), torch.as_tensor(target, device=device)
        return F.relu(self.verb_embedding[verb] * self.object_embedding[target])

    def _stacked(self, obs_pair: ObsInput) -> torch.Tensor:
        # Channels-last memory from here on: oneDNN's convolutions and, above all, CPU max-pooling are
        # several times faster on it than on NCHW (the 64 x 10 x 10 stage dominated the time otherwise).
        x = stack_observations(obs_pair, self.config.in_channels, channels_last=True)
        return x.to(self.verb_embedding.device)                                  # [B, 36, 10, 10]


class TerminationNetwork(_SubtaskConditioned):
    """The separate termination network: embedding - trunk - termination head, with parameters of its own.
    forward(x [B, 36, 10, 10] float, channels-last, as SubtaskController stacks it; verb, target) -> logit [B]."""

    def __init__(self, config: SubtaskControllerConfig):
        super().__init__()
        if config.architecture != "parameter_prediction" or config.separate_termination:
            raise ValueError("a termination network is a parameter_prediction network without one of its own")
        self.config = config
        self._init_embedding(config)
        self._init_trunk(config, config.embedding_dim)
        self.termination_head = nn.Linear(config.fc1_units, 1)

    def forward(self, x: torch.Tensor, verb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        h = self._trunk(x, self.embed(verb, target), self.config)                   # [B, 256]
        with torch.autocast(h.device.type, enabled=False):
            return self.termination_head(h.float()).squeeze(-1)


class SubtaskController(_SubtaskConditioned):
    """forward(obs_pair, verb, target) -> SubtaskOutput; embed(verb, target) -> [B, E]. See the module docstring."""

    checkpoint_kind = "subtask_controller"
    config_class = SubtaskControllerConfig

    def __init__(self, config: SubtaskControllerConfig | None = None):
        super().__init__()
        self.config = cfg = config or SubtaskControllerConfig()
        self._init_embedding(cfg)
        e = cfg.embedding_dim
        self._init_trunk(cfg, e)
        if cfg.architecture == "concat":
            self.concat_obs = nn.Linear(e, cfg.concat_channels)
            self.concat_fc = nn.Linear(e, cfg.concat_fc_units)
            self.conv1 = nn.Conv2d(cfg.in_channels + cfg.concat_channels, cfg.conv1_channels, 1)
            self.fc1 = nn.Linear(self._flat_features(cfg) + cfg.concat_fc_units, cfg.fc1_units)
        self.policy_head = nn.Linear(cfg.fc1_units, cfg.num_actions)
        if not cfg.separate_termination:
            self.termination_head = nn.Linear(cfg.fc1_units, 1)
        self.value_head = nn.Linear(cfg.fc1_units, 1)
        nn.init.normal_(self.policy_head.weight, std=0.01)   # near-uniform initial policy
        nn.init.zeros_(self.policy_head.bias)
        if cfg.separate_termination:
            self.termination_network = TerminationNetwork(cfg.termination_network_config())

    def embeddings(self) -> list[tuple[Callable, list[nn.Parameter]]]:
        """Each subtask embedding as (embed function, its parameters): the analogy regularizer's targets."""
        nets = [self] + ([self.termination_network] if self.config.separate_termination else [])
        return [(net.embed, [net.verb_embedding, net.object_embedding]) for net in nets]

    def forward(self, obs_pair: ObsInput, verb: torch.Tensor, target: torch.Tensor) -> SubtaskOutput:
        """obs_pair: [B, 36, 10, 10] (uint8/bool/float; previous observation's 18 channels first) or a pair
        (previous, current) of [B, 18, 10, 10]; verb, target: long [B]. Returns SubtaskOutput."""
        cfg = self.config
        x = self._stacked(obs_pair)                                              # [B, 36, 10, 10]
        e = self.embed(verb, target)                                                # [B, E]
        termination = self.termination_network(x, verb, target) if cfg.separate_termination else None
        if cfg.architecture == "parameter_prediction":
            return self._heads(self._trunk(x, e, cfg), termination)
        b, _, hh, ww = x.shape
        extra = self.concat_obs(e).to(x.dtype)[:, None, None, :].expand(b, hh, ww, -1)   # [B, 10, 10, 18]
        x = torch.cat([x.permute(0, 2, 3, 1), extra], dim=-1).permute(0, 3, 1, 2)        # [B, 54, 10, 10]
        h = self._pooled_features(self._conv1_activation(self.conv1(x), cfg), cfg)     # [B, 128 P^2]
        h = F.relu(self.fc1(torch.cat([h, self.concat_fc(e).to(h.dtype)], dim=1)))     # [B, 256]
        return self._heads(h, termination)

    def termination_logit(self, obs_pair: ObsInput, verb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The termination logit [B] alone: with a separate termination network, without running the policy."""
        if self.config.separate_termination:
            return self.termination_network(self._stacked(obs_pair), verb, target)
        return self(obs_pair, verb, target).termination_logit

    def policy_logits(self, obs_pair: ObsInput, verb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The policy logits [B, num_actions] (float32) alone: with a separate termination network, without
        running it (termination_logit's counterpart: a node computes the two at different times)."""
        cfg = self.config
        if not (cfg.separate_termination and cfg.architecture == "parameter_prediction"):
            return self(obs_pair, verb, target).logits.float()
        h = self._trunk(self._stacked(obs_pair), self.embed(verb, target), cfg)
        with torch.autocast(h.device.type, enabled=False):  # as _heads
            return self.policy_head(h.float())

    def _heads(self, h: torch.Tensor, termination_logit: torch.Tensor | None) -> SubtaskOutput:
        # The heads are tiny; run them in float32 even under bf16 autocast, so that log-softmax, the
        # termination cross-entropy and value regression always see float32 outputs.
        with torch.autocast(h.device.type, enabled=False):
            h = h.float()
            if termination_logit is None:
                termination_logit = self.termination_head(h).squeeze(-1)
            return SubtaskOutput(self.policy_head(h), termination_logit, self.value_head(h).squeeze(-1))

    @classmethod
    def with_termination_network(cls, actor: "SubtaskController", *terminators: "SubtaskController"
                                 ) -> "SubtaskController":
        """A controller that acts as `actor` and terminates as the terminators: trained controllers whose
        configs differ from the actor's at most in Pool stride and Conv1 activation. The termination network
        is a terminator's own if it has one, else its embedding, trunk and termination head (its policy and
        value heads, and the actor's termination head or network, are dropped). Several terminators (of one
        config) give the average of their weights: fine-tunes of one network differ most in the unseen
        subtasks they miss the ends of, and their average misses fewer than most (docs/experiments.md §3.4)."""
        if not terminators:
            raise ValueError("with_termination_network needs at least one terminator")
        sources = []
        for terminator in terminators:
            if terminator.config.separate_termination:
                sources.append((terminator.config.termination_network_config(),
                                dict(terminator.termination_network.state_dict())))
            else:
                sources.append((terminator.config, {k: v for k, v in terminator.state_dict().items()
                                                    if not k.startswith(("policy_head.", "value_head."))}))
        source_cfg = sources[0][0]
        if any(c != source_cfg for c, _ in sources[1:]):
            raise ValueError("terminators to average must share one termination network config")
        cfg = replace(actor.config, separate_termination=True, termination_pool_stride=source_cfg.pool_stride,
                      termination_conv1_activation=source_cfg.conv1_activation)
        expected, given = cfg.termination_network_config().to_dict(), source_cfg.to_dict()
        differ = [k for k, v in expected.items() if given[k] != v]
        if differ:
            raise ValueError(f"the terminator's config differs from the actor's in {', '.join(differ)}")
        model = cls(cfg)
        state = {k: v for k, v in actor.state_dict().items()
                 if not k.startswith(("termination_head.", "termination_network."))}
        for k in sources[0][1]:
            state[f"termination_network.{k}"] = torch.stack([src[k].float() for _, src in sources]).mean(0)
        model.load_state_dict(state)
        return model

    @classmethod
    def with_verbs(cls, trained: "SubtaskController", new_rows: Sequence[Sequence[int]]) -> "SubtaskController":
        """`trained` with one verb more per entry of `new_rows`, in every subtask embedding (the policy's
        and a separate termination network's). New verb k's row starts at the mean of the trained rows
        `new_rows[k]` (e.g. the verbs it stands for); every other weight is copied."""
        if not new_rows or any(not rows for rows in new_rows):
            raise ValueError("with_verbs needs, for each new verb, the trained verbs its row starts from")
        known = trained.config.num_verbs
        if any(not 0 <= v < known for rows in new_rows for v in rows):
            raise ValueError(f"with_verbs: a new verb's row must start from verbs 0-{known - 1}")
        model = cls(replace(trained.config, num_verbs=known + len(new_rows)))
        state = dict(trained.state_dict())
        for key in [k for k in state if k.endswith("verb_embedding")]:
            old = state[key].float()                                            # [known, E]
            state[key] = torch.cat([old, torch.stack([old[list(rows)].mean(0) for rows in new_rows])])
        model.load_state_dict(state)
        return model

    @classmethod
    def load(cls, path, map_location="cpu") -> "SubtaskController":
        from .checkpoint import load_model
        return load_model(path, cls, map_location=map_location)


class TeacherNetwork(nn.Module):
    """One subtask's teacher: Conv1(32x3x3-1)-Pool(2)-Conv2(64x3x3-1)-FC1(256) -> action logits, baseline.

    forward(obs [B, frames*18, 10, 10] or a (previous, current) pair) -> TeacherOutput(logits [B, 13], value [B]).
    """

    checkpoint_kind = "teacher"
    config_class = TeacherConfig

    def __init__(self, config: TeacherConfig | None = None):
        super().__init__()
        self.config = cfg = config or TeacherConfig()
        pooled = cfg.grid_size // cfg.pool
        self.conv1 = nn.Conv2d(cfg.in_channels, cfg.conv1_channels, 3, padding=1)
        self.conv2 = nn.Conv2d(cfg.conv1_channels, cfg.conv2_channels, 3, padding=1)
        self.fc1 = nn.Linear(cfg.conv2_channels * pooled * pooled, cfg.fc1_units)
        self.policy_head = nn.Linear(cfg.fc1_units, cfg.num_actions)
        self.value_head = nn.Linear(cfg.fc1_units, 1)
        nn.init.normal_(self.policy_head.weight, std=0.01)
        nn.init.zeros_(self.policy_head.bias)

    def forward(self, obs: ObsInput) -> TeacherOutput:
        x = stack_observations(obs, self.config.in_channels, channels_last=True).to(self.conv1.weight.device)
        h = F.relu(F.max_pool2d(self.conv1(x), self.config.pool))   # [B, 32, 5, 5]
        h = F.relu(self.conv2(h)).permute(0, 2, 3, 1).flatten(1)     # [B, 1600], (row, column, channel) order
        h = F.relu(self.fc1(h))                                      # [B, 256]
        with torch.autocast(h.device.type, enabled=False):
            h = h.float()
            return TeacherOutput(self.policy_head(h), self.value_head(h).squeeze(-1))

    @classmethod
    def load(cls, path, map_location="cpu") -> "TeacherNetwork":
        from .checkpoint import load_model
        return load_model(path, cls, map_location=map_location)


class TeacherBank(nn.Module):
    """Separate teachers for a set of subtasks, addressed like the student: forward(obs, verb, target).

    Each sample is routed to its subtask's own TeacherNetwork (samples grouped by subtask, one forward pass
    per subtask present in the batch). A subtask outside the bank is an error. Save it with
    save_checkpoint(path, bank, bank.config, extra={"subtasks": bank.subtasks}); load with TeacherBank.load.
    """

    checkpoint_kind = "teacher_bank"
    config_class = TeacherConfig

    def __init__(self, config: TeacherConfig | None = None, subtasks: Sequence[tuple[int, int]] = ()):
        super().__init__()
        from hcrl_ros.world.tasks import SEEN_SUBTASKS
        self.config = config or TeacherConfig()
        self.subtasks: tuple[tuple[int, int], ...] = tuple(
            (int(v), int(o)) for v, o in (subtasks or SEEN_SUBTASKS))
        self.teachers = nn.ModuleList(TeacherNetwork(self.config) for _ in self.subtasks)
        from hcrl_ros.world.objects import NUM_OBJECTS, NUM_VERBS
        index = torch.full((NUM_VERBS, NUM_OBJECTS), -1, dtype=torch.long)
        for i, (v, o) in enumerate(self.subtasks):
            index[v, o] = i
        self.register_buffer("index", index, persistent=False)

    def teacher(self, verb: int, target: int) -> TeacherNetwork:
        i = int(self.index[verb, target])
        if i < 0:
            raise KeyError(f"no teacher for subtask ({verb}, {target})")
        return self.teachers[i]

    def forward(self, obs: ObsInput, verb: torch.Tensor, target: torch.Tensor) -> TeacherOutput:
        x = stack_observations(obs, self.config.in_channels, channels_last=True).to(self.index.device)
        dev = self.index.device
        verb, target = torch.as_tensor(verb, device=dev), torch.as_tensor(target, device=dev)
        which = self.index[verb, target]                                       # [B]
        if bool((which < 0).any()):
            bad = torch.nonzero(which < 0)[0, 0]
            raise KeyError(f"no teacher for subtask ({int(verb[bad])}, {int(target[bad])})")
        logits = x.new_empty(x.shape[0], self.config.num_actions)
        value = x.new_empty(x.shape[0])
        for i in torch.unique(which).tolist():
            rows = torch.nonzero(which == i).squeeze(1)
            out = self.teachers[i](x[rows])
            logits = logits.index_copy(0, rows, out.logits.to(logits.dtype))
            value = value.index_copy(0, rows, out.value.to(value.dtype))
        return TeacherOutput(logits, value)

    @classmethod
    def load(cls, path, map_location="cpu") -> "TeacherBank":
        from .checkpoint import load_checkpoint
        ckpt = load_checkpoint(path, cls.checkpoint_kind, map_location=map_location)
        subtasks = ckpt.extra.get("subtasks")
        if subtasks is None:
            from .checkpoint import CheckpointError
            raise CheckpointError(f"{path}: teacher bank checkpoint has no 'subtasks' in extra")
        bank = cls(TeacherConfig.from_dict(ckpt.config), [tuple(s) for s in subtasks])
        ckpt.load_into(bank)
        return bank.to(map_location) if isinstance(map_location, (str, torch.device)) else bank
