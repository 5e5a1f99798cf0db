"""Typed errors with messages that name the file, the field, what was expected and what was found."""
from __future__ import annotations


class DualdriveError(Exception):
    """Base class for every error this package raises on purpose."""


class DatasetError(DualdriveError, ValueError):
    """The dataset on disk does not follow docs/interfaces.md."""

    def __init__(self, path: object, problem: str, *, field: str | None = None,
                 expected: object = None, found: object = None) -> None:
        parts = [f"{path}: {problem}"]
        if field is not None:
            parts.append(f"field {field!r}")
        if expected is not None or found is not None:
            parts.append(f"expected {expected}, found {found}")
        super().__init__("; ".join(parts))
        self.path = path
        self.field = field
        self.expected = expected
        self.found = found


class CheckpointError(DualdriveError, ValueError):
    """A checkpoint is missing, unreadable or belongs to another model."""
