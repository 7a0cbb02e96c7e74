"""Numbers on pfd's command line, checked by one function: nan, inf and values out of range end as one line
naming the option (exit status 2), never deep inside a run. ``float`` parses "nan" and "inf", and nan
passes every comparison-based check: a bound written as ``x <= 0`` lets it through."""

from __future__ import annotations

import math

from pfd.errors import ConfigError


def in_range(value: float, option: str, low: float, high: float, unit: str = "") -> float:
    """``value`` of ``option`` if it is finite and from ``low`` to ``high`` (inclusive), else ConfigError."""
    if not (math.isfinite(value) and low <= value <= high):
        suffix = f" {unit}" if unit else ""
        raise ConfigError(option, "", f"must be from {low:g} to {high:g}{suffix}, got {value:g}")
    return value
