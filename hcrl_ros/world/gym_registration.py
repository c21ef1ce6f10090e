"""Gymnasium registration shared by the world packages (`hcrl_ros.world`, `hcrl_ros.world3d`).

A package names its env id and class once; importing the package needs no gymnasium: the class is imported
on first use of its name, and the id is registered at once if gymnasium is already imported (else when the
env module is imported, or by `register_envs()`).
"""
from __future__ import annotations

import importlib
import sys
from typing import Callable


def gym_env_hooks(env_id: str, module: str, class_name: str) -> tuple[Callable[[], None], Callable[[str], object]]:
    """(register_envs, module __getattr__) for a package whose Gymnasium env is `module:class_name`."""
    def register_envs() -> None:
        from gymnasium.envs.registration import register, registry

        if env_id not in registry:
            register(id=env_id, entry_point=f"{module}:{class_name}")

    register_envs.__doc__ = f"Register `{env_id}` with Gymnasium (idempotent; imports gymnasium)."

    def __getattr__(name):  # lazy: only the env class needs gymnasium
        if name == class_name:
            return getattr(importlib.import_module(module), class_name)
        raise AttributeError(f"module {module.rpartition('.')[0]!r} has no attribute {name!r}")

    if sys.modules.get("gymnasium") is not None:
        try:
            register_envs()
        except ImportError:  # a broken gymnasium must not break the world
            pass
    return register_envs, __getattr__
