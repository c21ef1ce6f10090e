"""Which floating-point precision the trainers run in: `--precision auto|fp32|bf16`.

bfloat16 autocast pays only where the CPU has native bf16 arithmetic (AMX or AVX512_BF16); elsewhere torch
emulates it and training is 2-4x slower than float32 (docs/design.md §6). `auto` reads the CPU's flags (Linux
/proc/cpuinfo; any other system counts as without) and picks bf16 only with native support. Standard library
only at import (torch is imported when an autocast is made), so option parsing and `--help` stay light.
Trainers, evaluation commands (`hcrl eval ... --precision`) and the controller nodes (`precision` parameter)
follow the same rule. Networks off the CPU (`--device cuda`, hcrl_ros/device.py) run fp32: the bf16 autocast is
the CPU's.
"""
from __future__ import annotations

import contextlib
import functools
import platform

PRECISIONS = ("auto", "fp32", "bf16")
NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.lru_cache(maxsize=1)
def cpu_description() -> dict:
    """{'model': CPU model name, 'native_bf16_flags': the NATIVE_BF16_FLAGS this CPU has}."""
    try:
        with open("/proc/cpuinfo") as f:
            return parse_cpuinfo(f.read())
    except OSError:
        return {"model": platform.processor() or platform.machine(), "native_bf16_flags": []}


def parse_cpuinfo(text: str) -> dict:
    """cpu_description() of a /proc/cpuinfo text (every core lists the same model and flags: the first counts)."""
    model, flags = platform.processor() or platform.machine(), set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not flags:
            model = value.strip()
        elif key in ("flags", "Features"):
            flags = set(value.split())
            break
    return {"model": model, "native_bf16_flags": [f for f in NATIVE_BF16_FLAGS if f in flags]}


def native_bf16() -> bool:
    return bool(cpu_description()["native_bf16_flags"])


def resolve_precision(choice: str, device_type: str = "cpu") -> str:
    """'fp32' or 'bf16' for a --precision value ('auto': bf16 only on a CPU with native bf16) for networks on a
    device of `device_type`. The bf16 autocast is the CPU's: networks elsewhere run fp32, and asking for bf16
    there is a ValueError."""
    if choice not in PRECISIONS:
        raise ValueError(f"precision {choice!r}: expected one of {', '.join(PRECISIONS)}")
    if device_type != "cpu":
        if choice == "bf16":
            raise ValueError(f"precision 'bf16' is the CPU's bf16 autocast; on {device_type} the networks run fp32 "
                             "(--precision fp32 or auto)")
        return "fp32"
    if choice == "auto":
        return "bf16" if native_bf16() else "fp32"
    return choice


def describe_precision(choice: str, device_type: str = "cpu") -> str:
    """One line for a run's first status lines: what runs and why, e.g.
    'precision fp32 (auto: AMD EPYC 7B13 has no native bf16)'."""
    chosen, cpu = resolve_precision(choice, device_type), cpu_description()
    if choice != "auto":
        return f"precision {chosen} (asked for)"
    if device_type != "cpu":
        return f"precision {chosen} (auto: the networks are on {device_type}, the bf16 autocast is the CPU's)"
    why = (f"has {'/'.join(cpu['native_bf16_flags'])}" if cpu["native_bf16_flags"] else "has no native bf16")
    return f"precision {chosen} (auto: {cpu['model']} {why})"


def autocast(precision: str):
    """The context the networks run in for a precision ('auto' resolved here): bfloat16 autocast on the CPU
    for bf16, nothing for fp32 (so that an enclosing autocast, e.g. an evaluation command's, stays in force)."""
    if resolve_precision(precision) == "fp32":
        return contextlib.nullcontext()
    import torch
    return torch.autocast("cpu", dtype=torch.bfloat16)
