"""hhpe.replay: recorded and synthetic sources of depth frames (datasets, recordings, renderer)."""

from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, HhpeError, SettingError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.sources import IndexedSource, Source, SourceSpec, open_source, register_source

__all__ = [
    "DatasetFormatError",
    "DatasetNotFoundError",
    "Frame",
    "HhpeError",
    "IndexedSource",
    "SettingError",
    "Source",
    "SourceError",
    "SourceSpec",
    "open_source",
    "register_source",
]
