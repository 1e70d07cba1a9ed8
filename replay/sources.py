"""Sources by URI: a small registry, so ``--source replay:nyu`` is a lookup, not an if-chain.

URI grammar (options after ``?`` as ``key=value`` pairs joined by ``&``)::

    replay:nyu[:PATH][?split=test&view=1]    NYU hand pose dataset (bundled clip without PATH)
    replay:icvl:PATH[?split=test]           ICVL
    replay:msra:PATH[?subjects=P0,P1&gestures=1,IP]   MSRA 2015
    replay:png:DIR[?unit_mm=U&fx=&fy=&cx=&cy=&fps=30&hand=right]   16-bit depth PNGs of any camera
                                             (or the keys in DIR/camera.json; hhpe.replay.png)
    replay:PATH                              our own recording (a directory with meta.json)
    replay:PATH.mcap[?paced=1]               a depthai .mcap recording (host-only ReplayMessage)
    replay:bag:FILE[?paced=0]                a RealSense .bag / .db3 recording (hhpe.device.realsense)
    oak[:MXID][?fps=30&size=640x400]         a Luxonis OAK camera (hhpe.device.oak)
    realsense[:SERIAL][?width=640&height=480&fps=30&filters=spatial,temporal,holes&hand=unknown]
                                             an Intel RealSense camera (hhpe.device.realsense)
    synthetic[:PRESET][?seed=0&frames=1000]  the synthetic renderer

A module registers a factory with ``@register_source("replay:nyu")``; the factory receives the
parsed :class:`SourceSpec`. The built-in ones are listed in ``BUILTIN_SCHEMES`` and imported
when a URI of their scheme is first opened.
"""

from __future__ import annotations

import abc
import importlib
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, SourceError
from hhpe.replay.frame import Frame

#: What a source can say of the hand it shows: ``unknown`` where its data does not say.
SOURCE_HANDS = ("right", "left", "unknown")


class Source(abc.ABC):
    """A stream of :class:`Frame`. ``fps`` is the recorded rate (None when unknown); ``hand`` the
    hand its frames show as they are delivered (``SOURCE_HANDS``; the stream's ``--hand`` defaults
    to it)."""

    name: str = "source"
    fps: float | None = None
    hand: str = "unknown"
    #: a line for the user about what plays (a bundled clip, a recording cut short), or None
    notice: str | None = None
    #: whether the source keeps its recorded timing itself (the stream then does not pace it)
    paced: bool = False
    #: whether its frames are drawn independently (no frame's pose informs the next: a test set)
    independent: bool = False
    #: a camera: it reports a ``DeviceStatus`` (``status``) and calls ``on_status`` on each change
    live: bool = False

    @abc.abstractmethod
    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None:  # noqa: B027 (a no-op by default: most sources hold nothing open)
        """Release files or devices. Idempotent."""

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class IndexedSource(Source):
    """A finite source with random access (datasets, recordings, the bundled clip)."""

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def read(self, index: int) -> Frame:
        """Frame ``index`` (0-based); raises ``IndexError`` outside ``range(len(self))``."""

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"{self.name}: frame {index} out of range (0..{n - 1})")
        return self.read(index % n)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.read(i)


def available_memory_bytes() -> int | None:
    """Memory the system can still give (``MemAvailable``), or None where it cannot tell."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


class PreloadedSource(IndexedSource):
    """Every frame of an indexed source read (decoded) once, up front, then served from memory.

    For replays faster than their files decode (``hhpe-stream --preload``): reading a frame is
    then a lookup, so the producer no longer competes with the estimator for the CPU. Frames
    the source cannot read stay errors: :meth:`read` raises them again, as the source would have,
    so the stream counts them as it always does. The depth arrays are made read-only (they are
    served again on every loop).

    Args:
        source: the source to read; closed once it is read.
        max_bytes: refuse (:class:`SourceError`, before reading everything) when the frames
            would take more than this; None: half of the memory available now.
        progress: called with (frames read, total) now and then.
    """

    def __init__(self, source: IndexedSource, *, max_bytes: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> None:
        self.name = source.name
        self.fps = source.fps
        self.hand = source.hand
        self.notice = source.notice
        self.independent = source.independent
        why = "allowed"
        if max_bytes is None:
            avail = available_memory_bytes()
            max_bytes, why = (2 << 30, why) if avail is None else (avail // 2, "allowed (half the memory available)")
        n = len(source)
        self._items: list[Frame | DatasetFormatError | DatasetNotFoundError] = []
        self.nbytes = 0
        readable = 0
        try:
            for i in range(n):
                try:
                    frame = source.read(i)
                except (DatasetFormatError, DatasetNotFoundError) as e:
                    self._items.append(e)
                    continue
                frame.depth_mm.flags.writeable = False
                self.nbytes += frame.depth_mm.nbytes
                readable += 1
                need = self.nbytes / readable * n
                if need > max_bytes:
                    raise SourceError(f"{source.name}: preloading its {n} frames needs about {need / 2**20:.0f} MB, "
                                      f"more than the {max_bytes / 2**20:.0f} MB {why}; play it without preloading")
                self._items.append(frame)
                if progress is not None and (i % 64 == 63 or i == n - 1):
                    progress(i + 1, n)
        finally:
            source.close()

    def __len__(self) -> int:
        return len(self._items)

    def read(self, index: int) -> Frame:
        item = self._items[index]
        if isinstance(item, Exception):
            raise item.with_traceback(None)
        return item


@dataclass(frozen=True)
class SourceSpec:
    """A parsed source URI."""

    uri: str
    scheme: str
    path: str | None = None
    options: dict[str, str] = field(default_factory=dict)

    def option(self, key: str, default: str | None = None) -> str | None:
        return self.options.get(key, default)

    def int_option(self, key: str, default: int) -> int:
        raw = self.options.get(key)
        if raw is None:
            return default
        try:
            return int(raw)
        except ValueError:
            raise SourceError(f"{self.uri}: option {key}={raw!r} is not an integer") from None

    def check_options(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.options) - allowed)
        if unknown:
            raise SourceError(f"{self.uri}: unknown option(s) {', '.join(unknown)}; "
                              f"{self.scheme} takes {', '.join(sorted(allowed)) or 'none'}")


SourceFactory = Callable[[SourceSpec], Source]
_REGISTRY: dict[str, SourceFactory] = {}
#: Where each built-in scheme's factory lives. A module is imported only when a URI of its scheme
#: is opened, so a camera that is not there says so without waiting for numba and scipy to load.
BUILTIN_SCHEMES: dict[str, str] = {
    "replay:nyu": "hhpe.replay.nyu",
    "replay:icvl": "hhpe.replay.icvl",
    "replay:msra": "hhpe.replay.msra",
    "replay:png": "hhpe.replay.png",
    "replay:bag": "hhpe.device.realsense",
    "replay": "hhpe.replay.recording",
    "synthetic": "hhpe.replay.synthetic",
    "oak": "hhpe.device.oak",
    "realsense": "hhpe.device.realsense",
}


def register_source(scheme: str) -> Callable[[SourceFactory], SourceFactory]:
    """Decorator: ``factory`` opens URIs of ``scheme`` (``"replay:nyu"``, ``"synthetic"``, ...)."""

    def deco(factory: SourceFactory) -> SourceFactory:
        if scheme in _REGISTRY and _REGISTRY[scheme] is not factory:
            raise ValueError(f"source scheme {scheme!r} is registered twice")
        _REGISTRY[scheme] = factory
        return factory

    return deco


def _known() -> set[str]:
    return set(_REGISTRY) | set(BUILTIN_SCHEMES)


def _factory(scheme: str) -> SourceFactory:
    """The factory of ``scheme``, importing its built-in module the first time."""
    if scheme not in _REGISTRY:
        importlib.import_module(BUILTIN_SCHEMES[scheme])
        if scheme not in _REGISTRY:   # a module that does not register what the table says
            raise RuntimeError(f"{BUILTIN_SCHEMES[scheme]} does not register source scheme {scheme!r}")
    return _REGISTRY[scheme]


def registered_schemes() -> list[str]:
    return sorted(_known())


def parse_uri(uri: str) -> SourceSpec:
    """Split a URI into scheme, path and options (no file is touched)."""
    if not isinstance(uri, str) or not uri.strip():
        raise SourceError(f"empty source URI {uri!r}")
    known = _known()
    body, _, query = uri.partition("?")
    options: dict[str, str] = {}
    if query:
        for item in query.split("&"):
            key, eq, value = item.partition("=")
            if not eq or not key:
                raise SourceError(f"{uri}: option {item!r} is not key=value")
            options[key] = value
    head, _, rest = body.partition(":")
    sub, _, subrest = rest.partition(":")
    if f"{head}:{sub}" in known:
        return SourceSpec(uri, f"{head}:{sub}", subrest or None, options)
    if head in known:
        return SourceSpec(uri, head, rest or None, options)
    raise SourceError(f"unknown source {uri!r}; known: {', '.join(sorted(known))}")


def open_source(uri: str) -> Source:
    """Open a source by URI. Raises :class:`SourceError` (or a subclass) with a clear message."""
    spec = parse_uri(uri)
    return _factory(spec.scheme)(spec)
