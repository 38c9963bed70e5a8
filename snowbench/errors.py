"""The harness's own error types.

Every error the harness raises for bad input, or for a state it refuses (a run in use, a
checkpoint that does not fit), is a :class:`SnowbenchError`, usually together with the builtin
type callers would expect (``class DatasetError(SnowbenchError, ValueError)``). The CLI prints
these as one line with exit status 2; any other exception, apart from the environment's
(OSError, MemoryError, a module that is not installed), is an internal error (a bug).

Modules with their own family keep their own subclass (``DatasetError``, ``CheckpointError``,
``FilterParamError`` ...); the generic ones below are for everything else.
"""

from __future__ import annotations

__all__ = ["ConfigError", "InputError", "MissingDependencyError", "SnowbenchError"]


class SnowbenchError(Exception):
    """Base of the harness's own errors; the message is one line naming the thing at fault."""


class ConfigError(SnowbenchError, ValueError):
    """A bad option or setting given to the library (a value out of range, an unknown choice)."""


class InputError(SnowbenchError, ValueError):
    """A bad input file or directory (truncated, mismatched, unreadable as its format)."""


class MissingDependencyError(SnowbenchError, ImportError):
    """An optional library the requested feature needs is not installed; says which extra to install."""
