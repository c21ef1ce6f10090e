"""`hcrl bench train`: samples/s of every trainer's iteration, in each precision, beside its bare network.

A trainer's cell runs the real trainer (`train_subtask`, `train_meta`, `train_flat`) for a few iterations in a
temporary run directory and reads the steady rate from its RUN/timing.json (RunClock: iterations 2.., without
evaluations). Every trainer updates on `--batch` rows (environment steps) per iteration: num_envs x rollout
steps. The bare network is the same model (loaded from that run's latest.pt) doing forward + backward + Adam
on `--batch` rows of real observations and nothing else, timed in the same run and precision; the ratio
trainer / bare is what the rest of the trainer costs (world stepping, experts, the frozen subtask controller,
the analogy regulariser, logging). One torch thread (the trainers' default).

`--check --device cuda` is a device check anyone with a GPU can run (plain Python and PyTorch, no ROS): each
trainer a few iterations on that device and on the CPU from one seed, samples/s on each and how far apart the
trained weights come out.

`--threads 1,2,all` also times each trainer (precision auto) at each torch thread count, and as many
one-thread trainers side by side as the machine has cores (separate processes, started together): samples/s
per machine, to choose how a machine is best used (the trainers' --threads default follows it).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hcrl_ros.precision import autocast, cpu_description, describe_precision, resolve_precision

TRAINERS = ("subtask_distillation", "subtask_actor_critic", "meta_imitation", "meta_actor_critic", "flat")
TARGET_RATIO = 0.8  # the goal: a trainer at >= 0.8 of its bare network's rate


def _train(trainer: str, precision: str, batch: int, iterations: int, out: str, threads: int = 1,
           device: str = "cpu") -> Path:
    """Run `trainer` for `iterations` iterations of `batch` rows each; returns its latest.pt. On the CPU by
    default, as the bare network it is compared with (the precisions are the CPU's)."""
    from hcrl_ros.training.run_options import FlatRunOptions, MetaRunOptions, SubtaskRunOptions
    quiet = dict(out_dir=out, precision=precision, device=device, log=False, eval_every=10**9, eval_episodes=4,
                 checkpoint_every=10**9, threads=threads)
    if trainer.startswith("subtask"):
        from hcrl_ros.agents.config import SubtaskTrainingConfig
        from hcrl_ros.training.subtask import train_subtask
        distill = trainer == "subtask_distillation"
        steps = SubtaskRunOptions.distillation_rollout_steps if distill else SubtaskRunOptions.rollout_steps
        train_subtask(SubtaskTrainingConfig(), SubtaskRunOptions(
            **quiet, distillation_iterations=iterations if distill else 0,
            actor_critic_iterations=0 if distill else iterations, num_envs=max(1, batch // steps),
            analogy_pretrain_steps=0))
    elif trainer.startswith("meta"):
        from hcrl_ros.training.meta import train_meta
        imitation = trainer == "meta_imitation"
        train_meta(options=MetaRunOptions(
            **quiet, imitation_iterations=iterations if imitation else 0,
            actor_critic_iterations=0 if imitation else iterations,
            num_envs=max(1, batch // MetaRunOptions.rollout_steps),
            actor_critic_num_envs=max(1, batch // MetaRunOptions.actor_critic_rollout_steps)))
    else:
        from hcrl_ros.training.flat import train_flat
        train_flat(options=FlatRunOptions(**quiet, pretrain_iterations=iterations, imitation_iterations=0,
                                          num_envs=max(1, batch // FlatRunOptions.rollout_steps)))
    return Path(out) / "latest.pt"


def _bare_step(trainer: str, checkpoint: Path, batch: int, seed: int = 0):
    """(model, one-step closure) for the trainer's network alone: forward + backward + Adam on `batch` rows."""
    from hcrl_ros.world.world import BatchedWorld, WorldConfig
    world = BatchedWorld(batch, WorldConfig(split="train"), seed=seed)
    obs = torch.from_numpy(world.reset().copy())
    if trainer.startswith("subtask"):
        from hcrl_ros.agents.subtask_controller import SubtaskController
        model = SubtaskController.load(checkpoint)
        from hcrl_ros.world.tasks import KIND_VERB
        kind, target = world.current_kind_and_object()
        verb, target = torch.as_tensor(KIND_VERB[kind]), torch.as_tensor(target)

        def forward():
            out = model((obs, obs), verb, target)
            return out.logits.float().mean() + out.value.float().mean() + out.termination_logit.float().mean()
    else:
        if trainer.startswith("meta"):
            from hcrl_ros.agents.meta_controller import MetaController
            model = MetaController.load(checkpoint)
        else:
            from hcrl_ros.agents.flat_controller import FlatController
            model = FlatController.load(checkpoint)
        instructions, lengths = torch.from_numpy(world.instructions), torch.from_numpy(world.num_instructions)
        shift_index = torch.ones(batch, dtype=torch.long)
        if trainer.startswith("meta"):
            state, termination = model.initial_state(batch), torch.zeros(batch)

            def forward():
                memory, mask = model.encode_instructions(instructions, lengths)
                out = model(obs, termination, state, memory, mask, shift_index=shift_index)
                return sum(t.float().mean() for t in out[:5])
        else:
            def forward():
                memory, mask = model.encode_instructions(instructions, lengths)
                out = model((obs, obs), model.initial_state(memory), memory, mask, shift_index)
                return out.shift_logits.mean() + out.action_logits.float().mean() + out.value.float().mean()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    return forward, optimizer


def _bare_rate(trainer: str, checkpoint: Path, precision: str, batch: int, repeats: int) -> float:
    forward, optimizer = _bare_step(trainer, checkpoint, batch)
    times = []
    for i in range(repeats + 1):  # the first is warm-up
        start = time.perf_counter()
        with autocast(precision):
            loss = forward()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if i:
            times.append(time.perf_counter() - start)
    return batch / float(np.median(times))


def _trainer_rate(trainer: str, precision: str, batch: int, iterations: int, threads: int) -> float:
    """The steady samples/s of `trainer` run with `threads` torch threads (its RUN/timing.json)."""
    with tempfile.TemporaryDirectory(prefix="hcrl-bench-threads-") as out:
        _train(trainer, precision, batch, iterations, out, threads)
        return json.loads((Path(out) / "timing.json").read_text())["samples_per_s"]


def _side_by_side_rate(trainer: str, precision: str, batch: int, iterations: int, count: int) -> float:
    """samples/s of `count` one-thread trainers run together in separate processes, summed."""
    with multiprocessing.get_context("spawn").Pool(count) as pool:
        rates = pool.starmap(_trainer_rate, [(trainer, precision, batch, iterations, 1)] * count)
    return float(sum(rates))


def bench_threads(trainers, batch: int, iterations: int, threads_list: str, say) -> list[dict]:
    """Per trainer: samples/s at each torch thread count, and of one-thread trainers side by side, one a core."""
    cores = os.cpu_count() or 1
    counts = sorted({cores if t.strip() == "all" else int(t) for t in threads_list.split(",") if t.strip()})
    precision = resolve_precision("auto")
    say(f"threads, {precision}, {cores} cores: samples/s per machine")
    say(f"{'trainer':<22} " + " ".join(f"{f'{t} thread' + 's' * (t > 1):>12}" for t in counts)
        + f" {f'{cores} x 1 thread':>14}  best")
    cells = []
    for trainer in trainers:
        rates = {f"threads_{t}": _trainer_rate(trainer, precision, batch, iterations, t) for t in counts}
        rates[f"side_by_side_{cores}"] = _side_by_side_rate(trainer, precision, batch, iterations, cores)
        best = max(rates, key=rates.get)
        cells.append({"trainer": trainer, "precision": precision, **rates, "best": best})
        say(f"{trainer:<22} " + " ".join(f"{rates[f'threads_{t}']:>12.0f}" for t in counts)
            + f" {rates[f'side_by_side_{cores}']:>14.0f}  {best}")
    return cells


def _weights_apart(a: dict, b: dict) -> float:
    """The largest difference between two state dicts' floating-point tensors, relative to the largest
    magnitude of b's tensor (0.0: the same weights)."""
    worst = 0.0
    for name, x in a.items():
        if x.is_floating_point():
            y = b[name].float()
            worst = max(worst, float((x.float() - y).abs().max() / y.abs().max().clamp_min(1e-12)))
    return worst


def device_check(trainers, device: str, batch: int, iterations: int, say) -> list[dict]:
    """Each trainer `iterations` iterations on `device` and on the CPU from the same seed: samples/s on each and
    how far apart the trained weights are (the seeded draws are the CPU's on both, so apart only by the
    devices' arithmetic, and the rollouts that differences in it change)."""
    from hcrl_ros.agents.checkpoint import load_checkpoint
    from hcrl_ros.device import describe_device, resolve_device

    chosen, reason = resolve_device(device)
    say(f"device check: {describe_device(chosen, reason)} beside the CPU; fp32, batch {batch}, {iterations} "
        f"iterations a trainer")
    say(f"{'trainer':<22} {f'{chosen} samples/s':>20} {'cpu samples/s':>15} {'ratio':>6} {'weights apart':>14}")
    cells = []
    for trainer in trainers:
        runs = []  # (samples/s, trained weights) on the device, then on the CPU
        for where in (str(chosen), "cpu"):
            with tempfile.TemporaryDirectory(prefix="hcrl-device-check-") as out:
                latest = _train(trainer, "fp32", batch, iterations, out, device=where)
                rate = json.loads((Path(out) / "timing.json").read_text())["samples_per_s"]
                runs.append((rate, load_checkpoint(latest, None, map_location="cpu").state_dict))
        (rate, weights), (cpu_rate, cpu_weights) = runs
        cell = {"trainer": trainer, "device": str(chosen), "samples_per_s": rate, "cpu_samples_per_s": cpu_rate,
                "weights_apart": _weights_apart(weights, cpu_weights)}
        cells.append(cell)
        say(f"{trainer:<22} {rate:>20.0f} {cpu_rate:>15.0f} {rate / cpu_rate:>6.2f} {cell['weights_apart']:>14.2e}")
    return cells


def bench_train(args: argparse.Namespace) -> dict:
    torch.set_num_threads(1)
    trainers = TRAINERS if args.trainers == "all" else tuple(t.strip() for t in args.trainers.split(","))
    unknown = [t for t in trainers if t not in TRAINERS]
    if unknown:
        raise SystemExit(f"hcrl bench train: unknown trainer(s) {', '.join(unknown)} (known: {', '.join(TRAINERS)})")
    say = (lambda text: None) if args.json else lambda text: print(text, flush=True)
    if getattr(args, "check", False):
        return {"device_check": device_check(trainers, args.device, args.batch, args.iterations, say)}
    precisions = tuple(resolve_precision(p.strip()) for p in args.precisions.split(","))
    cpu = cpu_description()
    result = {"cpu": cpu, "auto": resolve_precision("auto"), "batch": args.batch, "iterations": args.iterations,
              "cells": []}
    if not args.json:
        print(f"CPU {cpu['model']}, native bf16: {', '.join(cpu['native_bf16_flags']) or 'none'}; "
              f"{describe_precision('auto')}; batch {args.batch} rows per update, {args.iterations} iterations "
              f"per trainer cell (the first not timed), one thread")
        print(f"{'trainer':<22} {'precision':<9} {'trainer samples/s':>18} {'bare samples/s':>15} {'ratio':>6}")
    for trainer in trainers:
        for precision in precisions:
            with tempfile.TemporaryDirectory(prefix="hcrl-bench-train-") as out:
                started = time.perf_counter()
                latest = _train(trainer, precision, args.batch, args.iterations, out)
                timing = json.loads((Path(out) / "timing.json").read_text())
                bare = _bare_rate(trainer, latest, precision, args.batch, max(3, args.iterations - 1))
            cell = {"trainer": trainer, "precision": precision, "samples_per_s": timing["samples_per_s"],
                    "bare_samples_per_s": bare, "ratio": timing["samples_per_s"] / bare,
                    "first_iteration_s": timing["first_iteration_s"], "eval_s": timing["eval_s"],
                    "wall_s": round(time.perf_counter() - started, 1)}
            result["cells"].append(cell)
            if not args.json:
                print(f"{trainer:<22} {precision:<9} {cell['samples_per_s']:>18.0f} {bare:>15.0f} "
                      f"{cell['ratio']:>6.2f}", flush=True)
    if not args.json:
        for trainer in trainers:
            cells = {c["precision"]: c for c in result["cells"] if c["trainer"] == trainer}
            if len(cells) > 1:
                fastest = max(cells, key=lambda p: cells[p]["samples_per_s"])
                print(f"{trainer}: fastest here {fastest}; auto picks {result['auto']}"
                      f"{'' if fastest == result['auto'] else ' (not the fastest)'}")
        below = [c for c in result["cells"] if c["precision"] == result["auto"] and c["ratio"] < TARGET_RATIO]
        print(f"trainers below {TARGET_RATIO} of their bare network in {result['auto']}: "
              f"{', '.join(c['trainer'] for c in below) or 'none'}")
    if args.threads:
        result["threads"] = bench_threads(trainers, args.batch, args.iterations, args.threads, say)
    return result
