"""One error hierarchy for the whole suite.

Every error says what was wrong (the field, the path, the shape it got and the one it expected) and, where it
can, what to do about it.
"""
from __future__ import annotations


class DhoiError(Exception):
    """Base class of every error raised on purpose by dhoi-bench."""


class ShapeError(DhoiError, ValueError):
    """A tensor or array had the wrong shape."""


class ValidationError(DhoiError, ValueError):
    """A value was out of range, not finite, not orthonormal, or otherwise invalid."""


class FormatError(DhoiError, ValueError):
    """A file exists but does not follow the format it claims (missing key, wrong schema, truncated)."""


class MissingFileError(DhoiError, FileNotFoundError):
    """A file or directory the suite needs is not there."""


class NotAvailableError(DhoiError, RuntimeError):
    """A feature was asked for that is not available in this build or on this machine."""


def check_shape(name: str, shape: tuple[int, ...], expected: tuple[int | None, ...]) -> None:
    """Raise `ShapeError` unless the trailing dims of `shape` match `expected` (None = any size).

    Args:
        name: what the array is, for the message.
        shape: the shape received.
        expected: the trailing shape required, e.g. (None, 16, 3, 3) for (T, 16, 3, 3).
    """
    ok = len(shape) >= len(expected) and all(
        e is None or s == e for s, e in zip(shape[len(shape) - len(expected):], expected)
    )
    if not ok:
        want = "(..., " + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ShapeError(f"{name}: got shape {tuple(shape)}, expected {want}")
