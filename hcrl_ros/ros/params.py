"""Parameter declaration for the nodes (docs/design.md §2): each parameter its own descriptor (name, type,
description, range, read-only), so `ros2 param describe` tells the truth about it.

A value given at start (`-p name:=value`) that breaks the declaration is refused with one line naming the
parameter, the value and what is allowed (a ValueError, which `run_node` prints and exits 2 for). An integer
given for a float parameter is taken as that float (`-p action_timeout:=3`, `ros2 param set ... 1`): rclpy
refuses it otherwise, a common trap. A parameter declared with `read_only=False` is checked in the same way
when it is set at run time (refused with the reason), and its `on_change` is called with each new value.
"""
from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult,
)
from rclpy.parameter import Parameter

# Python type of the default -> (ROS type, words for the error line)
_KINDS = {bool: (ParameterType.PARAMETER_BOOL, "a boolean (true or false)"),
          int: (ParameterType.PARAMETER_INTEGER, "an integer"),
          float: (ParameterType.PARAMETER_DOUBLE, "a number"),
          str: (ParameterType.PARAMETER_STRING, "a string"),
          list: (ParameterType.PARAMETER_STRING_ARRAY, "a non-empty list of strings, e.g. [a, b]")}
_INT64_MAX = 2**63 - 1


@dataclass
class _Spec:
    """What a declared parameter allows; `problem(value)` says what is wrong with a value, or None."""
    name: str
    kind: type
    minimum: float | None = None
    maximum: float | None = None
    above: float | None = None
    choices: tuple[str, ...] | None = None
    check: Callable[[object], str | None] | None = None
    on_change: Callable[[object], None] | None = None

    def coerce(self, value):
        """An integer for a float parameter is that float; anything else is left as given."""
        if self.kind is float and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        return value

    def problem(self, value) -> str | None:
        if not self._has_kind(value):
            hint = "; quote it (YAML read it as another type)" if self.kind is str else ""
            return f"must be {_KINDS[self.kind][1]}{hint}"
        if self.above is not None and not value > self.above:
            return f"must be > {self.above:g}"
        low, high = self.minimum, self.maximum
        if (low is not None and value < low) or (high is not None and value > high):
            if low is not None and high is not None:
                return f"must be between {low:g} and {high:g}"
            return f"must be >= {low:g}" if low is not None else f"must be <= {high:g}"
        if self.choices is not None and value not in self.choices:
            return f"must be one of: {', '.join(self.choices)}"
        return self.check(value) if self.check is not None else None

    def _has_kind(self, value) -> bool:
        if self.kind is list:
            return isinstance(value, list) and all(isinstance(v, str) for v in value)
        return isinstance(value, self.kind) and (self.kind is bool or not isinstance(value, bool))

    def refusal(self, value) -> str | None:
        """The one line for a value that breaks the declaration (None when it is allowed)."""
        problem = self.problem(value)
        return None if problem is None else f"parameter {self.name}: {_shown(value)} is not allowed: {problem}"

    def constraints(self) -> str:
        """The rules a descriptor's ranges cannot express, for `additional_constraints`."""
        parts = [f"> {self.above:g}"] if self.above is not None else []
        if self.choices is not None:
            parts.append(f"one of: {', '.join(self.choices)}")
        return "; ".join(parts)


def _shown(value) -> str:
    if value is None:  # what rclpy makes of `-p name:=[]`
        return "an empty value"
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


# The declared parameters of each node (by name), for the set-time callbacks; gone with the node.
_SPECS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def declare(node, name: str, default, description: str, *, read_only: bool = True, minimum=None,
            maximum=None, above=None, choices: Sequence[str] | None = None,
            check: Callable[[object], str | None] | None = None, on_change: Callable[[object], None] | None = None):
    """Declare `name` on `node` with its own descriptor and return its value (the override given with
    `-p name:=value` or `parameter_overrides`, else `default`). Its type is the default's: bool, int, float,
    str or a non-empty list of str. `minimum` / `maximum` (inclusive) and `above` (exclusive) bound an int or
    float; `choices` lists a string's allowed values; `check(value)` returns what else is wrong with a value,
    or None. A value that breaks them raises ValueError (one line: the parameter, the value, what is allowed).
    `read_only=False`: settable at run time, checked the same way, `on_change(value)` called once it is set."""
    kind = type(default)
    if kind not in _KINDS or (kind is list and not (default and all(isinstance(v, str) for v in default))):
        raise TypeError(f"parameter {name}: unsupported default {default!r}")
    spec = _Spec(name, kind, minimum, maximum, above, tuple(choices) if choices is not None else None, check)
    given = _override(node, name)
    value = spec.coerce(default if given is None else given.value)
    refusal = spec.refusal(value)
    if refusal is not None:
        raise ValueError(refusal)

    descriptor = ParameterDescriptor(name=name, type=_KINDS[kind][0], description=description,
                                     read_only=read_only, additional_constraints=spec.constraints())
    low = minimum if minimum is not None else above
    if kind in (int, float) and (low is not None or maximum is not None):
        big = _INT64_MAX if kind is int else float("inf")
        low = -big if low is None else low
        high = big if maximum is None else maximum
        if kind is int:
            descriptor.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=0)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high),
                                                                  step=0.0)]
    specs = _SPECS.get(node)
    if specs is None:  # the node's first: its set-time callbacks, over all its declared parameters
        specs = _SPECS[node] = {}
        node.add_pre_set_parameters_callback(lambda parameters: _coerce_on_set(specs, parameters))
        node.add_on_set_parameters_callback(lambda parameters: _check_on_set(specs, parameters))
        node.add_post_set_parameters_callback(lambda parameters: _apply_on_set(specs, parameters))
    specs[name] = spec
    # The override was resolved (and checked) above: declare the value itself.
    node.declare_parameter(name, value, descriptor, ignore_override=True)
    spec.on_change = on_change  # (after declaring: a new value only)
    return value


def _override(node, name: str) -> Parameter | None:
    # rclpy (7.1.6) keeps the `-p` and parameter_overrides values in this dict, where declare_parameter
    # reads them, and has no public accessor for it.
    return node._parameter_overrides.get(name)


def _coerce_on_set(specs: dict[str, _Spec], parameters: list[Parameter]) -> list[Parameter]:
    out = []
    for p in parameters:
        spec = specs.get(p.name)
        value = spec.coerce(p.value) if spec is not None else p.value
        out.append(p if value is p.value else Parameter(p.name, value=value))
    return out


def _check_on_set(specs: dict[str, _Spec], parameters: list[Parameter]) -> SetParametersResult:
    for p in parameters:
        refusal = specs[p.name].refusal(p.value) if p.name in specs else None
        if refusal is not None:
            return SetParametersResult(successful=False, reason=refusal)
    return SetParametersResult(successful=True)


def _apply_on_set(specs: dict[str, _Spec], parameters: list[Parameter]) -> None:
    for p in parameters:
        spec = specs.get(p.name)
        if spec is not None and spec.on_change is not None:
            spec.on_change(p.value)
