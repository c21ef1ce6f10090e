"""What every trainer shares: the actor-critic terms (GAE, A2C's losses), the update step (add the analogy
regularizer, back-propagate, clip, step), the run clock and resuming a run from its latest.pt."""
from __future__ import annotations

import json
import math
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from hcrl_ros.agents.checkpoint import load_checkpoint
from hcrl_ros.precision import describe_precision, resolve_precision

GRAD_CLIP_NORM = 40.0  # ours (the paper gives none): a bound for rare spikes, far above typical norms


def start_run(options) -> Path:
    """What every trainer does first (the RunOptions skeleton): its precision (`auto` resolved to what this CPU
    runs fastest, printed, and kept in `options` so that run.json and the checkpoints record it), its torch
    threads, the run directory (where latest.pt resumes from), the seed. Returns the run directory."""
    print(describe_precision(options.precision), flush=True)
    options.precision = resolve_precision(options.precision)
    torch.set_num_threads(options.threads)
    out = Path(options.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(options.seed)
    return out


class RunClock:
    """Where a run's time goes: wall and CPU seconds of its training iterations and of its evaluations, and the
    samples (environment steps) it trained on. The first iteration is kept apart (lazy initialisation), so
    `samples_per_s` is the steady rate of iterations 2.. without evaluations. Written to RUN/timing.json at
    the end of a run (`hcrl bench train` reads it)."""

    def __init__(self):
        self.started_wall, self.started_cpu = time.perf_counter(), time.process_time()
        self.iterations = self.samples = self.steady_samples = 0
        self.first_iteration_s: float | None = None
        self.eval_s = self.steady_eval_s = 0.0
        self._steady_from: float | None = None

    def iteration_done(self, samples: int) -> None:
        """Call after each iteration's update (an evaluation after it counts in the next one's window)."""
        now = time.perf_counter()
        self.iterations += 1
        self.samples += samples
        if self._steady_from is None:
            self.first_iteration_s = now - self.started_wall - self.eval_s
            self._steady_from, self._eval_before_steady = now, self.eval_s
        else:
            self.steady_samples += samples
            self.steady_eval_s = self.eval_s - self._eval_before_steady
        self._last = now

    @contextmanager
    def evaluation(self):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.eval_s += time.perf_counter() - start

    def samples_per_s(self) -> float:
        if self._steady_from is None or self.steady_samples == 0:
            return float("nan")
        return self.steady_samples / max(self._last - self._steady_from - self.steady_eval_s, 1e-9)

    def as_dict(self) -> dict:
        return {"iterations": self.iterations, "samples": self.samples,
                "wall_s": round(time.perf_counter() - self.started_wall, 3),
                "cpu_s": round(time.process_time() - self.started_cpu, 3),
                "eval_s": round(self.eval_s, 3), "first_iteration_s": self.first_iteration_s,
                "samples_per_s": self.samples_per_s()}

    def write(self, out: Path) -> None:
        (Path(out) / "timing.json").write_text(json.dumps(self.as_dict(), indent=2))


def open_writer(options, out: Path):
    """TensorBoard's SummaryWriter in RUN/tb, or None with --no-log."""
    if not options.log:
        return None
    from torch.utils.tensorboard import SummaryWriter
    return SummaryWriter(str(out / "tb"))


def log_scalars(writer, iteration: int, scalars: dict) -> None:
    """{tag: value} to TensorBoard at `iteration`; nothing without a writer."""
    if writer is not None:
        for tag, value in scalars.items():
            writer.add_scalar(tag, float(value), iteration)


class RecentEpisodes:
    """(return, success) of the last `keep` finished training episodes, for the status line."""

    def __init__(self, keep: int):
        self.keep, self.episodes = keep, []

    def add(self, finished: list[tuple[float, bool]]) -> None:
        self.episodes = (self.episodes + list(finished))[-self.keep:]

    def take(self, rollout) -> None:
        """Add the episodes a rollout (or driver) has finished since the last call, and clear its list."""
        self.add(rollout.finished)
        rollout.finished = []

    @property
    def success(self) -> float:
        return float(np.mean([s for _, s in self.episodes])) if self.episodes else float("nan")

    @property
    def mean_return(self) -> float:
        return float(np.mean([r for r, _ in self.episodes])) if self.episodes else float("nan")


def update(model: torch.nn.Module, optimizer: torch.optim.Optimizer, loss: torch.Tensor, regularizer=None,
           embed_fns=None) -> dict:
    """One optimizer step on `loss` (+ xi * L_AM on each of `embed_fns`, default `model.embed`, when a
    regularizer is given); returns the regularizer's detached terms, summed over the embeddings ({} without
    one)."""
    terms = {}
    if regularizer is not None:
        for embed in embed_fns or (model.embed,):
            am, these = regularizer.loss(embed)
            loss = loss + am
            terms = {k: terms.get(k, 0.0) + v for k, v in these.items()}
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP_NORM)
    optimizer.step()
    return terms


def resume(latest, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> tuple[int, float, int, dict]:
    """Load a run's resumable checkpoint `latest` (if it exists) into `model` and `optimizer`. Returns
    (iteration, best score, environment steps, the checkpoint's other entries): (0, -inf, 0, {}) for a
    fresh run."""
    if not latest.exists():
        return 0, -math.inf, 0, {}
    ckpt = load_checkpoint(latest, model.checkpoint_kind)
    ckpt.load_into(model)
    optimizer.load_state_dict(ckpt.extra["optimizer"])
    print(f"resumed {latest} at iteration {ckpt.extra['iteration']}", flush=True)
    return (int(ckpt.extra["iteration"]), float(ckpt.extra["best_score"]), int(ckpt.extra["env_steps"]),
            ckpt.extra)


def gae(reward, value, done, last_value, gamma: float, lam: float):
    """Generalized advantage estimation over [T, B] tensors; `done` cuts the bootstrap at episode ends."""
    T = reward.shape[0]
    adv = torch.zeros_like(reward)
    running = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(T)):
        alive = 1.0 - done[t].float()
        delta = reward[t] + gamma * next_value * alive - value[t]
        running = delta + gamma * lam * alive * running
        adv[t] = running
        next_value = value[t]
    return adv, adv + value


def normalized_gae(reward, value, done, last_value, gamma: float, lam: float):
    """`gae`, flattened to [T*B]: (advantages normalised to mean 0 and std 1, returns)."""
    adv, returns = gae(reward, value, done, last_value, gamma, lam)
    adv, returns = adv.reshape(-1), returns.reshape(-1)
    return (adv - adv.mean()) / (adv.std() + 1e-8), returns


def actor_critic_terms(logp_all, value, batch, train_cfg):
    """A2C with GAE on a rollout batch ([T, B] tensors from `SubtaskRollout.collect`), from the network's
    log-probabilities [T*B, 13] and values [T*B] on its states, with `train_cfg`'s gamma and gae_lambda
    (a SubtaskTrainingConfig): (policy-gradient loss with normalised advantages, value loss, entropy)."""
    adv, returns = normalized_gae(batch["reward"], batch["value"], batch["done"], batch["last_value"],
                                  train_cfg.gamma, train_cfg.gae_lambda)
    value_loss = 0.5 * (value - returns).pow(2).mean()
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    policy_loss = -(logp_all.gather(1, batch["action"].reshape(-1, 1)).squeeze(1) * adv).mean()
    return policy_loss, value_loss, entropy
