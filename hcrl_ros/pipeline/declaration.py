"""The declared pipeline (`pipelines/reproduce.toml`): its phases, what `hcrl reproduce --ship` copies, and
the scales' overrides; expanded into the runs of one pipeline (phase x seed x replica), each with its
command line, inputs and outputs (docs/design.md §7).

Standard library only (tomllib), plus the `hcrl` parsers to check every flag a scale sets: nothing here
imports torch, so planning (`--dry-run`) and skipping finished phases stay fast.
"""
from __future__ import annotations

import functools
import importlib
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from hcrl_ros.command_table import COMMAND_FLAGS, COMMANDS

DEFAULT_PIPELINE = Path(__file__).resolve().parents[2] / "pipelines" / "reproduce.toml"
RUN = "RUN"  # how the run directory is written in digests and records (moving a run keeps its digests)

_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
_REFERENCE = re.compile(r"\{([a-z][a-z0-9_]*)\}")
_PHASE_KEYS = {"name", "command", "args", "outputs", "learned", "replicas", "per_seed", "stdout", "report"}
_SHIP_KEYS = {"file", "from", "subtask"}
GROUPS = ("all", "learned")   # scale tables that set a flag on every phase (every learned phase) taking it


class PipelineError(ValueError):
    """A pipeline file, scale or selection that cannot be run; the message names the file and the place."""


@dataclass(frozen=True)
class Phase:
    name: str
    command: str
    args: tuple[str, ...]
    outputs: tuple[str, ...]
    learned: bool = False        # a training run: gets --seed, runs once per seed (and replica)
    replicas: int = 1            # runs of one seed, their seeds seed * replicas + k (e.g. fine-tunes averaged)
    per_seed: bool = True        # False: one run whatever the seeds (its inputs are no seed's)
    stdout: str | None = None    # file in the phase's directory that keeps the command's standard output
    report: dict = field(default_factory=dict)

    def references(self) -> list[str]:
        """The earlier phases its arguments name, in order, each once."""
        names = [m for arg in self.args for m in _REFERENCE.findall(arg) if m != "out"]
        return list(dict.fromkeys(names))


@dataclass(frozen=True)
class ShipEntry:
    file: str                    # name in models/
    source: str                  # "{phase}/file" of the first seed
    subtask: str | None = None   # a meta controller's subtask controller, as a file of models/


@dataclass(frozen=True)
class Pipeline:
    path: Path
    phases: tuple[Phase, ...]
    ship: tuple[ShipEntry, ...]
    scales: dict[str, dict[str, dict]]   # scale -> "all", "learned" or a phase -> {flag without "--": value}

    def phase(self, name: str) -> Phase:
        for p in self.phases:
            if p.name == name:
                return p
        raise PipelineError(f"{self.path}: no phase {name!r} (phases: {', '.join(p.name for p in self.phases)})")


@dataclass(frozen=True)
class Run:
    """One run of a phase: its seed (None for a phase that is not per seed) and replica (None without)."""
    phase: Phase
    seed: int | None
    replica: int | None

    @property
    def key(self) -> str:
        """Its directory's name under the run directory, e.g. subtask_policy_s0, termination_lists_s0_2."""
        return self.phase.name + ("" if self.seed is None else f"_s{self.seed}") + \
            ("" if self.replica is None else f"_{self.replica}")

    @property
    def training_seed(self) -> int | None:
        if not self.phase.learned:
            return None
        return self.seed * self.phase.replicas + (self.replica or 0)


@functools.lru_cache(maxsize=None)
def accepted_flags(command: str) -> dict[str, bool]:
    """{flag: takes a value} of `hcrl COMMAND`, from the function the command table names (cli.py's, whose
    parsers import no torch); named, not imported, so the command line may import the pipeline."""
    if command not in COMMANDS:
        raise PipelineError(f"unknown command hcrl {command} (known: {', '.join(sorted(COMMANDS))})")
    module, _, function = COMMAND_FLAGS.partition(":")
    return getattr(importlib.import_module(module), function)(command)


def _check_keys(where: str, table: dict, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise PipelineError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(allowed))})")


def load_pipeline(path: str | Path = DEFAULT_PIPELINE) -> Pipeline:
    """Read and check a pipeline file: names, commands and their flags, references to earlier phases'
    declared outputs, the ship list and every scale's overrides."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise PipelineError(f"{path}: no such pipeline file") from None
    except tomllib.TOMLDecodeError as e:
        raise PipelineError(f"{path}: not valid TOML: {e}") from None
    _check_keys(str(path), data, {"phase", "ship", "scale"})
    phases, flags = _read_phases(path, data.get("phase", []))
    pipeline = Pipeline(path, tuple(phases), (), {})
    ship = _read_ship(path, data.get("ship", []), pipeline)
    scales = _read_scales(path, data.get("scale", {}), pipeline, flags)
    return Pipeline(path, tuple(phases), tuple(ship), scales)


def _read_phases(path: Path, tables: list[dict]) -> tuple[list[Phase], dict[str, dict[str, bool]]]:
    """The [[phase]] tables as Phases, each checked against the earlier ones, and {command: accepted_flags}."""
    phases: list[Phase] = []
    flags: dict[str, dict[str, bool]] = {}
    for i, table in enumerate(tables):
        where = f"{path}: phase {table.get('name', f'#{i + 1}')!r}"
        _check_keys(where, table, _PHASE_KEYS)
        try:
            phase = Phase(name=table["name"], command=table["command"], args=tuple(table.get("args", ())),
                          outputs=tuple(table["outputs"]), learned=bool(table.get("learned", False)),
                          replicas=int(table.get("replicas", 1)), per_seed=bool(table.get("per_seed", True)),
                          stdout=table.get("stdout"), report=dict(table.get("report", {})))
        except KeyError as e:
            raise PipelineError(f"{where}: missing key {e.args[0]!r}") from None
        _check_phase(where, phase, phases, flags)
        _check_references(where, phase, {p.name: p for p in phases})
        phases.append(phase)
    if not phases:
        raise PipelineError(f"{path}: declares no [[phase]]")
    return phases, flags


def _check_phase(where: str, phase: Phase, earlier: list[Phase], flags: dict[str, dict[str, bool]]) -> None:
    """Its name, replicas, seed, stdout and flags; `flags` caches each command's accepted_flags."""
    if not _NAME.match(phase.name) or phase.name == "out":
        raise PipelineError(f"{where}: a phase name is lower-case snake_case (and not 'out')")
    if any(p.name == phase.name for p in earlier):
        raise PipelineError(f"{where}: declared twice")
    if phase.command not in flags:
        try:
            flags[phase.command] = accepted_flags(phase.command)
        except PipelineError as e:
            raise PipelineError(f"{where}: {e}") from None
    if phase.replicas < 1:
        raise PipelineError(f"{where}: replicas must be >= 1, got {phase.replicas}")
    if phase.learned and "--seed" in phase.args:
        raise PipelineError(f"{where}: a learned phase gets its --seed from the pipeline; drop it from args")
    if phase.learned and "--seed" not in flags[phase.command]:
        raise PipelineError(f"{where}: hcrl {phase.command} takes no --seed, so it cannot be learned")
    if phase.stdout is not None and phase.stdout not in phase.outputs:
        raise PipelineError(f"{where}: its stdout file {phase.stdout!r} must be among its outputs")
    for arg in phase.args:
        if arg.startswith("--") and arg.split("=")[0] not in flags[phase.command]:
            raise PipelineError(f"{where}: hcrl {phase.command} has no flag {arg}")


def _check_references(where: str, phase: Phase, earlier: dict[str, Phase]) -> None:
    """Each {name} in its arguments is a declared output of an earlier phase that the phase can use."""
    for arg in phase.args:
        for name in _REFERENCE.findall(arg):
            if name == "out":
                continue
            if name not in earlier:
                raise PipelineError(f"{where}: {arg!r} names {name!r}, which is no earlier phase")
            ref = earlier[name]
            suffix = arg.split("{" + name + "}", 1)[1]
            if not suffix.startswith("/") or suffix[1:] not in ref.outputs:
                raise PipelineError(f"{where}: {arg!r}: {name!r} declares the outputs {list(ref.outputs)}")
            if ref.replicas > 1 and not arg.startswith("{"):
                raise PipelineError(f"{where}: {arg!r}: a phase with replicas can only be named as a whole "
                                    "argument (it stands for one file per replica)")
            if ref.per_seed and not phase.per_seed:
                raise PipelineError(f"{where}: runs once for all seeds, so it cannot use {name!r} (per seed)")


def _read_ship(path: Path, tables: list[dict], pipeline: Pipeline) -> list[ShipEntry]:
    """The [[ship]] entries, each one declared output of one run, their subtask controllers shipped too."""
    ship = []
    for i, table in enumerate(tables):
        where = f"{path}: ship entry {table.get('file', f'#{i + 1}')!r}"
        _check_keys(where, table, _SHIP_KEYS)
        if "file" not in table or "from" not in table:
            raise PipelineError(f"{where}: needs 'file' and 'from'")
        names = _REFERENCE.findall(table["from"])
        if len(names) != 1 or not table["from"].startswith("{"):
            raise PipelineError(f"{where}: 'from' is one phase's output, e.g. '{{meta_hard}}/latest.pt'")
        source = pipeline.phase(names[0])
        if table["from"].split("}/", 1)[-1] not in source.outputs or source.replicas > 1:
            raise PipelineError(f"{where}: {table['from']!r} is not a declared output of one run of {names[0]!r}")
        ship.append(ShipEntry(table["file"], table["from"], table.get("subtask")))
    shipped = {s.file for s in ship}
    for s in ship:
        if s.subtask is not None and s.subtask not in shipped:
            raise PipelineError(f"{path}: ship entry {s.file!r}: its subtask {s.subtask!r} is not shipped")
    return ship


def _read_scales(path: Path, tables: dict, pipeline: Pipeline,
                 flags: dict[str, dict[str, bool]]) -> dict[str, dict[str, dict]]:
    """The [scale.*] overrides, each flag one that its phases take, a switch set to true or false."""
    scales = {}
    for scale, overrides in tables.items():
        scales[scale] = {}
        for target, values in overrides.items():
            where = f"{path}: [scale.{scale}.{target}]"
            if not isinstance(values, dict):
                raise PipelineError(f"{where}: expected a table of flag = value")
            targets = [p for p in pipeline.phases if target == "all" or (target == "learned" and p.learned)] \
                if target in GROUPS else [pipeline.phase(target)]
            for flag, value in values.items():
                takes = [flags[p.command].get("--" + flag) for p in targets]
                if not any(t is not None for t in takes):
                    raise PipelineError(f"{where}: no {target + ' phase' if target in GROUPS else 'hcrl ' + targets[0].command}"
                                        f" takes --{flag}")
                if isinstance(value, bool) == any(takes):
                    kind = "a value" if any(takes) else "true or false (a switch)"
                    raise PipelineError(f"{where}: --{flag} takes {kind}, got {value!r}")
            scales[scale][target] = dict(values)
    return scales


def _override(args: list[str], flag: str, value) -> list[str]:
    """`args` with `--flag value` set (replaced or appended); a bool adds or drops the switch `--flag`."""
    flag = "--" + flag
    out = list(args)
    if isinstance(value, bool):
        out = [a for a in out if a != flag]
        return out + [flag] if value else out
    if flag in out:
        out[out.index(flag) + 1] = str(value)
        return out
    return out + [flag, str(value)]


def scaled_args(pipeline: Pipeline, phase: Phase, scale: str) -> list[str]:
    """The phase's arguments under `scale`: the flags of [scale.S.all] (and, for a learned phase, of
    [scale.S.learned]) that its command takes, then those of [scale.S.PHASE]."""
    if scale not in pipeline.scales:
        raise PipelineError(f"{pipeline.path}: no scale {scale!r} (scales: {', '.join(pipeline.scales)})")
    overrides = pipeline.scales[scale]
    args = list(phase.args)
    takes = accepted_flags(phase.command)
    for group in GROUPS if phase.learned else ("all",):
        for flag, value in overrides.get(group, {}).items():
            if "--" + flag in takes:
                args = _override(args, flag, value)
    for flag, value in overrides.get(phase.name, {}).items():
        args = _override(args, flag, value)
    return args


def expand(pipeline: Pipeline, seeds: int) -> list[Run]:
    """Every run of the pipeline for seeds 0..seeds-1, seed by seed (a seed's whole chain before the next
    seed's), each phase's replicas together; a phase that is not per seed runs once, with the first seed."""
    if seeds < 1:
        raise PipelineError(f"--seeds must be >= 1, got {seeds}")
    runs = []
    for seed in range(seeds):
        for phase in pipeline.phases:
            if not phase.per_seed and seed > 0:
                continue
            replicas = [None] if phase.replicas == 1 else list(range(phase.replicas))
            runs += [Run(phase, seed if phase.per_seed else None, k) for k in replicas]
    return runs


def producers(pipeline: Pipeline, run: Run, name: str) -> list[Run]:
    """The runs of phase `name` whose files `run` reads (the same seed's; every replica)."""
    phase = pipeline.phase(name)
    seed = run.seed if phase.per_seed else None
    return [Run(phase, seed, k) for k in ([None] if phase.replicas == 1 else range(phase.replicas))]


def resolve(pipeline: Pipeline, run: Run, scale: str, root: str) -> tuple[list[str], dict[str, Run]]:
    """(the run's arguments with {out} and {phase} turned into directories under `root`, its --seed
    appended; {input path: the run that makes it}). `root` is the run directory, or RUN for its record."""
    argv, inputs = [], {}
    for arg in scaled_args(pipeline, run.phase, scale):
        names = [n for n in _REFERENCE.findall(arg) if n != "out"]
        if names and pipeline.phase(names[0]).replicas > 1:   # checked at load: the whole argument
            suffix = arg.split("}", 1)[1]
            for producer in producers(pipeline, run, names[0]):
                argv.append(f"{root}/{producer.key}{suffix}")
                inputs[argv[-1]] = producer
            continue
        text = arg.replace("{out}", f"{root}/{run.key}")
        for name in names:
            producer = producers(pipeline, run, name)[0]
            start = text.index("{" + name + "}")
            text = text.replace("{" + name + "}", f"{root}/{producer.key}", 1)
            # the input file: this reference and its suffix up to the end of the argument
            inputs[text[start:]] = producer
        argv.append(text)
    if run.training_seed is not None:
        argv += ["--seed", str(run.training_seed)]
    return argv, inputs


def ship_source(pipeline: Pipeline, entry: ShipEntry, seed: int = 0) -> tuple[Run, str]:
    """(the run that makes a ship entry's file, for `seed`; the file's name in that run's directory)."""
    name = _REFERENCE.findall(entry.source)[0]
    phase = pipeline.phase(name)
    return Run(phase, seed if phase.per_seed else None, None), entry.source.split("}/", 1)[1]
