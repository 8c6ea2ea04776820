"""The one error hierarchy of pcbfopt.

``PcbfError`` is the root; every error a user can provoke is a subclass, and every message names
the parameter (or file, or backend), the value received and what is accepted.
"""

from __future__ import annotations

__all__ = [
    "PcbfError",
    "ParameterError",
    "ProgramError",
    "SolverNotFound",
    "SolverError",
]


class PcbfError(Exception):
    """Root of every error raised by pcbfopt."""


class ParameterError(PcbfError, ValueError):
    """A parameter, file or array is invalid.

    Built with :func:`ParameterError.of` the message reads
    ``"<field> = <value>: <accepted>"``.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field

    @classmethod
    def of(cls, field: str, value: object, accepted: str) -> ParameterError:
        text = repr(value)
        if len(text) > 80:
            text = text[:77] + "..."
        return cls(f"{field} = {text}: {accepted}", field=field)


class ProgramError(PcbfError, ValueError):
    """A convex program has inconsistent shapes or non-finite data."""


class SolverNotFound(PcbfError, LookupError):
    """The requested backend is unknown or its package is not installed."""


class SolverError(PcbfError, RuntimeError):
    """A backend was misconfigured (e.g. an unknown setting)."""
