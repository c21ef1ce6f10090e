"""The offline trainer: learning a controller from recorded bags (`hcrl train-offline`), the subtask
controller (--controller subtask, offline_subtask.py) or the meta controller (--controller meta, offline_meta.py).

    hcrl run --episodes 1000 --split train --bag bags/expert       # record the experts through the nodes
    hcrl train-offline --bags bags/expert --controller subtask --out runs/offline --iterations 3000
    hcrl eval-subtask --checkpoint runs/offline/best.pt --set seen

Input: episodes rebuilt exactly from the bags (offline_core.read_dataset, streamed; broken episodes skipped and
counted by reason), packed into the learner's dataset, the only thing held in memory.

Habits shared with the online trainer (hcrl_ros.training.subtask, whose helpers are reused): one torch thread,
the run's device and precision (--device, --precision), Adam, gradient clipping at 40, a one-line status every
--log-every iterations, TensorBoard under OUT/tb, validation (the 6 validation subtasks) every --eval-every
iterations keeping OUT/best.pt, and a resumable OUT/latest.pt (model, optimizer, iteration) from which a second
run with the same --out continues.

The run is here (train_offline: reading, a fresh, --init or resumed model, the analogy regularizer (a fresh
model's embedding pre-trained to it first, --analogy-pretrain-steps, as online), Adam per phase, and the
training/run_loop.py run); what the learners share is offline_core.py. A learner (offline_subtask.SubtaskLearner,
offline_meta.MetaLearner) says what its dataset, model, losses and validation are.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from hcrl_ros.agents.analogy import AnalogyRegularizer
from hcrl_ros.agents.checkpoint import CheckpointError, save_checkpoint
from hcrl_ros.options import from_args
from hcrl_ros.training.offline_core import OfflineError, StepDataset, read_dataset
from hcrl_ros.training.offline_meta import MetaLearner
from hcrl_ros.training.offline_subtask import SubtaskLearner
from hcrl_ros.training.optim import update
from hcrl_ros.training.run_loop import RunLoop, start_run
from hcrl_ros.training.run_options import OFFLINE_CONTROLLERS, OfflineOptions


# ---------------------------------------------------------------------------------------------- the run
def make_learner(options: OfflineOptions, train_cfg=None):
    """The learner of `options.controller` (its checkpoints, e.g. the meta learner's frozen subtask controller, are
    loaded here, so a bad one fails before the bags are read)."""
    if options.controller == "subtask":
        return SubtaskLearner(options, train_cfg)
    if options.controller == "meta":
        return MetaLearner(options, train_cfg)
    raise OfflineError(f"unknown controller {options.controller!r} (known: {', '.join(OFFLINE_CONTROLLERS)})")


def _tag(stat: str) -> str:
    return f"train/{stat}" if stat.endswith("accuracy") else f"loss/{stat}"


def _read(bags, learner, options: OfflineOptions, say):
    """The learner's dataset of the bags, the reading's report and its seconds; refuses a dataset with no steps."""
    t0 = time.time()
    dataset, report = read_dataset(bags, learner.new_dataset(), options.max_episodes,
                                   progress_every=10.0 if options.log else 0.0)
    read_s = time.time() - t0
    say(f"[offline] read {report.line()} in {read_s:.1f} s ({report.messages / max(read_s, 1e-9):.0f} msg/s)",
        flush=True)
    for d in report.details[:5]:
        say(f"  skipped {d[0]} episode {d[1]}: {d[2]} ({d[3]})", flush=True)
    if dataset.num_steps == 0 and report.skipped["world_3d"]:
        raise OfflineError(f"3D episodes are not trainable offline yet: the bags hold {report.skipped['world_3d']} "
                           f"(the offline trainer learns the 2D subtask controller)")
    return dataset, report, read_s


def train_offline(bags, options: OfflineOptions = OfflineOptions(), train_cfg=None,
                  dataset: StepDataset | None = None) -> dict:
    """Read the bags (unless `dataset` is given), train the learner, return a summary dict (paths, figures,
    report). `train_cfg`: the learner's hyperparameters (SubtaskTrainingConfig, or MetaTrainingConfig for
    --controller meta; default: theirs)."""
    learner = make_learner(options, train_cfg)
    out = start_run(options)
    say = print if options.log else (lambda *a, **k: None)
    dataset, report, read_s = (dataset, None, 0.0) if dataset is not None else _read(bags, learner, options, say)
    if dataset.num_steps == 0:
        raise OfflineError(learner.empty(dataset) + (f"; read: {report.line()}" if report else ""))
    say(f"[offline] {options.controller} dataset: {learner.describe(dataset)}, {dataset.nbytes() / 2**20:.1f} MiB",
        flush=True)

    n_distill = int(options.iterations)
    run = RunLoop(options, out, n_distill + int(options.ac_iterations), count="samples", status_at_end=True)
    # A latest.pt in OUT resumes, its own shape (and wins over --init).
    saved = run.saved(learner.model_class.checkpoint_kind)
    model = learner.model_class(learner.model_class.config_class.from_dict(saved.config)) if saved \
        else learner.new_model()
    model.to(options.device)
    optimizer = run.resume(model, lambda it: torch.optim.Adam(
        model.parameters(), lr=learner.lr_distill if it < n_distill else learner.lr_ac))
    learner.check_model(model)
    regularizer = (AnalogyRegularizer(learner.analogy_config, seed=options.seed + run.iteration) if options.analogy
                   else None)
    embeddings = learner.embeddings(model)
    if regularizer is not None and run.iteration == 0 and options.analogy_pretrain_steps and not options.init:
        for embed, parameters in embeddings:
            terms = regularizer.pretrain(embed, parameters, options.analogy_pretrain_steps)
            say(f"[offline] analogy pre-training of the subtask embedding: {terms}", flush=True)
    rng = np.random.default_rng(options.seed * 1000 + run.iteration)
    bag_names = [str(b) for b in bags] if bags else []
    run_info = {"options": asdict(options), "bags": bag_names or None, "train_config": learner.cfg.to_dict(),
                "reading": report.as_dict() if report else None, "dataset": learner.record(dataset)}
    (out / "run.json").write_text(json.dumps(run_info, indent=2))
    history: list[dict] = []
    stats: dict = {}

    def evaluate(iteration):
        res, score, kept = learner.validate(model, options.eval_episodes, run.writer, iteration, say)
        history.append({"iteration": iteration, **kept})
        return score, {"validation": res, "bags": bag_names}

    record = {"precision": options.precision, "analogy": options.analogy, "offline": True, **learner.checkpoint_extra}
    for iteration in run.iterations(evaluate, record):
        distilling = iteration < n_distill
        if iteration == n_distill and optimizer.param_groups[0]["lr"] != learner.lr_ac:
            optimizer = run.optimizer = torch.optim.Adam(model.parameters(), lr=learner.lr_ac)
        if distilling:
            loss, stats, samples = learner.distill(model, dataset, rng, int(options.batch_size))
        else:
            loss, stats, samples = learner.actor_critic(model, dataset, rng, int(options.batch_size),
                                                       max(1, int(options.horizon)), iteration - n_distill)
        am_terms = update(model, optimizer, loss, regularizer, [embed for embed, _ in embeddings])
        stats["am"] = float(am_terms.get("am", 0.0))
        run.iteration_done(samples, lambda: (
            f"[offline {'distill' if distilling else 'vtrace'}] it {run.iteration}/{run.total} samples {run.samples} "
            + " ".join(f"{k} {v:.4f}" for k, v in stats.items()),
            {**{_tag(k): v for k, v in stats.items() if k != "am"},
             **{f"analogy/{k}": v for k, v in am_terms.items()}}))
    if not (out / "best.pt").exists() or not options.eval_every:
        save_checkpoint(out / "best.pt", model, model.config, {"iteration": run.iteration, "samples": run.samples,
                                                               "device": options.device, "bags": bag_names,
                                                               **record})
    timing = run.clock.as_dict()
    return {"best": str(out / "best.pt"), "latest": str(run.latest), "iterations": run.iteration,
            "train_seconds": round(timing["wall_s"], 1), "read_seconds": round(read_s, 1),
            "samples_per_s": (round(timing["samples"] / max(timing["wall_s"], 1e-6), 1) if timing["iterations"]
                              else None),
            "last": stats, "validation": history, "reading": report.as_dict() if report else None,
            "dataset_steps": dataset.num_steps, "dataset_episodes": dataset.episodes}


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


__all__ = ["OfflineOptions", "make_learner", "train_offline"]
