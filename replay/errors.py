"""Typed errors of every source. Each names the file or value and what is wrong with it."""

from __future__ import annotations

from pathlib import Path


class HhpeError(Exception):
    """Base class of the errors hhpe raises on purpose; the CLIs report these in one line."""


class SettingError(HhpeError):
    """A setting (a config field, a keyword argument, an option of a source or sink) given a
    value it cannot take. ``setting`` is its name as the library spells it (``frames``,
    ``rerun``); ``template`` the message, with ``{setting}`` where the name goes. A command line
    reports it with its own flag there (:meth:`with_name`): library errors name no command's flags."""

    def __init__(self, setting: str, template: str) -> None:
        self.setting = setting
        self.template = template
        super().__init__(self.with_name(setting))

    def with_name(self, name: str) -> str:
        """The message with ``name`` (e.g. ``--frames``) for the setting."""
        return self.template.replace("{setting}", name)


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
