"""The offline trainer's meta controller learner (`hcrl train-offline --controller meta`): the hard meta controller
learned from recorded bags, over a frozen subtask controller, with the machinery of hcrl_ros.training.offline_core.

    hcrl run --episodes 1500 --split train --bag bags/expert          # scripted meta + subtask expert
    hcrl train-offline --bags bags/expert --controller meta --out runs/offline_meta --iterations 3000
    hcrl table2 --checkpoint offline=runs/offline_meta/best.pt --episodes 500

Every step t of a recorded episode is one sample of the meta controller's decision at s_t: its inputs are the
observation s_t, the episode's instruction list, and the termination signal b_t of the subtask in force (the
step's Termination message: `terminated`, 1 where no subtask is in force, at t = 0); its state before
deciding is rebuilt from the recorded decisions (teacher forcing): the pointer one-hot at the previous step's
SubtaskArguments.pointer (slot 0 at t = 0), the memory read there (r_{t-1}; 0 at t = 0), g_{t-1}.

Labels (what the hard scheme can reproduce): the shift is the recorded pointer's move (clipped to -1..+1; the
recorded `shift` wherever the pointer moved, and 0 where a learned meta controller did not update, whose
sampled shift was then not applied); the update decision is the recorded one, or 1 where the pointer moved or
the subtask changed without it (the scripted meta controller reports an update only when its subtask changes,
but a hard pointer moves only on an update) and at t = 0 (always an update); the subtask arguments are the
recorded g_t, learned where the label updates.

Phase 1, distillation (--iterations): the online imitation's loss (training.meta.decision_imitation_loss):
BCE of the update decision, cross-entropy of the shift and of the subtask arguments where it updates.

Phase 2, off-policy actor-critic (--ac-iterations): V-trace (training.offline_core.vtrace_losses) on windows of
--horizon steps inside an episode, on the recorded rewards (the list's, as online), terminal at the episode's
end; log pi of a step's decisions as the online hard scheme counts them (training.meta.
decision_log_probability) plus its update penalty, the entropy of the arguments, the baseline fitted alone for
the first value_warmup_iterations. Behaviour probability mu: of the update decision, the recorded
update_probability (1 - it where the recorded decision was not to update); 1 where the label was relabelled
or forced (t = 0); the shift and the arguments are taken as deterministic (mu = 1): the bag records no
probability of them, and both the scripted meta controller and the learned meta node decide greedily. With
mu = 1 (a scripted meta controller's every decision), rho = min(rho_bar, pi) <= 1: V-trace's truncation
turns the importance weight into the policy's own probability of the recorded decision, never above 1.

Validation: greedy success on --eval-episodes lists of the validation split, over the frozen subtask
controller (--subtask-checkpoint), picks best.pt; the checkpoints record that subtask controller, so
`hcrl eval --agent hierarchical` and `hcrl table2` run over it.
"""
from __future__ import annotations

from collections import Counter

import numpy as np
import torch
import torch.nn.functional as F

from hcrl_ros.agents.meta_controller import MetaController, MetaControllerConfig, MetaDecision, MetaState
from hcrl_ros.agents.placement import device_of
from hcrl_ros.agents.subtask_controller import SubtaskController
from hcrl_ros.bags import Episode
from hcrl_ros.training.meta import (
    MetaTrainingConfig, decision_imitation_loss, decision_log_probability, evaluate_meta
)
from hcrl_ros.training.offline_core import OfflineError, OnDevice, StepDataset, vtrace_losses
from hcrl_ros.training.run_loop import log_scalars
from hcrl_ros.precision import autocast
from hcrl_ros.training.run_options import OfflineOptions
from hcrl_ros.world.tasks import MAX_INSTRUCTIONS

VALIDATION_SEED = 4242  # the online meta trainer's


class MetaDataset(StepDataset):
    """Steps of recorded episodes as meta-controller samples (see the module docstring).

    Per step i: cur (observation s_t), episode (row of `instructions` / `num_instructions`, the episode's
    list padded to MAX_INSTRUCTIONS (kind, object) pairs), termination (b_t), the state before deciding
    (prev_slot, prev_verb, prev_target, started), the labels (update, shift as an index into SHIFTS, verb,
    target), mu (behaviour probability of the update label), reward (recorded), seg_end (the episode's last
    step)."""
    FIELDS = ("cur", "episode", "termination", "prev_slot", "prev_verb", "prev_target", "started", "update",
              "shift_index", "verb", "target", "mu", "reward", "seg_end", "instructions", "num_instructions")
    DTYPES = {"termination": np.float32, "started": bool, "update": bool, "mu": np.float32, "reward": np.float32}
    SHAPES = {"instructions": (MAX_INSTRUCTIONS, 2)}

    def __init__(self):
        super().__init__()
        self.relabelled = 0           # update labels set where the recording did not update
        self.updates = 0
        self.splits: Counter = Counter()

    def add(self, ep: Episode) -> None:
        T, n = ep.steps, len(ep.instruction_kinds)
        self.episodes += 1
        self.recorded_steps += T
        if T == 0:
            return
        if n > MAX_INSTRUCTIONS:
            raise OfflineError(f"{ep.source} episode {ep.episode}: {n} instructions, more than the meta "
                               f"controller's {MAX_INSTRUCTIONS} memory slots")
        ptr = ep.pointer
        outside = np.flatnonzero((ptr < 0) | (ptr >= n))
        if len(outside):
            t = int(outside[0])
            raise OfflineError(f"{ep.source} episode {ep.episode} step {t}: SubtaskArguments.pointer {int(ptr[t])} "
                               f"is outside its list of {n} instructions")
        t = np.arange(T)
        started = t > 0
        prev_slot = np.concatenate([[0], ptr[:-1]])
        g = ep.subtasks
        prev_g = np.concatenate([np.zeros((1, 2), np.int64), g[:-1]])
        update = ep.update | (ptr != prev_slot) | (g != prev_g).any(1) | ~started
        relabelled = update & ~ep.update
        p = ep.update_probability.astype(np.float32)
        mu = np.where(ep.update, p, 1.0 - p)
        mu[relabelled | ~started] = 1.0
        base_step = self.num_steps
        cur = self._add_observations(ep.observations[:T]) + t      # s_T: no decision there
        pairs = np.zeros((1, MAX_INSTRUCTIONS, 2), np.int64)
        pairs[0, :n, 0], pairs[0, :n, 1] = ep.instruction_kinds, ep.instruction_objects
        parts = {"cur": cur, "episode": np.full(T, len(self._parts["num_instructions"])),
                 "termination": ep.terminated | (ep.termination_subtask[:, 0] < 0),
                 "prev_slot": prev_slot, "prev_verb": prev_g[:, 0], "prev_target": prev_g[:, 1], "started": started,
                 "update": update, "shift_index": np.clip(ptr - prev_slot, -1, 1) + 1, "verb": g[:, 0],
                 "target": g[:, 1], "mu": mu, "reward": ep.rewards, "seg_end": np.full(T, base_step + T - 1),
                 "instructions": pairs, "num_instructions": np.array([n])}
        for name, value in parts.items():
            self._parts[name].append(value)
        self.num_steps += T
        self.relabelled += int(relabelled.sum())
        self.updates += int(update.sum())
        self.splits[ep.split] += 1

    def state(self, i: np.ndarray, memory: torch.Tensor) -> MetaState:
        """The meta controller's state before deciding at steps i, from the recorded decisions (`memory`:
        the steps' instruction memory, [len(i), L, D], on the model's device, where the state goes)."""
        t = OnDevice(memory.device)
        pointer = F.one_hot(t(self.prev_slot[i]), memory.shape[1]).float()
        started = t(self.started[i])
        retrieved = (torch.einsum("bl,bld->bd", pointer, memory) * started[:, None].float()).detach()
        return MetaState(pointer, retrieved, t(self.prev_verb[i]), t(self.prev_target[i]), started)

    def labels(self, i: np.ndarray, device: torch.device) -> MetaDecision:
        t = OnDevice(device)
        return MetaDecision(t(self.update[i]), t(self.shift_index[i]), t(self.verb[i]), t(self.target[i]))


def meta_forward(model: MetaController, ds: MetaDataset, i: np.ndarray, precision: str = "fp32"):
    """The meta controller's scores at steps i, teacher-forced (state and shift from the recording)."""
    e, t = ds.episode[i], OnDevice(device_of(model))
    memory, mask = model.encode_instructions(t(ds.instructions[e]), t(ds.num_instructions[e]))
    with autocast(precision):
        return model(t.of(ds.observations(ds.cur[i])), t(ds.termination[i]), ds.state(i, memory), memory, mask,
                     shift_index=t(ds.shift_index[i]))


@torch.no_grad()
def decision_agreement(model: MetaController, ds: MetaDataset, count: int = 2000, seed: int = 0) -> dict:
    """On `count` fixed steps: the imitation loss, and how often the greedy decisions equal the labels: the
    update decision (also only where b_t = 1, after the first step: move on, or stay for more of an "all"
    instruction's object), the shift, and the subtask arguments (both) where the label updates."""
    rng = np.random.default_rng(seed)
    i = rng.choice(ds.num_steps, min(count, ds.num_steps), replace=False)
    out, label = meta_forward(model, ds, i), ds.labels(i, device_of(model))
    loss, _ = decision_imitation_loss(out, label, model.config.update_scheme)
    subtask = (out.verb_logits.argmax(-1) == label.verb) & (out.target_logits.argmax(-1) == label.target)
    update = (out.update_probability >= 0.5) == label.update
    ended = torch.from_numpy((ds.termination[i] > 0) & ds.started[i]).to(update.device)
    return {"loss": float(loss), "update_accuracy": float(update.float().mean()),
            "update_accuracy_at_termination": float(update[ended].float().mean()),
            "shift_accuracy": float((out.shift_logits.argmax(-1) == label.shift_index).float().mean()),
            "subtask_accuracy": float(subtask[label.update].float().mean())}


class MetaLearner:
    """--controller meta (the module docstring); the interface of training.offline_subtask.SubtaskLearner."""
    model_class = MetaController

    def __init__(self, options: OfflineOptions, train_cfg: MetaTrainingConfig | None = None):
        self.options, self.cfg = options, train_cfg or MetaTrainingConfig()
        self.lr_distill = options.lr or self.cfg.lr_imitation
        self.lr_ac = options.lr or self.cfg.lr_finetune
        self.analogy_config = self.cfg.analogy
        self.checkpoint_extra = {"subtask_checkpoint": options.subtask_checkpoint}
        self.subtask = SubtaskController.load(options.subtask_checkpoint).eval()
        for p in self.subtask.parameters():
            p.requires_grad_(False)
        self._init = MetaController.load(options.init) if options.init else None  # (fails before reading)

    def new_dataset(self) -> MetaDataset:
        return MetaDataset()

    def new_model(self) -> MetaController:
        return self._init if self._init is not None else MetaController(MetaControllerConfig(update_scheme="hard"))

    def check_model(self, model: MetaController) -> None:
        cfg = model.config
        if cfg.update_scheme == "soft":
            raise OfflineError("--controller meta trains the hard scheme (or none): a soft pointer cannot be rebuilt "
                               "from the recorded argmax pointers")
        if cfg.max_instructions != MAX_INSTRUCTIONS:
            raise OfflineError(f"the meta controller has {cfg.max_instructions} memory slots, the dataset "
                               f"{MAX_INSTRUCTIONS}")

    def embeddings(self, model):
        return [(model.embed, [model.verb_embedding, model.object_embedding])]

    def describe(self, ds: MetaDataset) -> str:
        splits = ", ".join(f"{k} {v}" for k, v in sorted(ds.splits.items()))
        return (f"{ds.episodes} episodes ({splits}), {ds.num_steps} steps, {ds.updates} update labels "
                f"({ds.relabelled} set where the recording did not update)")

    def empty(self, ds: MetaDataset) -> str:
        return (f"no usable steps in the bags ({ds.episodes} episodes read, {ds.recorded_steps} steps; the meta "
                f"learner needs every step's SubtaskArguments and Termination)")

    def record(self, ds: MetaDataset) -> dict:
        return {"episodes": ds.episodes, "steps": ds.num_steps, "updates": ds.updates, "relabelled": ds.relabelled,
                "splits": dict(ds.splits)}

    def distill(self, model, ds: MetaDataset, rng, B: int):
        i = rng.integers(0, ds.num_steps, B)
        out, label = meta_forward(model, ds, i, self.options.precision), ds.labels(i, device_of(model))
        loss, parts = decision_imitation_loss(out, label, model.config.update_scheme)
        accuracy = ((out.update_probability >= 0.5) == label.update).float().mean()
        return loss, {"imitation": loss.item(), **parts, "update_accuracy": accuracy.item()}, B

    def actor_critic(self, model, ds: MetaDataset, rng, B: int, H: int, ac_iteration: int):
        starts = rng.integers(0, ds.num_steps, max(1, B // H))
        idx, mask_np, last = ds.windows(starts, H)
        flat = idx.reshape(-1)
        shape = idx.shape
        t = OnDevice(device_of(model))
        out, label = meta_forward(model, ds, flat, self.options.precision), ds.labels(flat, t.device)
        terminal = last == ds.seg_end[last]                          # the episode ended there
        with torch.no_grad():
            boot = meta_forward(model, ds, np.where(terminal, last, last + 1), self.options.precision).value.float()
        boot = boot * t(~terminal).float()
        scheme = model.config.update_scheme
        logp, entropy = decision_log_probability(out, label, scheme)
        mu = t(ds.mu[flat]).clamp_min(1e-6).reshape(shape)
        policy_loss, value_loss, mean = vtrace_losses(
            logp.reshape(shape), mu.log(), t(ds.reward[flat]).reshape(shape),
            out.value.float().reshape(shape), boot, t(mask_np), self.cfg.gamma,
            self.options.rho_bar, self.options.c_bar)
        if scheme == "hard":
            policy_loss = policy_loss + self.cfg.update_penalty * mean(
                out.update_probability.float().clamp(1e-6, 1 - 1e-6).reshape(shape))
        entropy = mean(entropy.reshape(shape))
        # The baseline alone first, as online: the policy gradient does not start from an untrained one's noise.
        warming = ac_iteration < self.cfg.value_warmup_iterations
        loss = value_loss if warming else policy_loss + value_loss - self.cfg.entropy_weight * entropy
        return loss, {"pg": policy_loss.item(), "value": value_loss.item(), "entropy": entropy.item()}, \
            int(mask_np.sum())

    def validate(self, model, episodes: int, writer, iteration: int, log):
        """Greedy success on the validation split's lists over the frozen subtask controller (moved to the
        model's device the first time)."""
        res = evaluate_meta(model, self.subtask.to(device_of(model)), "validation", episodes, seed=VALIDATION_SEED)
        model.train()
        log(f"  validation lists: success {res['success']:.3f} reward {res['reward']:.2f} instructions done "
            f"{res['instructions_completed']:.2f}", flush=True)
        log_scalars(writer, iteration, {f"validation/{k}": res[k] for k in ("success", "reward")})
        return res, res["success"] + 1e-3 * res["reward"], {k: res[k] for k in ("success", "reward")}


__all__ = ["MetaDataset", "MetaLearner", "decision_agreement", "meta_forward"]
