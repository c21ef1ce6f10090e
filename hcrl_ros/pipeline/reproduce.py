"""`hcrl reproduce`: run the declared pipeline (pipelines/reproduce.toml) at a scale, for N seeds, into a run
directory; print the plan (`--dry-run`); write RUN/report.md and report.json; `--ship` the first seed's
models through `hcrl ship` (docs/design.md §7)."""
from __future__ import annotations

import importlib.util
import shlex
import signal
import subprocess
import sys
from pathlib import Path

from hcrl_ros.pipeline.declaration import DEFAULT_PIPELINE, Pipeline, PipelineError, load_pipeline, ship_source
from hcrl_ros.pipeline.report import write_report
from hcrl_ros.pipeline.runner import LocalExecutor, Plan, RayExecutor, RunLock, check_inputs_reachable, execute, \
    print_plan, select
from hcrl_ros.processes import StopSignals


def ship(pipeline: Pipeline, plan: Plan, models: Path, say=print) -> dict:
    """`hcrl ship` of each [[ship]] entry of the first seed into `models`; a meta controller's file records
    its subtask controller as the shipped file (models/NAME)."""
    sources = []
    for entry in pipeline.ship:
        run, name = ship_source(pipeline, entry)
        path = plan.directory(run) / name
        if not path.exists():
            raise PipelineError(f"--ship: {entry.file} comes from {path}, which does not exist (run phase "
                                f"{run.phase.name} first)")
        sources.append((entry, path))
    models.mkdir(parents=True, exist_ok=True)
    for entry, path in sources:
        cmd = [sys.executable, "-m", "hcrl_ros.cli", "ship", "--checkpoint", str(path), "--out",
               str(models / entry.file)]
        if entry.subtask:
            cmd += ["--subtask-checkpoint", str(models / entry.subtask)]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise PipelineError(f"--ship: {shlex.join(cmd[2:])} failed:\n{done.stderr[-2000:]}")
        say(f"shipped {done.stdout.strip().removeprefix('wrote ')} from {path}")
    return {"models": str(models), "files": [e.file for e, _ in sources]}


def _phases(text: str | None) -> list[str] | None:
    return [name.strip() for name in text.split(",") if name.strip()] if text else None


def main(args) -> int:
    # SIGTERM ends like Ctrl-C: the running phase is told, and recorded
    StopSignals(signals=(signal.SIGTERM,), raise_interrupt=True).install()
    try:
        pipeline = load_pipeline(args.pipeline)
        if args.only and args.start:
            raise PipelineError("--only and --from do not go together")
        if args.threads < 1 or (args.workers is not None and args.workers < 1):
            raise PipelineError("--threads and --workers must be >= 1")
        if (args.workers or args.ray_address) and importlib.util.find_spec("ray") is None:
            raise PipelineError("--workers and --ray-address need Ray: pip install '.[ray]'")
        run_dir = Path(args.run_dir or f"runs/reproduce-{args.scale}")
        plan = Plan(pipeline, args.scale, args.seeds, run_dir, threads=args.threads)
        selected = select(plan, _phases(args.only), args.start)
        plan.assess(selected[0])   # an unknown scale or a bad override fails here, before anything runs
    except PipelineError as e:
        print(f"hcrl reproduce: {e}", file=sys.stderr)
        return 2
    print(f"hcrl reproduce: {pipeline.path}, scale {args.scale}, {args.seeds} seed(s), {len(selected)} of "
          f"{len(plan.runs)} runs, run directory {run_dir}", flush=True)
    if args.dry_run:
        print_plan(plan, selected)
        return 0
    try:
        check_inputs_reachable(plan, selected)
        lock = RunLock(run_dir)
    except PipelineError as e:
        print(f"hcrl reproduce: {e}", file=sys.stderr)
        return 2
    outcome: dict[str, str] = {}
    shipped = None
    status = 0
    try:
        executor = RayExecutor(args.workers or 1, args.ray_address, args.threads) \
            if args.workers or args.ray_address else LocalExecutor()
        print(f"running {executor.where}, {args.threads} thread(s) per run", flush=True)
        try:
            outcome = execute(plan, selected, executor, say=lambda line: print(line, flush=True))
        finally:
            executor.close()
        status = 1 if any(v != "done" and v != "skipped" for v in outcome.values()) else 0
        if args.ship and status == 0:
            shipped = ship(pipeline, plan, Path(args.models))
    except PipelineError as e:
        print(f"hcrl reproduce: {e}", file=sys.stderr)
        status = status or 2
    except KeyboardInterrupt:
        print("interrupted: the same command continues where this stopped", file=sys.stderr)
        status = 130
    finally:
        report = write_report(plan, shipped)
        lock.release()
    counts: dict[str, int] = {}
    for value in outcome.values():
        counts[value] = counts.get(value, 0) + 1
    print(f"report: {report}" + (f" (runs: {', '.join(f'{n} {s}' for s, n in counts.items())})" if counts else ""))
    return status


def add_arguments(parser) -> None:
    parser.add_argument("--scale", default="paper",
                        help="budget: paper (the shipped models'), smoke (every phase, tiny budgets), toy (the wiring "
                             "only), or another [scale.NAME] of the pipeline file (default paper)")
    parser.add_argument("--seeds", type=int, default=1, help="run the learned phases for seeds 0..N-1 (default 1)")
    parser.add_argument("--run-dir", default=None, metavar="RUN",
                        help="run directory (default runs/reproduce-SCALE); rerun with the same one to continue")
    parser.add_argument("--only", default=None, metavar="PHASE[,PHASE]", help="run only these phases")
    parser.add_argument("--from", dest="start", default=None, metavar="PHASE", help="run this phase and every later one")
    parser.add_argument("--dry-run", action="store_true", help="print the plan: each run, whether it is done, its command")
    parser.add_argument("--threads", type=int, default=1, help="threads of each run (torch, OpenMP; default 1)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="run independent phases and seeds as tasks on a local Ray instance of N workers")
    parser.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="run them on the Ray cluster at ADDR (the run directory on a filesystem every node sees)")
    parser.add_argument("--ship", action="store_true",
                        help="at the end, write the first seed's models with hcrl ship into --models")
    parser.add_argument("--models", default="models", help="where --ship writes (default models)")
    parser.add_argument("--pipeline", default=DEFAULT_PIPELINE, help="pipeline file (default pipelines/reproduce.toml)")
