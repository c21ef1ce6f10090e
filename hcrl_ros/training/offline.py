"""The offline trainer: learning the subtask controller from recorded bags (`hcrl train-offline`).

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

The meta controller target (--target meta) is not implemented yet: it exits with a clear error.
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
from hcrl_ros.training.precision import autocast
from hcrl_ros.training.run_options import OFFLINE_TARGETS, OfflineOptions

_OBS_BITS = NUM_CHANNELS * GRID_SIZE * GRID_SIZE  # 1800 binary cells -> 225 bytes packed
_OBS_SHAPE = (NUM_CHANNELS, GRID_SIZE, GRID_SIZE)
TARGETS = OFFLINE_TARGETS


class OfflineError(RuntimeError):
    """A bag set or option the offline trainer cannot train from (the message says why)."""


# ---------------------------------------------------------------------------------------------- dataset
class SubtaskDataset:
    """Steps of recorded episodes as subtask-controller samples (see the module docstring).

    Per observation: `obs` uint8 [N_obs, 225] (np.packbits of the 18x10x10 grid). Per kept step i:
    prev/cur/next observation indices, verb, target, action, mu (behaviour probability of the action),
    dist_index (row of `dists`, -1: none recorded), label (termination of (prev, cur, g_t)), reward (the
    subtask reward of the step), seg_end (index of the last step of its segment), seg_terminal (that segment
    ends terminally). Extra termination samples (pairs labelled for g_{t-1}): term_prev, term_cur,
    term_verb, term_obj, term_label.
    """

    def __init__(self, subtasks: str = "seen", labels: str = "recomputed"):
        if subtasks != "all" and subtasks not in SUBTASK_SETS:
            raise OfflineError(f"unknown subtask set {subtasks!r} (known: all, {', '.join(SUBTASK_SETS)})")
        if labels not in ("recomputed", "recorded"):
            raise OfflineError(f"labels must be 'recomputed' or 'recorded', got {labels!r}")
        self.subtasks, self.labels = subtasks, labels
        allowed = np.zeros((NUM_VERBS, NUM_OBJECTS), dtype=bool)
        for v, o in (SUBTASK_SETS["all"] if subtasks == "all" else SUBTASK_SETS[subtasks]):
            allowed[v, o] = True
        self._allowed = allowed
        self._parts: dict[str, list] = {k: [] for k in (
            "obs", "prev", "cur", "next", "verb", "target", "action", "mu", "dist_index", "label", "reward",
            "seg_end", "seg_terminal", "term_prev", "term_cur", "term_verb", "term_obj", "term_label", "dists")}
        self.num_obs = self.num_steps = self.num_dists = 0
        self.episodes = 0
        self.recorded_steps = 0       # steps read (kept or not)
        self.subtask_counts: dict[tuple[int, int], int] = {}
        self._final = False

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
        base = self.num_obs
        p = self._parts
        p["obs"].append(np.packbits(ep.observations.reshape(T + 1, -1), axis=1))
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
        self.num_obs += T + 1
        self.num_steps += len(k)

    def finalize(self) -> "SubtaskDataset":
        dtypes = {"obs": np.uint8, "mu": np.float32, "reward": np.float32, "label": bool, "seg_terminal": bool,
                  "term_label": bool, "dists": np.float32}
        for name, parts in self._parts.items():
            dt = dtypes.get(name, np.int64)
            if name == "obs":
                arr = np.concatenate(parts) if parts else np.zeros((0, _OBS_BITS // 8), np.uint8)
            elif name == "dists":
                arr = np.concatenate(parts) if parts else np.zeros((0, NUM_ACTIONS), np.float32)
            else:
                arr = np.concatenate(parts).astype(dt) if parts else np.zeros(0, dt)
            setattr(self, name, arr)
        self._parts = {}
        self._final = True
        return self

    @classmethod
    def from_episodes(cls, episodes, subtasks: str = "seen", labels: str = "recomputed") -> "SubtaskDataset":
        ds = cls(subtasks, labels)
        for ep in episodes:
            ds.add(ep)
        return ds.finalize()

    @property
    def num_term(self) -> int:
        return len(self.term_label)

    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in ("obs", "prev", "cur", "next", "verb", "target", "action", "mu",
                                                     "dist_index", "label", "reward", "seg_end", "seg_terminal",
                                                     "term_prev", "term_cur", "term_verb", "term_obj",
                                                     "term_label", "dists"))

    def observations(self, index: np.ndarray) -> torch.Tensor:
        """uint8 [len(index), 18, 10, 10] of observation indices."""
        bits = np.unpackbits(self.obs[index], axis=1, count=_OBS_BITS)
        return torch.from_numpy(bits.reshape(len(index), *_OBS_SHAPE))

    def action_distributions(self, i: np.ndarray) -> torch.Tensor:
        """float32 [len(i), 13]: the recorded distribution where there is one, else one-hot of the action."""
        wanted = F.one_hot(torch.from_numpy(self.action[i]), NUM_ACTIONS).float()
        d = self.dist_index[i]
        has = d >= 0
        if has.any():
            dist = torch.from_numpy(self.dists[d[has]]).clamp_min(0)
            wanted[torch.from_numpy(has)] = dist / dist.sum(1, keepdim=True).clamp_min(1e-12)
        return wanted

    def windows(self, starts: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Windows of up to `horizon` steps from each start, inside its segment: (index [H, B] (clipped),
        mask [H, B] bool, last [B] index of each window's last step)."""
        offs = np.arange(horizon)[:, None]
        end = self.seg_end[starts]
        idx = starts[None, :] + offs
        mask = idx <= end[None, :]
        last = np.minimum(starts + horizon - 1, end)
        return np.minimum(idx, last[None, :]), mask, last


def read_dataset(bags, subtasks: str = "seen", labels: str = "recomputed", max_episodes: int | None = None,
                 on_damage: str = "warn", progress_every: float = 0.0) -> tuple[SubtaskDataset, EpisodeReport]:
    """Stream the bags' episodes into a SubtaskDataset; with progress_every > 0, a status line that often (s)."""
    reader = EpisodeReader(bags, max_episodes=max_episodes, on_damage=on_damage)
    ds = SubtaskDataset(subtasks, labels)
    started = last = time.time()
    for ep in reader:
        ds.add(ep)
        now = time.time()
        if progress_every > 0 and now - last >= progress_every:
            last = now
            r = reader.report
            print(f"[offline] reading: {r.episodes} episodes, {r.steps} steps, {r.skipped_total} skipped, "
                  f"{r.messages / max(now - started, 1e-9):.0f} msg/s", flush=True)
    return ds.finalize(), reader.report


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


# ---------------------------------------------------------------------------------------------- training
def _pair(ds: SubtaskDataset, prev: np.ndarray, cur: np.ndarray):
    return ds.observations(prev), ds.observations(cur)


def train_offline(bags, options: OfflineOptions = OfflineOptions(),
                  train_cfg: SubtaskTrainingConfig = SubtaskTrainingConfig(),
                  dataset: SubtaskDataset | None = None) -> dict:
    """Read the bags (unless `dataset` is given), train, return a summary dict (paths, figures, report)."""
    if options.target == "meta":
        raise OfflineError("--target meta is not implemented yet: the offline trainer learns the subtask "
                           "controller only (hcrl_ros/agents/meta_controller.py has the model; its offline "
                           "learning from the recorded SubtaskArguments/pointer decisions is future work)")
    if options.target != "subtask":
        raise OfflineError(f"unknown target {options.target!r} (known: {', '.join(TARGETS)})")
    out = start_run(options)
    say = print if options.log else (lambda *a, **k: None)

    t0 = time.time()
    report = None
    if dataset is None:
        dataset, report = read_dataset(bags, options.subtasks, options.labels, options.max_episodes,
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
        raise OfflineError(f"no usable steps in the bags ({dataset.episodes} episodes read, "
                           f"{dataset.recorded_steps} steps, none with a subtask in set {options.subtasks!r})")
    say(f"[offline] dataset: {dataset.episodes} episodes, {dataset.num_steps}/{dataset.recorded_steps} steps "
        f"(subtasks {options.subtasks}: {len(dataset.subtask_counts)} distinct), {dataset.num_term} extra "
        f"termination samples, labels {options.labels}, {dataset.nbytes() / 2**20:.1f} MiB", flush=True)

    # Model: a fresh one, or --init; a latest.pt in OUT resumes (and wins over --init).
    latest = out / "latest.pt"
    if options.init and not latest.exists():
        model = SubtaskController.load(options.init)
    else:
        model = SubtaskController(SubtaskControllerConfig())
    n_distill, n_ac = int(options.iterations), int(options.ac_iterations)
    total = n_distill + n_ac
    lr_distill = options.lr or train_cfg.lr_distillation
    lr_ac = options.lr or train_cfg.lr_actor_critic

    def make_optimizer(lr):
        return torch.optim.Adam(model.parameters(), lr=lr)

    iteration, best_score, samples = 0, -math.inf, 0
    optimizer = make_optimizer(lr_distill if n_distill else lr_ac)
    if latest.exists():
        ckpt = load_checkpoint(latest, SubtaskController.checkpoint_kind)
        model = SubtaskController(SubtaskControllerConfig.from_dict(ckpt.config))
        ckpt.load_into(model)
        iteration = int(ckpt.extra["iteration"])
        best_score = float(ckpt.extra["best_score"])
        samples = int(ckpt.extra["samples"])
        optimizer = make_optimizer(lr_distill if iteration < n_distill else lr_ac)
        optimizer.load_state_dict(ckpt.extra["optimizer"])
        say(f"[offline] resumed {latest} at iteration {iteration}", flush=True)
    model_cfg = model.config
    regularizer = AnalogyRegularizer(train_cfg.analogy, seed=options.seed + iteration) if options.analogy else None
    rng = np.random.default_rng(options.seed * 1000 + iteration)
    writer = open_writer(options, out)
    run_info = {"options": asdict(options), "bags": [str(b) for b in bags] if bags else None,
                "train_config": train_cfg.to_dict(), "reading": report.as_dict() if report else None,
                "dataset": {"episodes": dataset.episodes, "steps": dataset.num_steps,
                            "recorded_steps": dataset.recorded_steps, "termination_samples": dataset.num_term,
                            "subtasks": {f"{v},{o}": n for (v, o), n in sorted(dataset.subtask_counts.items())}}}
    (out / "run.json").write_text(json.dumps(run_info, indent=2))
    extra_share = dataset.num_term / max(dataset.num_steps, 1)
    B = int(options.batch_size)
    H = max(1, int(options.horizon))
    started, started_iteration, started_samples = time.time(), iteration, samples
    history: list[dict] = []
    stats: dict = {}

    def termination_loss(term_logits, labels, extra_count):
        """BCE over the policy batch's own labels (recomputed mode) and `extra_count` extra samples."""
        total_ = term_logits.new_zeros(())
        count = 0
        if dataset.labels == "recomputed":
            total_ = F.binary_cross_entropy_with_logits(term_logits, labels, reduction="sum")
            count = labels.numel()
        if extra_count and dataset.num_term:
            j = rng.integers(0, dataset.num_term, extra_count)
            out_ = model(_pair(dataset, dataset.term_prev[j], dataset.term_cur[j]),
                         torch.from_numpy(dataset.term_verb[j]), torch.from_numpy(dataset.term_obj[j]))
            total_ = total_ + F.binary_cross_entropy_with_logits(
                out_.termination_logit.float(), torch.from_numpy(dataset.term_label[j]).float(), reduction="sum")
            count += extra_count
        return total_ / max(count, 1)

    while iteration < total:
        distilling = iteration < n_distill
        if iteration == n_distill and optimizer.param_groups[0]["lr"] != lr_ac:
            optimizer = make_optimizer(lr_ac)
        extra_count = (B if dataset.labels == "recorded" else max(1, int(round(B * extra_share))))
        if distilling:
            i = rng.integers(0, dataset.num_steps, B)
            with autocast(options.precision):
                out_ = model(_pair(dataset, dataset.prev[i], dataset.cur[i]),
                             torch.from_numpy(dataset.verb[i]), torch.from_numpy(dataset.target[i]))
                term = termination_loss(out_.termination_logit.float(),
                                        torch.from_numpy(dataset.label[i]).float(), extra_count)
            logp = torch.log_softmax(out_.logits.float(), -1)
            wanted = dataset.action_distributions(i)
            policy_loss = -(wanted * logp).sum(-1).mean()       # cross-entropy (KL to the recorded + const)
            value_loss = torch.zeros(())
            loss = policy_loss
            accuracy = (logp.argmax(-1) == torch.from_numpy(dataset.action[i])).float().mean()
            n_samples = B
        else:
            starts = rng.integers(0, dataset.num_steps, max(1, B // H))
            idx, mask_np, last = dataset.windows(starts, H)
            flat = idx.reshape(-1)
            with autocast(options.precision):
                out_ = model(_pair(dataset, dataset.prev[flat], dataset.cur[flat]),
                             torch.from_numpy(dataset.verb[flat]), torch.from_numpy(dataset.target[flat]))
                mflat = torch.from_numpy(mask_np.reshape(-1))
                term = termination_loss(out_.termination_logit.float()[mflat],
                                        torch.from_numpy(dataset.label[flat]).float()[mflat], extra_count)
                with torch.no_grad():
                    boot = model(_pair(dataset, dataset.cur[last], dataset.next[last]),
                                 torch.from_numpy(dataset.verb[last]), torch.from_numpy(dataset.target[last])).value.float()
            terminal = dataset.seg_terminal[last] & (last == dataset.seg_end[last])
            boot = boot * torch.from_numpy(~terminal).float()
            shape = idx.shape
            logp_all = torch.log_softmax(out_.logits.float(), -1)
            a = torch.from_numpy(dataset.action[flat])
            logp = logp_all.gather(1, a[:, None]).squeeze(1).reshape(shape)
            mu = torch.from_numpy(dataset.mu[flat]).clamp_min(1e-6).reshape(shape)
            value = out_.value.float().reshape(shape)
            mask = torch.from_numpy(mask_np)
            vs, adv = vtrace((logp.detach() - mu.log()), torch.from_numpy(dataset.reward[flat]).reshape(shape),
                             value.detach(), boot, mask, train_cfg.gamma, options.rho_bar, options.c_bar)
            m = mask.float()
            n = m.sum().clamp_min(1.0)
            adv_mean = (adv * m).sum() / n
            adv_std = (((adv - adv_mean) * m).pow(2).sum() / n).sqrt()
            adv_n = (adv - adv_mean) / (adv_std + 1e-8) * m
            policy_loss = -(logp * adv_n).sum() / n
            value_loss = 0.5 * ((value - vs).pow(2) * m).sum() / n
            entropy = (-(logp_all.exp() * logp_all).sum(-1).reshape(shape) * m).sum() / n
            loss = policy_loss + value_loss - train_cfg.entropy_at(iteration - n_distill) * entropy
            accuracy = ((logp_all.argmax(-1).reshape(shape) == a.reshape(shape)).float() * m).sum() / n
            n_samples = int(mask_np.sum())
        loss = loss + train_cfg.termination_weight * term
        am_terms = update(model, optimizer, loss, regularizer, [embed for embed, _ in model.embeddings()])
        iteration += 1
        samples += n_samples
        stats = {"policy": policy_loss.item(), "termination": term.item(), "value": value_loss.item(),
                 "accuracy": accuracy.item(), "am": float(am_terms.get("am", 0.0))}

        if iteration % options.log_every == 0 or iteration == total:
            now = time.time()
            rate = (samples - started_samples) / max(now - started, 1e-6)
            phase = "distill" if distilling else "vtrace"
            say(f"[offline {phase}] it {iteration}/{total} samples {samples} "
                f"{'ce' if distilling else 'pg'} {stats['policy']:.4f} term {stats['termination']:.4f} "
                + ("" if distilling else f"value {stats['value']:.4f} ")
                + f"am {stats['am']:.3f} acc {stats['accuracy']:.3f} {rate:.0f} samples/s", flush=True)
            log_scalars(writer, iteration, {
                "loss/policy": stats["policy"], "loss/termination": stats["termination"], "loss/value": stats["value"],
                "train/imitation_accuracy": stats["accuracy"], "train/samples_per_s": rate,
                **{f"analogy/{k}": v for k, v in am_terms.items()}})
        if options.eval_every and (iteration % options.eval_every == 0 or iteration == total):
            res, score = validate(model, options.eval_episodes, writer, iteration, log=say)
            history.append({"iteration": iteration, **{k: res[k] for k in ("success", "accuracy", "reward")}})
            if score > best_score:
                best_score = score
                save_checkpoint(out / "best.pt", model, model_cfg, {
                    "iteration": iteration, "validation": res, "samples": samples, "precision": options.precision,
                    "analogy": options.analogy, "offline": True, "bags": [str(b) for b in bags] if bags else []})
        if iteration % options.checkpoint_every == 0 or iteration == total:
            save_checkpoint(latest, model, model_cfg, {
                "iteration": iteration, "best_score": best_score, "samples": samples,
                "optimizer": optimizer.state_dict(), "analogy": options.analogy, "offline": True})
    if writer:
        writer.close()
    elapsed = time.time() - started
    done_iterations = iteration - started_iteration
    if not (out / "best.pt").exists() or not options.eval_every:
        save_checkpoint(out / "best.pt", model, model_cfg, {
            "iteration": iteration, "samples": samples, "precision": options.precision, "analogy": options.analogy,
            "offline": True})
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
        print(f"best checkpoint (by validation subtasks): {result['best']}; {result['iterations']} iterations, "
              f"{result['train_seconds']} s training ({result['samples_per_s']} samples/s), "
              f"{result['read_seconds']} s reading")
    return 0


__all__ = ["OfflineError", "OfflineOptions", "SubtaskDataset", "imitation_loss", "read_dataset", "train_offline",
           "vtrace"]
