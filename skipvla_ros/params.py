"""Node parameters as an API: one dataclass per node, each field a parameter with a default and a help
text (``param(default, "help", ...)``), declared on the node in one call and read once.

    @dataclass
    class SimArmParams:
        rate_hz: float = param(100.0, "joint state publish rate [Hz]", low=1.0, high=1000.0)

    self.p = declare(self, SimArmParams)   # -> SimArmParams with the values from the params file

``ros2 param describe /sim_arm rate_hz`` then shows the help text and range. No rclpy import at module
level, so the dataclasses can be used (and documented) without ROS.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")


def param(default: Any, help: str, *, low: float | None = None, high: float | None = None,
          choices: tuple[str, ...] | None = None) -> Any:
    """A dataclass field that is a ROS parameter. Lists and tuples become ROS arrays."""
    meta = {"help": help, "low": low, "high": high, "choices": choices}
    if isinstance(default, (list, tuple, dict)):
        value = list(default) if not isinstance(default, dict) else dict(default)
        return dataclasses.field(default_factory=lambda: type(value)(value), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def validate(params: Any) -> None:
    """Raise ValueError naming the parameter whose value is out of its range or choices."""
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        low, high, choices = f.metadata.get("low"), f.metadata.get("high"), f.metadata.get("choices")
        if choices is not None and value not in choices:
            raise ValueError(f"parameter {f.name}={value!r}: must be one of {list(choices)}")
        if low is not None and value < low:
            raise ValueError(f"parameter {f.name}={value!r}: must be >= {low}")
        if high is not None and value > high:
            raise ValueError(f"parameter {f.name}={value!r}: must be <= {high}")


def describe(cls: type) -> list[tuple[str, Any, str]]:
    """(name, default, help) of each parameter: for README tables and ``skipvla params``."""
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        out.append((f.name, default, f.metadata.get("help", "")))
    return out


def declare(node: Any, cls: type[T]) -> T:
    """Declare every field of ``cls`` on ``node`` with its default and description; return the values."""
    from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor

    values = {}
    for name, default, help_text in describe(cls):
        f = next(f for f in dataclasses.fields(cls) if f.name == name)
        # Floats accept an integer written in YAML (``rate_hz: 100``); the value is converted below.
        descriptor = ParameterDescriptor(description=help_text, dynamic_typing=isinstance(default, float))
        low, high, choices = f.metadata.get("low"), f.metadata.get("high"), f.metadata.get("choices")
        if isinstance(default, float) and low is not None and high is not None:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
        if choices:
            descriptor.additional_constraints = f"one of {list(choices)}"
        if isinstance(default, list) and not default:
            raise TypeError(f"parameter {name}: an empty list default has no ROS type; give one element")
        values[name] = node.declare_parameter(name, default, descriptor).value
        if isinstance(default, float) and isinstance(values[name], int):
            values[name] = float(values[name])
        if isinstance(default, list):
            values[name] = list(values[name])
    params = cls(**values)
    validate(params)
    return params
