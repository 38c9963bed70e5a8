"""The harness's own error type.

Every error the harness raises for bad input, or for a state it refuses (a run in use, a
checkpoint that does not fit), is a :class:`SnowbenchError`, usually together with the builtin
type callers would expect (``class DatasetError(SnowbenchError, ValueError)``). The CLI prints
these as one line with exit status 2; any other exception is an internal error (a bug).
"""

from __future__ import annotations

__all__ = ["SnowbenchError"]


class SnowbenchError(Exception):
    """Base of the harness's own errors; the message is one line naming the thing at fault."""
