"""Typed errors of every source. Each names the file or value and what is wrong with it."""

from __future__ import annotations

from pathlib import Path


class HhpeError(Exception):
    """Base class of the errors hhpe raises on purpose; the CLIs report these in one line."""


class SourceError(HhpeError):
    """A source URI or option that cannot be opened (unknown scheme, bad option value)."""


class DatasetNotFoundError(SourceError):
    """A dataset folder or file that does not exist."""

    def __init__(self, path: str | Path, what: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: {what}")


class DatasetFormatError(HhpeError):
    """A file that exists but does not follow its format (corrupt, truncated, wrong size, ...)."""

    def __init__(self, path: str | Path, what: str) -> None:
        self.path = Path(path)
        self.what = what
        super().__init__(f"{self.path}: {what}")
