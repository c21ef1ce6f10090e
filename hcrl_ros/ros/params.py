"""Parameter declaration for the nodes: each parameter its own descriptor (type, description, range,
read-only), and a value out of range or not among the choices refused at start with one clear line (a
ValueError, which `run_node` prints and exits 2 for)."""
from __future__ import annotations

from collections.abc import Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def declare(node, name: str, default, description: str, *, read_only: bool = True, minimum=None,
            maximum=None, choices: Sequence[str] | None = None):
    """Declare `name` on `node` with its own descriptor and return its value (the override given with
    `-p name:=value`, else `default`). `minimum`/`maximum` (inclusive) for int and float parameters;
    `choices` for a string parameter. A value that breaks them raises ValueError naming the parameter."""
    kind = type(default)
    if kind not in _TYPES:
        raise TypeError(f"parameter {name}: unsupported default type {kind.__name__}")
    text = description + (f" (one of: {', '.join(choices)})" if choices else "")
    descriptor = ParameterDescriptor(name=name, type=_TYPES[kind], description=text, read_only=read_only)
    if kind in (int, float) and (minimum is not None or maximum is not None):
        big = 2**63 - 1 if kind is int else float("inf")
        low = minimum if minimum is not None else -big
        high = maximum if maximum is not None else big
        if kind is int:
            descriptor.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=0)]
        else:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high),
                                                                  step=0.0)]
    try:
        value = node.declare_parameter(name, default, descriptor).value
    except InvalidParameterTypeException:
        raise ValueError(f"parameter {name}: expected a {kind.__name__} ({description})") from None
    except InvalidParameterValueException:
        raise ValueError(f"parameter {name}: {_range_text(minimum, maximum)} ({description})") from None
    if choices is not None and value not in choices:
        raise ValueError(f"parameter {name}: {value!r} is not one of {', '.join(choices)}")
    return value


def _range_text(minimum, maximum) -> str:
    if minimum is not None and maximum is not None:
        return f"must be in [{minimum}, {maximum}]"
    return f"must be >= {minimum}" if minimum is not None else f"must be <= {maximum}"
