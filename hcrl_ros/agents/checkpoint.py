"""Checkpoints of any model (subtask controller, teachers, meta controller, trainers' state).

A checkpoint file is `torch.save` of a dict of plain tensors and primitives only, so it loads with
`torch.load(weights_only=True)` (no code runs on load):

    {"format_version": 1, "kind": "subtask_controller", "config": {...plain dict...},
     "state_dict": {name: tensor}, "extra": {...}}

`extra` holds whatever else the caller needs (optimizer.state_dict(), iteration counters, rng seeds,
metrics), as long as it is tensors, numbers, strings, lists/tuples/dicts of them.

Writes are atomic: the file is written beside the target and moved over it with os.replace, so a crash
never leaves a half-written checkpoint under the real name. Every failure to load raises CheckpointError
(a ValueError) whose message names the file and what is wrong with it.
"""
from __future__ import annotations

import dataclasses
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

FORMAT_VERSION = 1
_REQUIRED_KEYS = ("format_version", "kind", "config", "state_dict")


class CheckpointError(ValueError):
    """A checkpoint could not be read or does not fit the model it is loaded into."""


def _config_dict(config: Any) -> dict:
    if config is None:
        return {}
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    if isinstance(config, dict):
        return dict(config)
    if hasattr(config, "to_dict"):
        return config.to_dict()
    raise TypeError(f"config must be a dataclass or a dict, got {type(config).__name__}")


def save_checkpoint(path: str | os.PathLike, model: nn.Module, config: Any = None, extra: dict | None = None,
                    kind: str | None = None) -> Path:
    """Write model's state_dict, its config (dataclass or dict; defaults to model.config) and `extra`.

    kind defaults to model.checkpoint_kind. Parent folders are created. Returns the path written.
    """
    path = Path(path)
    kind = kind or getattr(model, "checkpoint_kind", None)
    if not kind:
        raise ValueError("save_checkpoint: give kind= (the model has no checkpoint_kind)")
    if config is None:
        config = getattr(model, "config", None)
    payload = {
        "format_version": FORMAT_VERSION,
        "kind": str(kind),
        "config": _config_dict(config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; give it the mode open() would (models/ files are shared and committed).
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


@dataclass
class Checkpoint:
    path: Path
    kind: str
    format_version: int
    config: dict
    state_dict: dict[str, torch.Tensor]
    extra: dict = field(default_factory=dict)

    def check_config(self, config: Any) -> None:
        """Raise CheckpointError listing each field where `config` differs from the stored one. A field the
        checkpoint lacks (it predates the field) counts as that field's default."""
        current = _config_dict(config)
        try:
            stored = {**_config_dict(type(config)()), **self.config}
        except TypeError:  # a config class without defaults for every field
            stored = self.config
        diffs = [f"{k}: checkpoint has {stored.get(k, '<absent>')!r}, model has {current.get(k, '<absent>')!r}"
                 for k in sorted(set(current) | set(stored))
                 if _normalise(stored.get(k, "<absent>")) != _normalise(current.get(k, "<absent>"))]
        if diffs:
            raise CheckpointError(f"{self.path}: config mismatch with the model: " + "; ".join(diffs))

    def load_into(self, model: nn.Module, check_config: bool = True) -> nn.Module:
        """Load the weights into `model` (checking its config first, if it has one) and return it.

        Missing keys, unexpected keys and shape mismatches each raise CheckpointError naming the tensors.
        """
        if check_config and getattr(model, "config", None) is not None:
            self.check_config(model.config)
        own = model.state_dict()
        missing = sorted(set(own) - set(self.state_dict))
        unexpected = sorted(set(self.state_dict) - set(own))
        shapes = [f"{k}: checkpoint {tuple(self.state_dict[k].shape)}, model {tuple(own[k].shape)}"
                  for k in sorted(set(own) & set(self.state_dict))
                  if tuple(own[k].shape) != tuple(self.state_dict[k].shape)]
        problems = []
        if missing:
            problems.append("missing keys " + ", ".join(missing))
        if unexpected:
            problems.append("unexpected keys " + ", ".join(unexpected))
        if shapes:
            problems.append("shape mismatch " + "; ".join(shapes))
        if problems:
            raise CheckpointError(f"{self.path}: state_dict does not fit {type(model).__name__}: "
                                  + " | ".join(problems))
        model.load_state_dict(self.state_dict, strict=True)
        return model


def _normalise(value):
    if isinstance(value, (list, tuple)):
        return tuple(_normalise(v) for v in value)
    if isinstance(value, dict):
        return {k: _normalise(v) for k, v in value.items()}
    return value


def load_checkpoint(path: str | os.PathLike, expected_kind: str | None, model: nn.Module | None = None,
                    map_location: Any = "cpu") -> Checkpoint:
    """Read a checkpoint, check its kind (unless expected_kind is None) and, given `model`, load it into it.

    Raises CheckpointError for: a missing file, an unreadable (corrupt or truncated) file, a file that is
    not one of our checkpoints, a newer format version, the wrong kind, and (given a model) a config or
    state_dict that does not fit the model.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found" if not path.exists()
                              else f"{path}: not a regular file")
    size = path.stat().st_size
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a cut-off one loses its directory
        raise CheckpointError(f"{path}: unreadable checkpoint, corrupt or truncated ({size} bytes, "
                              "not a complete torch zip archive)")
    try:  # torch.load does not check the archive's CRCs: damaged tensor bytes would load silently
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except Exception as exc:
        bad = f"({type(exc).__name__}: {exc})"
    if bad is not None:
        raise CheckpointError(f"{path}: corrupt checkpoint ({size} bytes): archive member {bad} fails its CRC check")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # damaged members, or objects other than plain tensors and primitives
        first = str(exc).split(". ")[0].splitlines()[0] if str(exc) else ""
        raise CheckpointError(f"{path}: unreadable checkpoint, corrupt or truncated, or holding objects other "
                              f"than tensors and primitives ({size} bytes): {type(exc).__name__}: {first}") from exc
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: not a checkpoint (holds a {type(data).__name__}, expected a dict)")
    missing = [k for k in _REQUIRED_KEYS if k not in data]
    if missing:
        raise CheckpointError(f"{path}: not a checkpoint: missing key(s) {', '.join(missing)}")
    version = data["format_version"]
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r}; this code reads up to {FORMAT_VERSION}")
    if expected_kind is not None and data["kind"] != expected_kind:
        raise CheckpointError(f"{path}: wrong kind of checkpoint: holds {data['kind']!r}, expected {expected_kind!r}")
    if not isinstance(data["state_dict"], dict) or not isinstance(data["config"], dict):
        raise CheckpointError(f"{path}: not a checkpoint: state_dict and config must be dicts")
    ckpt = Checkpoint(path, data["kind"], version, data["config"], data["state_dict"], data.get("extra") or {})
    if model is not None:
        ckpt.load_into(model)
    return ckpt


def load_model(path: str | os.PathLike, model_cls, map_location: Any = "cpu") -> nn.Module:
    """Build `model_cls(model_cls.config_class.from_dict(stored config))` and load the weights into it."""
    ckpt = load_checkpoint(path, model_cls.checkpoint_kind, map_location=map_location)
    try:
        config = model_cls.config_class.from_dict(ckpt.config)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: stored config does not fit {model_cls.config_class.__name__}: {exc}") from exc
    model = model_cls(config)
    ckpt.load_into(model)
    return model.to(map_location) if isinstance(map_location, (str, torch.device)) else model
