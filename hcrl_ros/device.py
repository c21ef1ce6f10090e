"""Where the networks run: `--device auto|cpu|cuda|cuda:N`.

`auto` is CUDA (its first device) when torch sees one, else the CPU. Asking for a CUDA device that is not there,
or for a name that is none of these, raises DeviceError (a ValueError) with one line that says so, which the
commands turn into exit status 2. Standard library only at import (torch is imported when a device is
resolved), so option parsing and `--help` stay light. Trainers (`hcrl train-* --device`) and the evaluation
commands (`hcrl eval ... --device`) follow the same rule.
"""
from __future__ import annotations

import re

DEVICES = "auto (CUDA when torch sees it, else the CPU), cpu, cuda or cuda:N"
_NAME = re.compile(r"(auto|cpu|cuda)(?::(\d+))?")


class DeviceError(ValueError):
    """A --device that names no device, or one this machine does not have."""


def check_device_name(name) -> str | None:
    """What is wrong with `name` as a device's name (None: nothing), without asking torch what it sees: a node
    parameter's check (whether the device is there is found when its policy is made)."""
    match = _NAME.fullmatch(name.strip().lower()) if isinstance(name, str) else None
    if match is None or (match[2] is not None and match[1] != "cuda"):
        return f"expected {DEVICES}"
    return None


def resolve_device(name: str):
    """(torch.device, why it was chosen) for a --device value, e.g. (device('cpu'), 'auto: no CUDA device
    visible to torch, using the CPU'). DeviceError for a malformed name or a CUDA device torch cannot see."""
    wrong = check_device_name(name)
    if wrong:
        raise DeviceError(f"device {name!r}: {wrong}")
    match = _NAME.fullmatch(name.strip().lower())
    import torch
    kind, index = match[1], match[2]
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if kind == "cpu":
        return torch.device("cpu"), "asked for"
    if kind == "auto":
        if count:
            return torch.device("cuda", 0), f"auto: {count} CUDA device(s) visible to torch, using cuda:0 " \
                                            f"({torch.cuda.get_device_name(0)})"
        return torch.device("cpu"), "auto: no CUDA device visible to torch, using the CPU"
    if not count:
        raise DeviceError(f"device {name!r}: no CUDA device visible to torch on this machine "
                          f"(torch {torch.__version__}, CUDA build {torch.version.cuda or 'none'}); use cpu or auto")
    number = int(index or 0)
    if number >= count:
        raise DeviceError(f"device {name!r}: torch sees {count} CUDA device(s) (cuda:0 to cuda:{count - 1})")
    return torch.device("cuda", number), f"asked for ({torch.cuda.get_device_name(number)})"


def describe_device(device, reason: str) -> str:
    """One line for a run's first status lines, e.g. 'device cpu (auto: no CUDA device visible to torch, using
    the CPU)'."""
    return f"device {device} ({reason})"
