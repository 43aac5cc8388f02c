"""One exception hierarchy for the package.

Every error raised for bad user input derives from :class:`JaxdmpcError`; the message names
the field, the value seen and what is allowed, so a sweep script can print it as it is.
"""

from __future__ import annotations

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
