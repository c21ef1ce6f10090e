"""Running the declared pipeline (docs/design.md §7): each run of a phase is `python -m hcrl_ros.cli COMMAND
...` in a subprocess of its own (its thread count, its process group, killable), in RUN/<key>/ with its
output in log.txt and its record in phase.json.

- **Skip**: a run is done when its phase.json says it ended well, its outputs exist, and its digest (the
  command, its arguments with paths relative to the run directory, and the sha256 of every input file) is
  the one recorded then. The code's version is recorded (git commit) but not in the digest: a commit that
  changes no result must not throw away hours of training; delete RUN/<key> to redo a run after a change.
- **Resume**: a run that was cut off (killed, interrupted, failed) with the same digest runs again in the
  same directory, and the trainers continue from their latest.pt. A run whose digest changed starts afresh,
  its old files moved to RUN/superseded/.
- **Where the time goes**: per attempt the child's wall-clock and CPU time (its resource usage from wait4),
  peak memory; per run the environment steps of its checkpoint and the trainer's steady samples/s
  (RUN/<key>/timing.json, `RunClock`).
- **Scale-out**: with `workers` or `ray_address`, runs whose inputs are made go to Ray as tasks (one CPU per
  thread each); without, one after another in this process.
"""
from __future__ import annotations

import datetime
import fcntl
import hashlib
import json
import math
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hcrl_ros.pipeline.declaration import RUN, Pipeline, PipelineError, Run, expand, producers, resolve
from hcrl_ros.processes import die_with_parent

PHASE_RECORD = "phase.json"
LOG = "log.txt"
SUPERSEDED = "superseded"
REPO_ROOT = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------------------------------------- records
def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def digest_of(command: str, argv: list[str], inputs: dict[str, str]) -> str:
    """The digest of a run: its command, its arguments as written with RUN for the run directory, and
    {input path (RUN/...): sha256 of its content}."""
    text = json.dumps({"format": 1, "command": command, "argv": argv, "inputs": inputs}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def read_record(directory: Path) -> dict | None:
    try:
        return json.loads((directory / PHASE_RECORD).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _write_record(directory: Path, record: dict) -> None:
    tmp = directory / (PHASE_RECORD + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, default=_json_default))
    os.replace(tmp, directory / PHASE_RECORD)


def _json_default(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    raise TypeError(f"not JSON: {type(value).__name__}")


def now_iso() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def code_version() -> dict:
    """The git commit of this checkout and whether it has uncommitted changes (None outside git)."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                                timeout=30).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=30).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": dirty if commit else None}


# ---------------------------------------------------------------------------------------------- one run
@dataclass
class Task:
    """Everything a run needs, as plain values (it goes to a Ray worker as is)."""
    key: str
    directory: str
    command: str
    argv: list[str]            # as executed (paths under the run directory as given)
    recorded_argv: list[str]   # as digested (RUN/...)
    inputs: dict[str, str]     # RUN/... -> sha256
    digest: str
    outputs: list[str]
    stdout: str | None
    threads: int
    cwd: str
    code: dict
    phase: str
    seed: int | None
    replica: int | None

    def command_line(self) -> list[str]:
        argv = list(self.argv)
        if self.threads != 1 and self.command.startswith("train-"):
            argv += ["--threads", str(self.threads)]   # how it runs, not what it computes: not digested
        return [sys.executable, "-m", "hcrl_ros.cli", self.command, *argv]


def _close_cut_off_attempts(record: dict, directory: Path) -> None:
    """Attempts still 'running' in a record were cut off with their runner: their wall-clock is estimated
    up to the log's last write, their CPU time is not known."""
    log = directory / LOG
    for attempt in record.get("attempts", []):
        if attempt.get("status") == "running":
            attempt["status"] = "cut off"
            if log.exists():
                started = datetime.datetime.fromisoformat(attempt["started"]).timestamp()
                attempt["wall_s"] = round(max(0.0, log.stat().st_mtime - started), 1)


def _checkpoint_figures(directory: Path, outputs: list[str]) -> dict:
    """What a run's checkpoints record of it: iteration, environment steps, and the trainer's own validation
    or evaluation figures (from each .pt output's `extra`)."""
    from hcrl_ros.agents.checkpoint import CheckpointError, load_checkpoint
    figures = {}
    for name in outputs:
        if not name.endswith(".pt"):
            continue
        try:
            extra = load_checkpoint(directory / name, None).extra
        except CheckpointError:
            continue
        kept = {k: extra[k] for k in ("iteration", "env_steps", "validation", "eval", "eval_split", "precision")
                if k in extra}
        if kept:
            figures[name] = kept
    return figures


def run_task(task: Task) -> dict:
    """Run one phase run to its end (in this process or a Ray worker) and return its record."""
    directory = Path(task.directory)
    directory.mkdir(parents=True, exist_ok=True)
    record = read_record(directory)
    if record is None or record.get("digest") != task.digest:
        record = {"attempts": []}
    _close_cut_off_attempts(record, directory)
    record.update(phase=task.phase, seed=task.seed, replica=task.replica, key=task.key, command=task.command,
                  argv=task.recorded_argv, inputs=task.inputs, digest=task.digest, status="running")
    attempt = {"started": now_iso(), "status": "running", "host": socket.gethostname(), "threads": task.threads,
               "code": task.code}
    record["attempts"].append(attempt)
    _write_record(directory, record)
    cmd = task.command_line()
    env = {**os.environ, "OMP_NUM_THREADS": str(task.threads), "PYTHONUNBUFFERED": "1"}
    started = time.monotonic()
    with open(directory / LOG, "ab") as log:
        log.write(f"--- attempt {len(record['attempts'])}, {attempt['started']}: "
                  f"hcrl {shlex.join(cmd[3:])}\n".encode())
        log.flush()
        out = open(directory / task.stdout, "wb") if task.stdout else log
        try:
            # no trainer outlives a killed runner
            child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=log, cwd=task.cwd, env=env,
                                     preexec_fn=die_with_parent)
            try:
                _, status, usage = os.wait4(child.pid, 0)
            except KeyboardInterrupt:
                # Ctrl-C reached the child too (one process group); SIGTERM did not: pass it on, then wait
                child.send_signal(signal.SIGINT)
                try:
                    child.wait(60)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait()
                attempt.update(status="interrupted", finished=now_iso(), wall_s=round(time.monotonic() - started, 1),
                               returncode=child.returncode)
                record["status"] = "interrupted"
                _write_record(directory, record)
                raise
            child.returncode = os.waitstatus_to_exitcode(status)
        finally:
            if out is not log:
                out.close()
    attempt.update(finished=now_iso(), wall_s=round(time.monotonic() - started, 1),
                   cpu_s=round(usage.ru_utime + usage.ru_stime, 1), max_rss_mib=round(usage.ru_maxrss / 1024, 1),
                   returncode=child.returncode)
    missing = [name for name in task.outputs if not (directory / name).exists()]
    if child.returncode != 0:
        attempt["status"] = record["status"] = "failed"
    elif missing:
        attempt["status"] = record["status"] = "failed"
        attempt["error"] = f"exited 0 without making {', '.join(missing)}"
    else:
        attempt["status"] = record["status"] = "done"
        record["outputs"] = {name: file_sha256(directory / name) for name in task.outputs}
        record["figures"] = _checkpoint_figures(directory, task.outputs)
        timing = directory / "timing.json"   # the trainer's RunClock, written at the end of this attempt
        record["timing"] = (json.loads(timing.read_text())
                            if timing.exists() and timing.stat().st_mtime >= time.time() - attempt["wall_s"] - 1
                            else None)
    _summarise(record)
    _write_record(directory, record)
    return record


def _summarise(record: dict) -> None:
    """Totals over the attempts, and the figures the report shows per run."""
    attempts = record.get("attempts", [])
    record["wall_s"] = round(sum(a.get("wall_s") or 0.0 for a in attempts), 1)
    record["cpu_s"] = round(sum(a.get("cpu_s") or 0.0 for a in attempts), 1)
    steps = [f["env_steps"] for f in record.get("figures", {}).values() if "env_steps" in f]
    record["env_steps"] = max(steps) if steps else None   # the checkpoint's count: every attempt's steps
    timing = record.get("timing") or {}
    rate = timing.get("samples_per_s")
    record["samples_per_s"] = round(rate, 1) if isinstance(rate, (int, float)) and math.isfinite(rate) else None


# ---------------------------------------------------------------------------------------------- planning
DONE, RESUME, RESTART, FRESH, WAITING = "done", "resume", "restart", "to run", "waiting for inputs"


@dataclass
class Planned:
    run: Run
    state: str
    task: Task | None          # None while an input is missing
    missing: list[str]


class Plan:
    """The runs of a pipeline at a scale and number of seeds, over one run directory."""

    def __init__(self, pipeline: Pipeline, scale: str, seeds: int, run_dir: str | Path, threads: int = 1):
        self.pipeline, self.scale, self.seeds, self.threads = pipeline, scale, seeds, threads
        self.run_dir = Path(run_dir)
        self.runs = expand(pipeline, seeds)
        self.code = code_version()
        self._hashes: dict[tuple, str] = {}

    def directory(self, run: Run) -> Path:
        return self.run_dir / run.key

    def _sha(self, path: Path) -> str:
        stat = path.stat()
        key = (str(path), stat.st_mtime_ns, stat.st_size)
        if key not in self._hashes:
            self._hashes[key] = file_sha256(path)
        return self._hashes[key]

    def inputs(self, run: Run) -> dict[str, Run]:
        return resolve(self.pipeline, run, self.scale, RUN)[1]

    def assess(self, run: Run) -> Planned:
        """Its state now: done, resume, restart or to run; or waiting for inputs (its digest unknown)."""
        recorded, inputs = resolve(self.pipeline, run, self.scale, RUN)
        argv, _ = resolve(self.pipeline, run, self.scale, str(self.run_dir))
        missing = [p for p in inputs if not (self.run_dir / p[len(RUN) + 1:]).exists()]
        if missing:
            return Planned(run, WAITING, None, missing)
        hashes = {p: self._sha(self.run_dir / p[len(RUN) + 1:]) for p in inputs}
        digest = digest_of(run.phase.command, recorded, hashes)
        directory = self.directory(run)
        task = Task(key=run.key, directory=str(directory), command=run.phase.command, argv=argv,
                    recorded_argv=recorded, inputs=hashes, digest=digest, outputs=list(run.phase.outputs),
                    stdout=run.phase.stdout, threads=self.threads, cwd=os.getcwd(), code=self.code,
                    phase=run.phase.name, seed=run.seed, replica=run.replica)
        record = read_record(directory)
        if record is None:
            has_files = directory.exists() and any(directory.iterdir())
            return Planned(run, RESTART if has_files else FRESH, task, [])
        if record.get("digest") != digest:
            return Planned(run, RESTART, task, [])
        outputs_there = all((directory / name).exists() for name in run.phase.outputs)
        return Planned(run, DONE if record.get("status") == "done" and outputs_there else RESUME, task, [])

    def prepare(self, planned: Planned) -> str | None:
        """Before a run starts afresh: move its old files to RUN/superseded/. Returns where, or None."""
        directory = self.directory(planned.run)
        if planned.state != RESTART or not directory.exists():
            return None
        old = read_record(directory) or {}
        target = self.run_dir / SUPERSEDED / f"{planned.run.key}-{(old.get('digest') or 'unrecorded')[:8]}"
        n = 1
        while target.exists():
            n += 1
            target = target.with_name(f"{target.name.split('~')[0]}~{n}")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(directory), str(target))
        return str(target)


def select(plan: Plan, only: list[str] | None = None, start: str | None = None) -> list[Run]:
    """The runs to consider: all, those of the phases in `only`, or those of `start` and every later phase."""
    names = [p.name for p in plan.pipeline.phases]
    for name in (only or []) + ([start] if start else []):
        plan.pipeline.phase(name)   # a clear error for an unknown name
    if only:
        return [r for r in plan.runs if r.phase.name in only]
    if start:
        later = set(names[names.index(start):])
        return [r for r in plan.runs if r.phase.name in later]
    return list(plan.runs)


def check_inputs_reachable(plan: Plan, selected: list[Run]) -> None:
    """Every input of a selected run is made by a selected run or is there already; else a PipelineError
    naming the file and the phase that makes it."""
    chosen = {r.key for r in selected}
    for run in selected:
        for path, producer in plan.inputs(run).items():
            if producer.key not in chosen and not (plan.run_dir / path[len(RUN) + 1:]).exists():
                raise PipelineError(f"phase {run.key} needs {path}, which phase {producer.phase.name} makes: "
                                    f"run it too (it is not selected and {producer.key} has not made it)")


# ---------------------------------------------------------------------------------------------- executors
class LocalExecutor:
    """One run at a time, in this process's child."""
    where = "one after another"

    def __init__(self):
        self._done: list[tuple[Task, dict | BaseException]] = []

    def free(self) -> bool:
        return not self._done

    def submit(self, task: Task) -> None:
        self._done.append((task, run_task(task)))

    def running(self) -> int:
        return len(self._done)

    def wait_one(self) -> tuple[Task, dict | BaseException]:
        return self._done.pop()

    def close(self) -> None:
        pass


class RayExecutor:
    """Runs as Ray tasks, each asking for one CPU per thread: a local Ray instance of `workers` x threads
    CPUs, or the cluster at `address`. The run directory must be one path that every node sees."""

    def __init__(self, workers: int | None, address: str | None, threads: int):
        import ray   # the optional extra: `hcrl reproduce` checks that it is there first
        self.ray = ray
        if address:
            ray.init(address=address, log_to_driver=False, logging_level="WARNING")
            self.where = f"on the Ray cluster at {address}"
        else:
            ray.init(num_cpus=workers * threads, include_dashboard=False, log_to_driver=False,
                     logging_level="WARNING", object_store_memory=200 * 2**20)
            self.where = f"on a local Ray instance, {workers} workers"
        self.remote = ray.remote(num_cpus=threads, max_retries=0)(run_task)
        self.pending: dict = {}

    def free(self) -> bool:
        return True   # Ray queues what its CPUs cannot take yet

    def submit(self, task: Task) -> None:
        self.pending[self.remote.remote(task)] = task

    def running(self) -> int:
        return len(self.pending)

    def wait_one(self) -> tuple[Task, dict | BaseException]:
        [ref], _ = self.ray.wait(list(self.pending), num_returns=1)
        task = self.pending.pop(ref)
        try:
            return task, self.ray.get(ref)
        except Exception as e:   # the task's own failure (the command's failure is a record)
            return task, e

    def close(self) -> None:
        for ref in self.pending:
            self.ray.cancel(ref, force=True)
        self.ray.shutdown()


# ---------------------------------------------------------------------------------------------- running
def duration(seconds: float | None) -> str:
    if seconds is None:
        return "—"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s" if m else f"{s}s"


def steps_text(steps: int) -> str:
    return f"{steps / 1e6:.2f} M" if steps >= 1e6 else f"{steps:,}"


def _ended_line(record: dict) -> str:
    parts = [f"{record['status']} in {duration(record['attempts'][-1].get('wall_s'))}",
             f"CPU {duration(record['attempts'][-1].get('cpu_s'))}"]
    if record.get("env_steps"):
        parts.append(f"{steps_text(record['env_steps'])} env steps")
    if record.get("samples_per_s"):
        parts.append(f"{record['samples_per_s']:,.0f} samples/s")
    return ", ".join(parts)


class RunLock:
    """One `hcrl reproduce` per run directory at a time (flock on RUN/.lock)."""

    def __init__(self, run_dir: Path):
        run_dir.mkdir(parents=True, exist_ok=True)
        self.file = open(run_dir / ".lock", "w")
        try:
            fcntl.flock(self.file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.file.close()
            raise PipelineError(f"another hcrl reproduce is running in {run_dir}") from None

    def release(self):
        self.file.close()


def execute(plan: Plan, selected: list[Run], executor, say=print) -> dict[str, str]:
    """Run the selected runs, each once its inputs' makers have ended well; skip those done. Stops starting
    runs at the first failure (those running end). Returns {key: done | skipped | failed | blocked | not
    started}. A KeyboardInterrupt (Ctrl-C, SIGTERM) propagates after the running runs are recorded."""
    outcome: dict[str, str] = {}
    chosen = {r.key for r in selected}
    pending = list(selected)
    total = len(selected)
    number = {r.key: i + 1 for i, r in enumerate(selected)}
    failed = False

    def tag(run):
        return f"[{number[run.key]:>{len(str(total))}}/{total}] {run.key}"

    while pending or executor.running():
        for run in list(pending):
            upstream = {p.key for name in run.phase.references() for p in producers(plan.pipeline, run, name)}
            upstream &= chosen
            if any(outcome.get(k) in ("failed", "blocked") for k in upstream):
                outcome[run.key] = "blocked"
                pending.remove(run)
                say(f"{tag(run)}: not run: an input's phase failed")
                continue
            if failed or not executor.free():
                continue
            if not all(outcome.get(k) in ("done", "skipped") for k in upstream):
                continue
            planned = plan.assess(run)
            pending.remove(run)
            if planned.state == DONE:
                outcome[run.key] = "skipped"
                say(f"{tag(run)}: done already (digest {planned.task.digest[:12]})")
                continue
            if planned.state == WAITING:   # an input a run that ended well did not make
                outcome[run.key] = "failed"
                failed = True
                say(f"{tag(run)}: cannot start: missing {', '.join(planned.missing)}")
                continue
            moved = plan.prepare(planned)
            note = ""
            if planned.state == RESUME:
                note = " (resumes from its files)"
            elif moved:
                note = f" (its arguments or inputs changed: the old files moved to {moved})"
            say(f"{tag(run)}: start{note}: hcrl {shlex.join([run.phase.command, *planned.task.argv])}")
            executor.submit(planned.task)
        if not executor.running():
            break
        task, result = executor.wait_one()
        run = next(r for r in selected if r.key == task.key)
        if isinstance(result, BaseException):
            outcome[task.key] = "failed"
            say(f"{tag(run)}: failed: {type(result).__name__}: {result}")
        else:
            outcome[task.key] = "done" if result["status"] == "done" else "failed"
            say(f"{tag(run)}: {_ended_line(result)}")
            if result["status"] != "done":
                log = Path(task.directory) / LOG
                tail = log.read_text(errors="replace").splitlines()[-5:] if log.exists() else []
                error = result["attempts"][-1].get("error")
                say(f"    exit {result['attempts'][-1].get('returncode')}{': ' + error if error else ''}; "
                    f"its log {log}:" + "".join(f"\n    | {line}" for line in tail))
        failed = failed or outcome[task.key] == "failed"
    for run in pending:
        outcome.setdefault(run.key, "not started")
    if pending:
        say(f"stopped at the first failure: {len(pending)} run(s) not started")
    return outcome


def print_plan(plan: Plan, selected: list[Run], say=print) -> None:
    """--dry-run: every selected run, its state and command; a run whose inputs' makers will run is to be
    rechecked then (its digest may change)."""
    to_run: set[str] = set()
    counts: dict[str, int] = {}
    width = max(len(r.key) for r in selected)
    for run in selected:
        planned = plan.assess(run)
        upstream = {p.key for name in run.phase.references() for p in producers(plan.pipeline, run, name)}
        state = planned.state
        if state == DONE and upstream & to_run:
            state = "recheck"
        if state != DONE:
            to_run.add(run.key)
        counts[state] = counts.get(state, 0) + 1
        argv = planned.task.argv if planned.task else resolve(plan.pipeline, run, plan.scale, str(plan.run_dir))[0]
        extra = ""
        if state == DONE:
            record = read_record(plan.directory(run)) or {}
            commit = ((record.get("attempts") or [{}])[-1].get("code") or {}).get("commit")
            extra = f"  [{duration(record.get('wall_s'))}" + (f", commit {commit[:8]}" if commit else "") + "]"
        say(f"  {run.key:<{width}}  {state:<18}  hcrl {shlex.join([run.phase.command, *argv])}{extra}")
    say(f"{len(selected)} runs: " + ", ".join(f"{n} {s}" for s, n in counts.items()) +
        " ('recheck': done, but an input's phase runs first; 'waiting for inputs': made by a run above)")
