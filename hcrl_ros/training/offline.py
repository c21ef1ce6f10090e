"""The offline trainer: learning a controller from recorded bags (`hcrl train-offline`), the subtask
controller (--target subtask, this module) or the meta controller (--target meta, offline_meta.py).

    hcrl run --episodes 1000 --split train --bag bags/expert       # record the experts through the nodes
    hcrl train-offline --bags bags/expert --target subtask --out runs/offline --iterations 3000
    hcrl eval-subtask --checkpoint runs/offline/best.pt --set seen

Input: episodes rebuilt exactly from the bags by `hcrl_ros.bags.EpisodeReader` (streamed; broken
episodes skipped and counted by reason). They are packed into a SubtaskDataset (observations bit-packed,
225 bytes each, stored once per episode; per-step index arrays), the only thing held in memory.

Every step t of a recorded episode gives one sample of the subtask controller: the last two observations
(s_{t-1}, s_t) (s_0 twice at t = 0, as online), the subtask arguments g_t of that step's SubtaskArguments
message, the recorded action a_t with the behaviour policy's probability mu(a_t) (and its distribution, when
the Action message carries one), and the recorded reward. By default only steps whose subtask is one of the
30 seen subtasks (Table 6) are used (--subtasks all: every recorded one), so that the unseen column of
Table 1 stays zero-shot.

Phase 1, distillation (--iterations): cross-entropy to the recorded action, or to the recorded `probabilities`
distribution where the step has one (KL(recorded || student) + const), plus alpha * the termination loss and
the analogy-making regularizer xi * L_AM, as the online trainer's Eq. 8.

Termination labels (--labels). `recomputed` (default): the world's termination oracle applied to the recorded
transitions (`events_from_observations` + `subtask_done`): label(s_{t-1}, s_t, g) = "the step s_{t-1} ->
s_t accomplished g", for g = g_t (on the policy samples) and g = g_{t-1} (the prediction the recorded
controller made, where it differs from g_t, and at the terminal observation, where no Termination message is
sent). These labels are right whatever the recorded controller predicted, so a bag of a learned controller
teaches correct terminations, not its mistakes. `recorded`: the recorded Termination messages' `terminated`
(the terminal observation has none: its recomputed label is used).

Phase 2, off-policy actor-critic (--ac-iterations): V-trace (Espeholt et al. 2018) with truncation
rho_bar = c_bar = 1 on windows of --horizon steps inside one subtask's segment of an episode. The subtask
controller's reward is the single-subtask world's: the recorded reward without the list-done bonus, plus
+1 (LIST_DONE_REWARD) on the step that accomplished the subtask; a segment ends (terminal) where the
subtask is accomplished or the episode ends, and is cut with a bootstrap V(s_t, s_{t+1}; g) where the meta
controller switched subtask. rho_t = pi(a_t) / mu(a_t) from the recorded behaviour probability (1.0 for
the deterministic experts). Loss: -rho * (r + gamma v_{t+1} - V) log pi  (advantages normalised, as online)
+ 0.5 (V - v)^2 - entropy + alpha * termination + xi * L_AM, learning rate of the online actor-critic phase.

Habits shared with the online trainer (hcrl_ros.training.subtask, whose helpers are reused): one torch thread,
the run's precision (--precision), Adam, gradient clipping at 40, a one-line status every --log-every iterations,
TensorBoard under OUT/tb, validation (the 6 validation subtasks) every --eval-every iterations keeping OUT/best.pt,
and a resumable OUT/latest.pt (model, optimizer, iteration) from which a second run with the same --out
continues.

What the two targets share is here, written once: packing recorded steps (StepDataset: observations
bit-packed once per episode, per-step index arrays, windows inside a segment), streaming bags into a
dataset (read_dataset), V-trace and its losses (vtrace, vtrace_losses), and the run (train_offline: reading,
a fresh, --init or resumed model, the analogy regularizer (a fresh model's embedding pre-trained to it first,
--analogy-pretrain-steps, as online), Adam per phase, status lines, TensorBoard, validation keeping best.pt,
latest.pt). A target (SubtaskTarget, offline_meta.MetaTarget) says what its dataset, model, losses and
validation are.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hcrl_ros.agents.analogy import AnalogyRegularizer
from hcrl_ros.agents.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from hcrl_ros.agents.config import SubtaskControllerConfig, SubtaskTrainingConfig
from hcrl_ros.agents.subtask_controller import SubtaskController
from hcrl_ros.bags import Episode, EpisodeReader, EpisodeReport
from hcrl_ros.options import from_args
from hcrl_ros.training.subtask import validate
from hcrl_ros.world.objects import GRID_SIZE, LIST_DONE_REWARD, NUM_ACTIONS, NUM_CHANNELS, NUM_OBJECTS, NUM_VERBS
from hcrl_ros.world.tasks import SUBTASK_SETS
from hcrl_ros.world.world import subtask_done
from hcrl_ros.training.optim import log_scalars, open_writer, start_run, update
from hcrl_ros.precision import autocast
from hcrl_ros.training.run_options import OFFLINE_TARGETS, OfflineOptions

_OBS_BITS = NUM_CHANNELS * GRID_SIZE * GRID_SIZE  # 1800 binary cells -> 225 bytes packed
_OBS_SHAPE = (NUM_CHANNELS, GRID_SIZE, GRID_SIZE)
TARGETS = OFFLINE_TARGETS


class OfflineError(RuntimeError):
    """A bag set or option the offline trainer cannot train from (the message says why)."""


# ---------------------------------------------------------------------------------------------- dataset
class StepDataset:
    """Recorded steps packed for training, built by `add(episode)` for each episode then `finalize()`:
    `obs` uint8 [N_obs, 225] (np.packbits of the 18x10x10 grids, each stored once), and one array per name
    of FIELDS (DTYPES: its dtype, int64 by default; SHAPES: the trailing shape of an empty one). A subclass
    appends each episode's parts to `self._parts[name]`; `seg_end` (index of the last step of a step's
    segment) is what `windows` keeps a window inside."""
    FIELDS: tuple[str, ...] = ()
    DTYPES: dict = {}
    SHAPES: dict = {}

    def __init__(self):
        self._parts: dict[str, list] = {k: [] for k in ("obs",) + self.FIELDS}
        self.num_obs = self.num_steps = 0
        self.episodes = 0
        self.recorded_steps = 0       # steps read (kept or not)

    def _add_observations(self, observations: np.ndarray) -> int:
        """Pack an episode's observations [n, 18, 10, 10]; returns the index of the first."""
        base = self.num_obs
        self._parts["obs"].append(np.packbits(observations.reshape(len(observations), -1), axis=1))
        self.num_obs += len(observations)
        return base

    def finalize(self):
        dtypes = {"obs": np.uint8, **self.DTYPES}
        shapes = {"obs": (_OBS_BITS // 8,), **self.SHAPES}
        for name, parts in self._parts.items():
            dt = dtypes.get(name, np.int64)
            arr = np.concatenate(parts).astype(dt, copy=False) if parts else np.zeros((0, *shapes.get(name, ())), dt)
            setattr(self, name, arr)
        self._parts = {}
        return self

    @classmethod
    def from_episodes(cls, episodes, *args, **kwargs):
        ds = cls(*args, **kwargs)
        for ep in episodes:
            ds.add(ep)
        return ds.finalize()

    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in ("obs",) + self.FIELDS)

    def observations(self, index: np.ndarray) -> torch.Tensor:
        """uint8 [len(index), 18, 10, 10] of observation indices."""
        bits = np.unpackbits(self.obs[index], axis=1, count=_OBS_BITS)
        return torch.from_numpy(bits.reshape(len(index), *_OBS_SHAPE))

    def windows(self, starts: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Windows of up to `horizon` steps from each start, inside its segment: (index [H, B] (clipped),
        mask [H, B] bool, last [B] index of each window's last step)."""
        offs = np.arange(horizon)[:, None]
        end = self.seg_end[starts]
        idx = starts[None, :] + offs
        mask = idx <= end[None, :]
        last = np.minimum(starts + horizon - 1, end)
        return np.minimum(idx, last[None, :]), mask, last


class SubtaskDataset(StepDataset):
    """Steps of recorded episodes as subtask-controller samples (see the module docstring).

    Per kept step i: prev/cur/next observation indices, verb, target, action, mu (behaviour probability of
    the action), dist_index (row of `dists`, -1: none recorded), label (termination of (prev, cur, g_t)),
    reward (the subtask reward of the step), seg_end (index of the last step of its segment), seg_terminal
    (that segment ends terminally). Extra termination samples (pairs labelled for g_{t-1}): term_prev,
    term_cur, term_verb, term_obj, term_label.
    """
    FIELDS = ("prev", "cur", "next", "verb", "target", "action", "mu", "dist_index", "label", "reward", "seg_end",
              "seg_terminal", "term_prev", "term_cur", "term_verb", "term_obj", "term_label", "dists")
    DTYPES = {"mu": np.float32, "reward": np.float32, "label": bool, "seg_terminal": bool, "term_label": bool,
              "dists": np.float32}
    SHAPES = {"dists": (NUM_ACTIONS,)}

    def __init__(self, subtasks: str = "seen", labels: str = "recomputed"):
        if subtasks != "all" and subtasks not in SUBTASK_SETS:
            raise OfflineError(f"unknown subtask set {subtasks!r} (known: all, {', '.join(SUBTASK_SETS)})")
        if labels not in ("recomputed", "recorded"):
            raise OfflineError(f"labels must be 'recomputed' or 'recorded', got {labels!r}")
        super().__init__()
        self.subtasks, self.labels = subtasks, labels
        allowed = np.zeros((NUM_VERBS, NUM_OBJECTS), dtype=bool)
        for v, o in (SUBTASK_SETS["all"] if subtasks == "all" else SUBTASK_SETS[subtasks]):
            allowed[v, o] = True
        self._allowed = allowed
        self.num_dists = 0
        self.subtask_counts: dict[tuple[int, int], int] = {}

    def add(self, ep: Episode) -> None:
        T = ep.steps
        self.episodes += 1
        self.recorded_steps += T
        if T == 0:
            return
        g = ep.subtasks
        keep = self._allowed[g[:, 0], g[:, 1]]
        visited, picked, transformed = ep.events()                       # of steps t -> t+1, [T]
        done_g = subtask_done(g[:, 0], g[:, 1], visited, picked, transformed)   # step t accomplished g_t
        t = np.arange(T)
        # Termination label of the policy sample at t: did step t-1 accomplish g_t (0 at t = 0)?
        label_cur = np.zeros(T, dtype=bool)
        if T > 1:
            label_cur[1:] = subtask_done(g[1:, 0], g[1:, 1], visited[:-1], picked[:-1], transformed[:-1])
        # Extra termination samples: (s_{t-1}, s_t, g_{t-1}) for t = 1..T where g_{t-1} != g_t (or t = T).
        switch = np.ones(T, dtype=bool)                                  # index t-1 -> sample for obs t
        if T > 1:
            switch[:-1] = (g[1:] != g[:-1]).any(1)
        if self.labels == "recorded":
            rec = ep.recorded_termination_labels()                       # [T]: label of (s_t, s_{t+1}, g_t)
            extra = np.ones(T, dtype=bool)                               # every recorded prediction
            extra_label = rec
        else:
            extra, extra_label = switch, done_g
        extra &= keep
        # Segments for the actor-critic: a step ends its segment when it accomplished g_t, at the episode's
        # end, or where the subtask changes next step (cut: bootstrap).
        ends = done_g | (t == T - 1) | switch
        seg_terminal_at_end = done_g | (t == T - 1)
        seg_end_local = np.empty(T, dtype=np.int64)
        nxt = T - 1
        for i in range(T - 1, -1, -1):
            if ends[i]:
                nxt = i
            seg_end_local[i] = nxt
        reward = ep.rewards.astype(np.float32).copy()
        if ep.success:
            reward[-1] -= LIST_DONE_REWARD
        reward += LIST_DONE_REWARD * done_g
        # Index maps into the kept arrays (whole segments are kept or dropped: one subtask each).
        kept_index = np.cumsum(keep) - 1 + self.num_steps
        base = self._add_observations(ep.observations)
        p = self._parts
        k = np.flatnonzero(keep)
        p["prev"].append(base + np.maximum(k - 1, 0))
        p["cur"].append(base + k)
        p["next"].append(base + k + 1)
        p["verb"].append(g[k, 0])
        p["target"].append(g[k, 1])
        p["action"].append(ep.actions[k])
        p["mu"].append(ep.action_probability[k].astype(np.float32))
        dist_index = np.full(len(k), -1, dtype=np.int64)
        if ep.action_probabilities is not None:
            rows = ep.action_probabilities[k]
            has = ~np.isnan(rows).any(1)
            dist_index[has] = self.num_dists + np.arange(int(has.sum()))
            p["dists"].append(rows[has])
            self.num_dists += int(has.sum())
        p["dist_index"].append(dist_index)
        p["label"].append(label_cur[k] if self.labels == "recomputed" else np.zeros(len(k), dtype=bool))
        p["reward"].append(reward[k])
        p["seg_end"].append(kept_index[seg_end_local[k]])
        p["seg_terminal"].append(seg_terminal_at_end[seg_end_local[k]])
        e = np.flatnonzero(extra)                                        # sample for the pair (e, e+1)
        p["term_prev"].append(base + e)
        p["term_cur"].append(base + e + 1)
        p["term_verb"].append(g[e, 0])
        p["term_obj"].append(g[e, 1])
        p["term_label"].append(extra_label[e])
        for v, o in g[k].tolist():
            self.subtask_counts[(v, o)] = self.subtask_counts.get((v, o), 0) + 1
        self.num_steps += len(k)

    @property
    def num_term(self) -> int:
        return len(self.term_label)

    def action_distributions(self, i: np.ndarray) -> torch.Tensor:
        """float32 [len(i), 13]: the recorded distribution where there is one, else one-hot of the action."""
        wanted = F.one_hot(torch.from_numpy(self.action[i]), NUM_ACTIONS).float()
        d = self.dist_index[i]
        has = d >= 0
        if has.any():
            dist = torch.from_numpy(self.dists[d[has]]).clamp_min(0)
            wanted[torch.from_numpy(has)] = dist / dist.sum(1, keepdim=True).clamp_min(1e-12)
        return wanted

def read_dataset(bags, dataset: StepDataset, max_episodes: int | None = None, on_damage: str = "warn",
                 progress_every: float = 0.0) -> tuple[StepDataset, EpisodeReport]:
    """Stream the bags' episodes into `dataset` (finalized); with progress_every > 0, a status line that often (s)."""
    reader = EpisodeReader(bags, max_episodes=max_episodes, on_damage=on_damage)
    started = last = time.time()
    for ep in reader:
        dataset.add(ep)
        now = time.time()
        if progress_every > 0 and now - last >= progress_every:
            last = now
            r = reader.report
            print(f"[offline] reading: {r.episodes} episodes, {r.steps} steps, {r.skipped_total} skipped, "
                  f"{r.messages / max(now - started, 1e-9):.0f} msg/s", flush=True)
    return dataset.finalize(), reader.report


# ---------------------------------------------------------------------------------------------- V-trace
def vtrace(log_rho: torch.Tensor, reward: torch.Tensor, value: torch.Tensor, bootstrap: torch.Tensor,
           mask: torch.Tensor, gamma: float, rho_bar: float = 1.0, c_bar: float = 1.0):
    """V-trace targets and policy-gradient advantages over windows: [T, B] tensors, each column a window
    whose valid steps (mask) are a prefix; bootstrap [B]: the value of the state after the last valid step
    (0 where the window ended terminally). Returns (vs [T, B], pg_advantage [T, B]), zero where not valid.

        rho_t = min(rho_bar, pi/mu), c_t = min(c_bar, pi/mu)
        vs_t = V_t + sum_{k>=t} gamma^{k-t} (prod_{i<k} c_i) rho_k (r_k + gamma V_{k+1} - V_k)
        A_t  = rho_t (r_t + gamma vs_{t+1} - V_t)

    With pi = mu (rho = c = 1) vs is the n-step return to the window's end: `gae` with lambda = 1."""
    mask = mask.float()
    ratio = log_rho.exp()
    rho, c = ratio.clamp(max=rho_bar), ratio.clamp(max=c_bar)
    T = reward.shape[0]
    next_valid = torch.cat([mask[1:], torch.zeros_like(mask[:1])])
    next_value = torch.where(next_valid > 0, torch.cat([value[1:], value[-1:]]), bootstrap[None, :].expand_as(value))
    delta = rho * (reward + gamma * next_value - value) * mask
    acc = torch.zeros_like(bootstrap)
    diff = torch.zeros_like(value)
    for t in reversed(range(T)):
        acc = delta[t] + gamma * c[t] * next_valid[t] * acc
        diff[t] = acc
    vs = value + diff
    vs_next = torch.where(next_valid > 0, torch.cat([vs[1:], vs[-1:]]), bootstrap[None, :].expand_as(vs))
    pg = rho * (reward + gamma * vs_next - value)
    return vs * mask, pg * mask


def vtrace_losses(logp: torch.Tensor, log_mu: torch.Tensor, reward: torch.Tensor, value: torch.Tensor,
                  bootstrap: torch.Tensor, mask: torch.Tensor, gamma: float, rho_bar: float, c_bar: float):
    """The actor-critic terms on windows ([T, B] tensors; logp: log pi of the recorded decisions, with its
    gradient; value: V with its gradient): -rho * A log pi with the V-trace advantages normalised (as online),
    and 0.5 (V - vs)^2, each averaged over the valid steps. Returns (policy loss, value loss, mean) where
    mean(x [T, B]) averages any other term over the same steps."""
    vs, adv = vtrace(logp.detach() - log_mu, reward, value.detach(), bootstrap, mask, gamma, rho_bar, c_bar)
    m = mask.float()
    n = m.sum().clamp_min(1.0)

    def mean(x):
        return (x * m).sum() / n

    adv_mean = mean(adv)
    adv_n = (adv - adv_mean) / (mean((adv - adv_mean).pow(2)).sqrt() + 1e-8) * m
    return -mean(logp * adv_n), 0.5 * mean((value - vs).pow(2)), mean


# ---------------------------------------------------------------------------------------------- subtask target
def _pair(ds: SubtaskDataset, prev: np.ndarray, cur: np.ndarray):
    return ds.observations(prev), ds.observations(cur)


class SubtaskTarget:
    """--target subtask: the SubtaskController, distilled from the recorded actions and trained by V-trace on
    the subtask rewards of its segments (the module docstring). The interface every target has:
    `new_dataset()`, `new_model()`, `check_model(model)`, `embeddings(model)`, `distill(...)` and
    `actor_critic(...)` -> (loss, stats, samples), `validate(...)`, `describe(dataset)`, `empty(dataset)`,
    `record(dataset)`, `lr_distill` / `lr_ac` and `checkpoint_extra`."""
    model_class = SubtaskController

    def __init__(self, options: OfflineOptions, train_cfg: SubtaskTrainingConfig | None = None):
        self.options, self.cfg = options, train_cfg or SubtaskTrainingConfig()
        self.lr_distill = options.lr or self.cfg.lr_distillation
        self.lr_ac = options.lr or self.cfg.lr_actor_critic
        self.analogy_config = self.cfg.analogy
        self.checkpoint_extra: dict = {}
        self.new_dataset()  # a bad --subtasks or --labels fails before anything is read (as a bad --init)
        self._init = SubtaskController.load(options.init) if options.init else None

    def new_dataset(self) -> SubtaskDataset:
        return SubtaskDataset(self.options.subtasks, self.options.labels)

    def new_model(self) -> SubtaskController:
        return self._init if self._init is not None else SubtaskController(SubtaskControllerConfig())

    def check_model(self, model) -> None:
        pass

    def embeddings(self, model):
        return model.embeddings()

    def describe(self, ds: SubtaskDataset) -> str:
        return (f"{ds.episodes} episodes, {ds.num_steps}/{ds.recorded_steps} steps (subtasks {ds.subtasks}: "
                f"{len(ds.subtask_counts)} distinct), {ds.num_term} extra termination samples, labels {ds.labels}")

    def empty(self, ds: SubtaskDataset) -> str:
        return (f"no usable steps in the bags ({ds.episodes} episodes read, {ds.recorded_steps} steps, none with "
                f"a subtask in set {ds.subtasks!r})")

    def record(self, ds: SubtaskDataset) -> dict:
        return {"episodes": ds.episodes, "steps": ds.num_steps, "recorded_steps": ds.recorded_steps,
                "termination_samples": ds.num_term,
                "subtasks": {f"{v},{o}": n for (v, o), n in sorted(ds.subtask_counts.items())}}

    def _termination_loss(self, model, ds, rng, term_logits, labels, extra_count):
        """BCE over the policy batch's own labels (recomputed mode) and `extra_count` extra samples."""
        total = term_logits.new_zeros(())
        count = 0
        if ds.labels == "recomputed":
            total = F.binary_cross_entropy_with_logits(term_logits, labels, reduction="sum")
            count = labels.numel()
        if extra_count and ds.num_term:
            j = rng.integers(0, ds.num_term, extra_count)
            out = model(_pair(ds, ds.term_prev[j], ds.term_cur[j]),
                        torch.from_numpy(ds.term_verb[j]), torch.from_numpy(ds.term_obj[j]))
            total = total + F.binary_cross_entropy_with_logits(
                out.termination_logit.float(), torch.from_numpy(ds.term_label[j]).float(), reduction="sum")
            count += extra_count
        return total / max(count, 1)

    def _extra_count(self, ds, B):
        return B if ds.labels == "recorded" else max(1, int(round(B * ds.num_term / max(ds.num_steps, 1))))

    def distill(self, model, ds: SubtaskDataset, rng, B: int):
        i = rng.integers(0, ds.num_steps, B)
        with autocast(self.options.precision):
            out = model(_pair(ds, ds.prev[i], ds.cur[i]), torch.from_numpy(ds.verb[i]), torch.from_numpy(ds.target[i]))
            term = self._termination_loss(model, ds, rng, out.termination_logit.float(),
                                          torch.from_numpy(ds.label[i]).float(), self._extra_count(ds, B))
        logp = torch.log_softmax(out.logits.float(), -1)
        ce = -(ds.action_distributions(i) * logp).sum(-1).mean()       # cross-entropy (KL to the recorded + const)
        accuracy = (logp.argmax(-1) == torch.from_numpy(ds.action[i])).float().mean()
        return (ce + self.cfg.termination_weight * term,
                {"ce": ce.item(), "termination": term.item(), "accuracy": accuracy.item()}, B)

    def actor_critic(self, model, ds: SubtaskDataset, rng, B: int, H: int, ac_iteration: int):
        starts = rng.integers(0, ds.num_steps, max(1, B // H))
        idx, mask_np, last = ds.windows(starts, H)
        flat = idx.reshape(-1)
        with autocast(self.options.precision):
            out = model(_pair(ds, ds.prev[flat], ds.cur[flat]), torch.from_numpy(ds.verb[flat]),
                        torch.from_numpy(ds.target[flat]))
            mflat = torch.from_numpy(mask_np.reshape(-1))
            term = self._termination_loss(model, ds, rng, out.termination_logit.float()[mflat],
                                          torch.from_numpy(ds.label[flat]).float()[mflat], self._extra_count(ds, B))
            with torch.no_grad():
                boot = model(_pair(ds, ds.cur[last], ds.next[last]), torch.from_numpy(ds.verb[last]),
                             torch.from_numpy(ds.target[last])).value.float()
        terminal = ds.seg_terminal[last] & (last == ds.seg_end[last])
        boot = boot * torch.from_numpy(~terminal).float()
        shape = idx.shape
        logp_all = torch.log_softmax(out.logits.float(), -1)
        a = torch.from_numpy(ds.action[flat])
        logp = logp_all.gather(1, a[:, None]).squeeze(1).reshape(shape)
        mu = torch.from_numpy(ds.mu[flat]).clamp_min(1e-6).reshape(shape)
        mask = torch.from_numpy(mask_np)
        policy_loss, value_loss, mean = vtrace_losses(
            logp, mu.log(), torch.from_numpy(ds.reward[flat]).reshape(shape), out.value.float().reshape(shape),
            boot, mask, self.cfg.gamma, self.options.rho_bar, self.options.c_bar)
        entropy = mean(-(logp_all.exp() * logp_all).sum(-1).reshape(shape))
        accuracy = mean((logp_all.argmax(-1).reshape(shape) == a.reshape(shape)).float())
        loss = (policy_loss + value_loss - self.cfg.entropy_at(ac_iteration) * entropy
                + self.cfg.termination_weight * term)
        return loss, {"pg": policy_loss.item(), "value": value_loss.item(), "termination": term.item(),
                      "accuracy": accuracy.item()}, int(mask_np.sum())

    def validate(self, model, episodes: int, writer, iteration: int, log):
        """The 6 validation subtasks: (result, score picking best.pt, what the run's history keeps)."""
        res, score = validate(model, episodes, writer, iteration, log=log)
        return res, score, {k: res[k] for k in ("success", "accuracy", "reward")}


# ---------------------------------------------------------------------------------------------- the run
def make_target(options: OfflineOptions, train_cfg=None):
    """The target of `options.target` (its checkpoints, e.g. the meta target's frozen subtask controller, are
    loaded here, so a bad one fails before the bags are read)."""
    if options.target == "subtask":
        return SubtaskTarget(options, train_cfg)
    if options.target == "meta":
        from hcrl_ros.training.offline_meta import MetaTarget   # (it builds on this module)
        return MetaTarget(options, train_cfg)
    raise OfflineError(f"unknown target {options.target!r} (known: {', '.join(TARGETS)})")


def _tag(stat: str) -> str:
    return f"train/{stat}" if stat.endswith("accuracy") else f"loss/{stat}"


def train_offline(bags, options: OfflineOptions = OfflineOptions(), train_cfg=None,
                  dataset: StepDataset | None = None) -> dict:
    """Read the bags (unless `dataset` is given), train the target, return a summary dict (paths, figures,
    report). `train_cfg`: the target's hyperparameters (SubtaskTrainingConfig, or MetaTrainingConfig for
    --target meta; default: theirs)."""
    target = make_target(options, train_cfg)
    out = start_run(options)
    say = print if options.log else (lambda *a, **k: None)

    t0 = time.time()
    report = None
    if dataset is None:
        dataset, report = read_dataset(bags, target.new_dataset(), options.max_episodes,
                                       progress_every=10.0 if options.log else 0.0)
        read_s = time.time() - t0
        say(f"[offline] read {report.line()} in {read_s:.1f} s ({report.messages / max(read_s, 1e-9):.0f} msg/s)",
            flush=True)
        for d in report.details[:5]:
            say(f"  skipped {d[0]} episode {d[1]}: {d[2]} ({d[3]})", flush=True)
    else:
        read_s = 0.0
    if dataset.num_steps == 0 and report is not None and report.skipped["world_3d"]:
        raise OfflineError(f"3D episodes are not trainable offline yet: the bags hold {report.skipped['world_3d']} "
                           f"(the offline trainer learns the 2D subtask controller)")
    if dataset.num_steps == 0:
        raise OfflineError(target.empty(dataset) + (f"; read: {report.line()}" if report else ""))
    say(f"[offline] {options.target} dataset: {target.describe(dataset)}, {dataset.nbytes() / 2**20:.1f} MiB",
        flush=True)

    # Model: a fresh one, or --init; a latest.pt in OUT resumes (and wins over --init).
    latest = out / "latest.pt"
    cls = target.model_class
    n_distill, n_ac = int(options.iterations), int(options.ac_iterations)
    total = n_distill + n_ac

    def make_optimizer(model, lr):
        return torch.optim.Adam(model.parameters(), lr=lr)

    iteration, best_score, samples = 0, -math.inf, 0
    if latest.exists():
        ckpt = load_checkpoint(latest, cls.checkpoint_kind)
        model = cls(cls.config_class.from_dict(ckpt.config))
        ckpt.load_into(model)
        iteration = int(ckpt.extra["iteration"])
        best_score = float(ckpt.extra["best_score"])
        samples = int(ckpt.extra["samples"])
        optimizer = make_optimizer(model, target.lr_distill if iteration < n_distill else target.lr_ac)
        optimizer.load_state_dict(ckpt.extra["optimizer"])
        say(f"[offline] resumed {latest} at iteration {iteration}", flush=True)
    else:
        model = target.new_model()
        optimizer = make_optimizer(model, target.lr_distill if n_distill else target.lr_ac)
    target.check_model(model)
    model_cfg = model.config
    regularizer = (AnalogyRegularizer(target.analogy_config, seed=options.seed + iteration) if options.analogy
                   else None)
    embeddings = target.embeddings(model)
    if regularizer is not None and iteration == 0 and options.analogy_pretrain_steps and not options.init:
        for embed, parameters in embeddings:
            terms = regularizer.pretrain(embed, parameters, options.analogy_pretrain_steps)
            say(f"[offline] analogy pre-training of the subtask embedding: {terms}", flush=True)
    rng = np.random.default_rng(options.seed * 1000 + iteration)
    writer = open_writer(options, out)
    bag_names = [str(b) for b in bags] if bags else []
    run_info = {"options": asdict(options), "bags": bag_names or None, "train_config": target.cfg.to_dict(),
                "reading": report.as_dict() if report else None, "dataset": target.record(dataset)}
    (out / "run.json").write_text(json.dumps(run_info, indent=2))
    B = int(options.batch_size)
    H = max(1, int(options.horizon))
    started, started_iteration, started_samples = time.time(), iteration, samples
    history: list[dict] = []
    stats: dict = {}
    extra = {"precision": options.precision, "analogy": options.analogy, "offline": True, **target.checkpoint_extra}

    while iteration < total:
        distilling = iteration < n_distill
        if iteration == n_distill and optimizer.param_groups[0]["lr"] != target.lr_ac:
            optimizer = make_optimizer(model, target.lr_ac)
        if distilling:
            loss, stats, n_samples = target.distill(model, dataset, rng, B)
        else:
            loss, stats, n_samples = target.actor_critic(model, dataset, rng, B, H, iteration - n_distill)
        am_terms = update(model, optimizer, loss, regularizer, [embed for embed, _ in embeddings])
        iteration += 1
        samples += n_samples
        stats["am"] = float(am_terms.get("am", 0.0))

        if iteration % options.log_every == 0 or iteration == total:
            now = time.time()
            rate = (samples - started_samples) / max(now - started, 1e-6)
            say(f"[offline {'distill' if distilling else 'vtrace'}] it {iteration}/{total} samples {samples} "
                + " ".join(f"{k} {v:.4f}" for k, v in stats.items()) + f" {rate:.0f} samples/s", flush=True)
            log_scalars(writer, iteration, {**{_tag(k): v for k, v in stats.items() if k != "am"},
                                            "train/samples_per_s": rate,
                                            **{f"analogy/{k}": v for k, v in am_terms.items()}})
        if options.eval_every and (iteration % options.eval_every == 0 or iteration == total):
            res, score, kept = target.validate(model, options.eval_episodes, writer, iteration, say)
            history.append({"iteration": iteration, **kept})
            if score > best_score:
                best_score = score
                save_checkpoint(out / "best.pt", model, model_cfg, {
                    "iteration": iteration, "validation": res, "samples": samples, "bags": bag_names, **extra})
        if iteration % options.checkpoint_every == 0 or iteration == total:
            save_checkpoint(latest, model, model_cfg, {
                "iteration": iteration, "best_score": best_score, "samples": samples,
                "optimizer": optimizer.state_dict(), **extra})
    if writer:
        writer.close()
    elapsed = time.time() - started
    done_iterations = iteration - started_iteration
    if not (out / "best.pt").exists() or not options.eval_every:
        save_checkpoint(out / "best.pt", model, model_cfg, {"iteration": iteration, "samples": samples,
                                                            "bags": bag_names, **extra})
    return {"best": str(out / "best.pt"), "latest": str(latest), "iterations": iteration,
            "train_seconds": round(elapsed, 1), "read_seconds": round(read_s, 1),
            "samples_per_s": round((samples - started_samples) / max(elapsed, 1e-6), 1) if done_iterations else None,
            "last": stats, "validation": history, "reading": report.as_dict() if report else None,
            "dataset_steps": dataset.num_steps, "dataset_episodes": dataset.episodes}


@torch.no_grad()
def imitation_loss(model: SubtaskController, dataset: SubtaskDataset, count: int = 2000, seed: int = 0) -> dict:
    """Cross-entropy to the recorded actions and argmax accuracy on `count` fixed samples of the dataset."""
    rng = np.random.default_rng(seed)
    i = rng.choice(dataset.num_steps, min(count, dataset.num_steps), replace=False)
    out = model(_pair(dataset, dataset.prev[i], dataset.cur[i]), torch.from_numpy(dataset.verb[i]),
                torch.from_numpy(dataset.target[i]))
    logp = torch.log_softmax(out.logits.float(), -1)
    ce = float(-(dataset.action_distributions(i) * logp).sum(-1).mean())
    acc = float((logp.argmax(-1) == torch.from_numpy(dataset.action[i])).float().mean())
    return {"cross_entropy": ce, "accuracy": acc}


# ---------------------------------------------------------------------------------------------- command
def main(args) -> int:
    """`hcrl train-offline`: `--bags` and `--json` (hcrl_ros/cli.py), and the flags of OfflineOptions."""
    options = from_args(OfflineOptions, args)
    try:
        result = train_offline(args.bags, options)
    except (OfflineError, CheckpointError, FileNotFoundError) as err:
        print(f"hcrl train-offline: {err}", flush=True)
        return 2
    (Path(options.out_dir) / "result.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result))
    else:
        print(f"best checkpoint (by validation): {result['best']}; {result['iterations']} iterations, "
              f"{result['train_seconds']} s training ({result['samples_per_s']} samples/s), "
              f"{result['read_seconds']} s reading")
    return 0


__all__ = ["OfflineError", "OfflineOptions", "StepDataset", "SubtaskDataset", "SubtaskTarget", "imitation_loss",
           "make_target", "read_dataset", "train_offline", "vtrace", "vtrace_losses"]
