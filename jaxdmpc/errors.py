"""One exception hierarchy for the package.

Every error raised for bad user input derives from :class:`JaxdmpcError`; the message names
the field, the value seen and what is allowed, so a sweep script can print it as it is.
"""

from __future__ import annotations

import math
from numbers import Real
from typing import Any


class JaxdmpcError(Exception):
    """Base class of every error raised by jaxdmpc."""


class FieldError(JaxdmpcError, ValueError):
    """A named input has an invalid value.

    Args:
      field: dotted name of the offending field (``"dmpc.n_s"``).
      value: the value seen.
      allowed: what would have been accepted, in words.
    """

    def __init__(self, field: str, value: Any, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field} = {value!r} is invalid: {allowed}")


class ConfigError(FieldError):
    """A configuration value or key is invalid."""


class StateError(FieldError):
    """A measured state or reference handed to a solver is unusable (NaN, wrong shape)."""


class SolverError(JaxdmpcError, RuntimeError):
    """A solver could not produce a usable result (raised only on the eager, checked path)."""


def is_real(value: Any) -> bool:
    """True for a finite real number that is not a bool (Python or numpy scalar)."""
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)


def _bound(x: float) -> str:
    return f"{x:g}"


def check_real(
    field: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = True,
    high_open: bool = True,
    what: str = "a finite real number",
    unit: str = "",
) -> float:
    """``value`` as a float if it is a finite real number (not a bool) inside the interval.

    Args:
      field: the dotted field name the error names (``"dmpc.dt"``).
      value: the value to check.
      low, high: the interval's ends; None for unbounded.
      low_open, high_open: whether each end is excluded (``> low`` rather than ``>= low``).
      what: the allowed value in words, before the interval (``"a factor"``).
      unit: appended to the message (``"s"``).

    Raises:
      ConfigError: naming the field, the value and the allowed interval.
    """
    ok = is_real(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        if low is not None and high is not None:
            left, right = "(" if low_open else "[", ")" if high_open else "]"
            rng = f" in {left}{_bound(low)}, {_bound(high)}{right}"
        elif low is not None:
            rng = f" {'>' if low_open else '>='} {_bound(low)}"
        elif high is not None:
            rng = f" {'<' if high_open else '<='} {_bound(high)}"
        else:
            rng = ""
        raise ConfigError(field, value, f"{what}{rng}{' ' + unit if unit else ''}")
    return float(value)
