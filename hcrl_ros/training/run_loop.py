"""The run every trainer carries out around its own rollout, loss and update, written once: the run's start
(device, precision, threads, seed, directory), resuming from RUN/latest.pt, the status line, TensorBoard (RUN/tb),
the periodic evaluation that keeps RUN/best.pt, RUN/latest.pt, and the run's timing (RUN/timing.json).

    out = start_run(options)
    ... the model ...
    run = RunLoop(options, out, total)
    optimizer = run.resume(model, make_optimizer)
    ... the worlds ...
    for iteration in run.iterations(evaluate, record={...}):
        ... rollout, loss, update ...
        run.iteration_done(samples, status=lambda: (line, scalars))
"""
from __future__ import annotations

import json
import math
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from hcrl_ros.agents.checkpoint import load_checkpoint, save_checkpoint
from hcrl_ros.device import describe_device, resolve_device
from hcrl_ros.precision import describe_precision, resolve_precision


def start_run(options) -> Path:
    """What every trainer does first (the RunOptions skeleton): its device and its precision (`auto` resolved,
    printed with the reason, and kept in `options` as a name, e.g. 'cuda:0', so that run.json and the
    checkpoints record it and the trainer moves its networks there), its torch threads, the run directory
    (where latest.pt resumes from), the seed. Returns the run directory. A ValueError (DeviceError) for a
    device this machine does not have, or bf16 asked for off the CPU, before anything is written."""
    device, reason = resolve_device(options.device)
    chosen = resolve_precision(options.precision, device.type)
    print(describe_device(device, reason), flush=True)
    print(describe_precision(options.precision, device.type), flush=True)
    options.device, options.precision = str(device), chosen
    torch.set_num_threads(options.threads)
    out = Path(options.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(options.seed)
    return out


class RunLoop:
    """One run's iterations, from 0 or from RUN/latest.pt up to `total`. Every `options.log_every` iterations
    (and at the end with `status_at_end`) the trainer's status line, with the steady samples/s, is printed and
    its scalars go to TensorBoard (neither with --no-log); every `options.eval_every` iterations and at the end
    (never with 0) the trainer's evaluation runs and RUN/best.pt keeps the best score; RUN/latest.pt is written
    every `options.checkpoint_every` iterations and at the end. `samples` counts what the run trained on, kept
    in the checkpoints as `count` (environment steps online, recorded samples offline), beside the device the
    run trained on (`options.device`, as start_run resolved it)."""

    def __init__(self, options, out: Path, total: int, *, count: str = "env_steps", status_at_end: bool = False):
        self.options, self.out, self.total = options, Path(out), total
        self.count, self.status_at_end = count, status_at_end
        self.latest = self.out / "latest.pt"
        self.iteration, self.best_score, self.samples = 0, -math.inf, 0
        self.resumed: dict = {}          # latest.pt's other entries when the run resumed
        self.model = self.optimizer = None
        self.writer = open_writer(options, self.out)
        self.clock: RunClock | None = None

    def saved(self, kind: str):
        """RUN/latest.pt (a checkpoint of that kind), or None for a fresh run."""
        return load_checkpoint(self.latest, kind) if self.latest.exists() else None

    def resume(self, model: torch.nn.Module, make_optimizer: Callable[[int], torch.optim.Optimizer]):
        """The optimizer the run goes on with: `make_optimizer(iteration)`, with latest.pt's state where the run
        resumes (its weights loaded into `model`, its iteration, best score and samples taken)."""
        self.model = model
        ckpt = self.saved(model.checkpoint_kind)
        if ckpt is not None:
            ckpt.load_into(model)
            self.resumed = ckpt.extra
            self.iteration, self.best_score = int(ckpt.extra["iteration"]), float(ckpt.extra["best_score"])
            self.samples = int(ckpt.extra[self.count])
        self.optimizer = make_optimizer(self.iteration)
        if ckpt is not None:
            self.optimizer.load_state_dict(ckpt.extra["optimizer"])
            print(f"resumed {self.latest} at iteration {self.iteration}", flush=True)
        return self.optimizer

    def iterations(self, evaluate: Callable[[int], tuple[float, dict]], record: dict,
                   latest_record: dict | None = None):
        """The iterations left, each to end with `iteration_done`. `evaluate(iteration)` -> (score, the entries
        best.pt keeps of it); `record`: what both checkpoints keep, `latest_record`: what latest.pt keeps too.
        The run's clock starts here; the writer is closed and timing.json written after the last."""
        self._evaluate, self._record, self._latest_record = evaluate, record, latest_record or {}
        self.clock = RunClock()
        while self.iteration < self.total:
            yield self.iteration
        self.close()

    def iteration_done(self, samples: int, status: Callable[[], tuple[str, dict]]) -> None:
        """After an iteration's update: `samples` it trained on; `status()` -> (the status line, its
        TensorBoard scalars), asked for only when one is due."""
        self.iteration += 1
        self.samples += samples
        self.clock.iteration_done(samples)
        options, iteration, last = self.options, self.iteration, self.iteration == self.total
        if options.log and (iteration % options.log_every == 0 or (self.status_at_end and last)):
            line, scalars = status()
            rate = self.clock.samples_per_s()
            print(f"{line} {rate:.0f} samples/s", flush=True)
            self.log({**scalars, "train/samples_per_s": rate})
        if options.eval_every and (iteration % options.eval_every == 0 or last):
            with self.clock.evaluation():
                score, entries = self._evaluate(iteration)
            if score > self.best_score:
                self.best_score = score
                self._save("best.pt", entries)
        if iteration % options.checkpoint_every == 0 or last:
            self._save("latest.pt", {"best_score": self.best_score, **self._latest_record,
                                     "optimizer": self.optimizer.state_dict()})

    def log(self, scalars: dict) -> None:
        log_scalars(self.writer, self.iteration, scalars)

    def _save(self, name: str, entries: dict) -> None:
        save_checkpoint(self.out / name, self.model, self.model.config, {
            "iteration": self.iteration, self.count: self.samples, "device": self.options.device, **self._record,
            **entries})

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.clock.write(self.out)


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
