"""Command-line flags generated from an options dataclass: one declaration per knob.

A field declared with `option(default, "help", ...)` becomes the flag `--field-name` (or `flag=`), typed by
its annotation, defaulting to the field's default, documented by its help line. A bool defaulting to False
is a switch (`--x`); one defaulting to True is turned off with `--no-x`. `choices=` is for fields whose values
the code checks. A field of a subclass that only changes the default (`out_dir: str = "runs/meta"`) keeps
the flag name, help and choices declared in the base class. `cli=False` keeps a field off the command line.

This module imports only the standard library, so building `--help` stays fast.
"""
from __future__ import annotations

import argparse
import dataclasses
import types
import typing

_MISSING = dataclasses.MISSING

# The worlds, as every command's --world and the env node's `world` parameter name them: the 2D grid world,
# unforgiving or forgiving (docs/design.md §3), and the 3D block world (§8).
WORLDS = ("original", "forgiving", "3d")
WORLDS_2D = WORLDS[:2]


def option(default=_MISSING, help: str = "", *, flag: str | None = None, choices=None, metavar: str | None = None,
           cli: bool = True, default_factory=_MISSING):
    """A dataclass field with its command-line description (see the module docstring)."""
    metadata = {"help": help, "flag": flag, "choices": choices, "metavar": metavar, "cli": cli}
    metadata = {k: v for k, v in metadata.items() if v is not None and v != ""}
    return dataclasses.field(default=default, default_factory=default_factory, metadata=metadata)


def _metadata(cls, name: str) -> dict:
    """A field's metadata merged down the class hierarchy (a subclass redeclaring a default keeps the rest)."""
    merged: dict = {}
    for klass in reversed(cls.__mro__):
        f = getattr(klass, "__dataclass_fields__", {}).get(name)
        if f is not None:
            merged.update(f.metadata)
    return merged


def _base_type(annotation):
    """int for `int`, `int | None` or `Optional[int]`; None for anything that is not a scalar."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _base_type(args[0]) if len(args) == 1 else None
    return annotation if annotation in (int, float, str, bool) else None


def cli_fields(cls) -> list[tuple[dataclasses.Field, type, dict]]:
    """(field, scalar type, merged metadata) of each field of `cls` that is on the command line."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        meta = _metadata(cls, f.name)
        if not meta.get("cli", True) or not f.init:
            continue
        kind = _base_type(hints[f.name])
        if kind is None:
            raise TypeError(f"{cls.__name__}.{f.name}: {hints[f.name]} is not a scalar; declare it cli=False")
        out.append((f, kind, meta))
    return out


def flag_of(cls, name: str) -> str:
    """The command-line flag of field `name` of `cls`."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    meta = _metadata(cls, name)
    if "flag" in meta:
        return meta["flag"]
    kebab = name.replace("_", "-")
    negated = _base_type(typing.get_type_hints(cls)[name]) is bool and f.default is True
    return f"--no-{kebab}" if negated else f"--{kebab}"


def _default_text(value) -> str:
    return "none" if value is None else str(value)


def add_arguments(parser: argparse.ArgumentParser, cls, only=None) -> argparse.ArgumentParser:
    """Add one flag per command-line field of the dataclass `cls` (or of those named in `only`)."""
    for f, kind, meta in cli_fields(cls):
        if only is not None and f.name not in only:
            continue
        default = f.default if f.default is not _MISSING else f.default_factory()
        help_text = meta.get("help", "")
        flag = flag_of(cls, f.name)
        if kind is bool:
            if default is True:
                parser.add_argument(flag, dest=f.name, action="store_false", help=help_text)
            else:
                parser.add_argument(flag, dest=f.name, action="store_true", help=help_text)
            continue
        shown = f" (default {_default_text(default)})" if default is not None else ""
        kwargs = {"metavar": meta.get("metavar", flag.lstrip("-").replace("-", "_").upper())}
        if "choices" in meta:
            kwargs = {"choices": tuple(meta["choices"])}
        parser.add_argument(flag, dest=f.name, type=kind, default=default, help=help_text + shown, **kwargs)
    return parser


def from_args(cls, args: argparse.Namespace, **overrides):
    """An instance of `cls` from parsed arguments: every command-line field the namespace has, then
    `overrides`; the other fields keep their defaults."""
    values = {f.name: getattr(args, f.name) for f, _, _ in cli_fields(cls) if hasattr(args, f.name)}
    values.update(overrides)
    return cls(**values)
