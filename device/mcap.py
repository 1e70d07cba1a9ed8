"""depthai ``.mcap`` recordings of depth: recording through a host-only pipeline, and ``replay:PATH.mcap``.

Recording (:class:`McapWriter`): a host-only ``dai.Pipeline(False)`` in which a
``dai.node.ThreadedHostNode`` sends each frame as a RAW16 ``ImgFrame`` (intrinsics as its
transformation, ``capture_ns`` as its timestamps) into ``dai.node.RecordMessage``. The same
kind of file comes from a live OAK (``OakSource(record_mcap=...)``), where the device's depth
output is linked into RecordMessage directly.

Alongside ``NAME.mcap`` the writer puts ``NAME.mcap.json`` (the sidecar)::

    {"format": "hhpe-mcap-sidecar", "version": 2, "stream": "depth", "units": "mm",
     "intrinsics": {"fx", "fy", "cx", "cy", "width", "height"} or null,
     "fps": float or null, "device": {free-form}, "frames": int or null (unknown for a live
     OAK, whose recorder may hold frames the host skipped), "hand": "right" | "left" |
     "unknown" (the hand the frames show), "created": ISO 8601 UTC}

Version 1 (without ``hand``) still reads, as ``unknown``.

Replay (:class:`McapSource`) plays the file through a host-only pipeline with
``dai.node.ReplayMessage``. Not simply with ``setLoop(False)``: at the end of the file
ReplayMessage stops the pipeline right after sending the last message, which closes the output
queue and drops the frames still in it (measured: 6 of 40 short files lost their last 1-2
frames). The number of messages is in the MCAP file's summary (its Statistics record), so the
replay loops (``setLoop(True)``) and stops itself after exactly that many messages: the first
pass is the file as recorded (later passes renumber and shift timestamps). A file without
statistics falls back to ``setLoop(False)``, where end of file is the queue's
``QueueException`` (and the last frames may be lost; ``notice`` says so).
Intrinsics come from each frame's transformation (depthai stores it in the .mcap; both the
device and our writer set it); the sidecar's intrinsics are the fallback for frames without
one. ``fps`` and ``device`` come from the sidecar when there is one. Timestamps: depthai's
Python API has microsecond resolution, so a replayed ``capture_ns`` is the recorded one
truncated to the microsecond. By default the replay runs as fast as it is read (the stream
paces replays itself); ``paced=True`` lets ReplayMessage keep the recorded timing.
"""

from __future__ import annotations

import json
import math
import queue
import struct
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from hhpe.device.oak import frame_from_imgframe, imgframe_from_frame, import_depthai
from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import DatasetFormatError, HhpeError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.native import require_file
from hhpe.replay.sources import SOURCE_HANDS, Source, SourceSpec

SIDECAR_FORMAT = "hhpe-mcap-sidecar"
SIDECAR_VERSION = 2
_READABLE_SIDECARS = (1, 2)
#: Every MCAP file starts and, once complete, ends with these bytes.
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: ReplayMessage's rate when not pacing: high enough never to be the bottleneck.
UNPACED_FPS = 1e6
#: How long a replay may go without delivering a frame before it counts as stuck, s.
REPLAY_STALL_S = 30.0
#: How long close() waits for RecordMessage to take the frames already sent, s.
FLUSH_TIMEOUT_S = 60.0
#: RecordMessage compression: measured about 4 ms per 640x400 frame with FAST against 130-170 ms
#: with depthai's DEFAULT, for files about 50 % larger; a live 30 fps stream needs FAST.
DEFAULT_COMPRESSION = "FAST"


class McapExistsError(HhpeError, FileExistsError):
    """The .mcap to record already exists."""


def sidecar_path(path: str | Path) -> Path:
    """``NAME.mcap.json`` next to ``NAME.mcap``."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def write_sidecar(path: str | Path, *, intrinsics: Intrinsics | None, fps: float | None, device: dict | None,
                  frames: int | None, hand: str = "unknown") -> Path:
    """Write the sidecar of the recording ``path`` (see the module docstring); returns its path.

    Raises ``OSError`` if it cannot be written, ``TypeError`` if ``device`` is not JSON.
    """
    meta = {"format": SIDECAR_FORMAT, "version": SIDECAR_VERSION, "stream": "depth", "units": "mm",
            "intrinsics": None if intrinsics is None else intrinsics.to_dict(),
            "fps": None if fps is None else float(fps), "device": dict(device or {}),
            "frames": None if frames is None else int(frames), "hand": hand,
            "created": datetime.now(UTC).isoformat(timespec="seconds")}
    out = sidecar_path(path)
    out.write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return out


def read_sidecar(path: str | Path) -> dict | None:
    """The sidecar of the recording ``path`` as ``{"intrinsics": Intrinsics | None, "fps": float | None,
    "device": dict, "frames": int | None, "hand": str}``, or None when there is none.

    Raises ``DatasetFormatError`` for a sidecar that exists but is malformed.
    """
    p = sidecar_path(path)
    if not p.is_file():
        return None
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise DatasetFormatError(p, f"not a readable JSON file ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != SIDECAR_FORMAT:
        raise DatasetFormatError(p, f"not an {SIDECAR_FORMAT} file")
    version = meta.get("version")
    if isinstance(version, bool) or version not in _READABLE_SIDECARS:
        raise DatasetFormatError(p, f"version {version!r}; this hhpe reads {', '.join(map(str, _READABLE_SIDECARS))}")
    hand = meta.get("hand", "unknown") if version == 1 else meta.get("hand")
    if hand not in SOURCE_HANDS:
        raise DatasetFormatError(p, f"hand must be one of {', '.join(SOURCE_HANDS)}, got {hand!r}")
    try:
        k = meta.get("intrinsics")
        intrinsics = None if k is None else Intrinsics.from_dict(k)
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetFormatError(p, f"bad intrinsics ({type(e).__name__}: {e})") from None
    fps = meta.get("fps")
    if fps is not None and not (isinstance(fps, int | float) and not isinstance(fps, bool) and fps > 0
                                and math.isfinite(fps)):
        raise DatasetFormatError(p, f"fps must be a positive number or null, got {fps!r}")
    device = meta.get("device", {})
    if not isinstance(device, dict):
        raise DatasetFormatError(p, f"device must be an object, got {device!r}")
    frames = meta.get("frames")
    return {"intrinsics": intrinsics, "fps": None if fps is None else float(fps), "device": device,
            "frames": frames if isinstance(frames, int) and not isinstance(frames, bool) else None, "hand": hand}


_FOOTER_OPCODE = 0x02
_STATISTICS_OPCODE = 0x0B
_FOOTER_SIZE = 1 + 8 + 20          # opcode, record length, summary_start, summary_offset_start, crc
_MAX_SUMMARY_BYTES = 64 << 20      # far above a real summary; a bigger claim is a corrupt file


def mcap_message_count(path: str | Path) -> int | None:
    """Number of messages of a complete MCAP file, from its summary's Statistics record (None
    when the file has no statistics). Reads only the footer and the summary.

    Raises ``DatasetFormatError`` unless ``path`` is a complete MCAP file: magic bytes at both
    ends and a well-formed footer (depthai cannot replay a file cut short before its footer).
    """
    path = Path(path)
    magic = len(MCAP_MAGIC)
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(magic)
            if head != MCAP_MAGIC:
                raise DatasetFormatError(path, "not an MCAP file (no MCAP magic at the start)")
            if size < 2 * magic + _FOOTER_SIZE:
                raise DatasetFormatError(path, "MCAP file is incomplete (no footer: the recording was cut short)")
            f.seek(size - magic - _FOOTER_SIZE)
            footer = f.read(_FOOTER_SIZE + magic)
            if footer[_FOOTER_SIZE:] != MCAP_MAGIC or footer[0] != _FOOTER_OPCODE:
                raise DatasetFormatError(path, "MCAP file is incomplete (no footer: the recording was cut short)")
            length, summary_start, summary_offset_start = struct.unpack_from("<QQQ", footer, 1)
            footer_at = size - magic - _FOOTER_SIZE
            summary_end = summary_offset_start or footer_at
            if length != 20 or not (summary_start == 0 or magic <= summary_start <= summary_end <= footer_at):
                raise DatasetFormatError(path, "MCAP footer is corrupt")
            if summary_start == 0 or summary_end - summary_start > _MAX_SUMMARY_BYTES:
                return None
            f.seek(summary_start)
            summary = f.read(summary_end - summary_start)
    except OSError as e:
        raise DatasetFormatError(path, f"cannot read ({e.strerror or e})") from None
    pos = 0
    while pos + 9 <= len(summary):
        opcode = summary[pos]
        (length,) = struct.unpack_from("<Q", summary, pos + 1)
        body_at = pos + 9
        if body_at + length > len(summary):
            raise DatasetFormatError(path, "MCAP summary is corrupt")
        if opcode == _STATISTICS_OPCODE and length >= 8:
            return struct.unpack_from("<Q", summary, body_at)[0]
        pos = body_at + length
    return None


def check_mcap(path: Path) -> None:
    """Raise ``DatasetFormatError`` unless ``path`` is a complete MCAP file (see :func:`mcap_message_count`)."""
    mcap_message_count(path)


def compression_level(name: str) -> Any:
    """``dai.RecordConfig.CompressionLevel`` by name; ``SourceError`` for an unknown one."""
    levels = import_depthai().RecordConfig.CompressionLevel.__members__
    try:
        return levels[name.upper()]
    except KeyError:
        raise SourceError(f"unknown .mcap compression {name!r}; known: {', '.join(levels)}") from None


# -- recording ---------------------------------------------------------------------------------

_FEEDER: type | None = None


def _feeder_class() -> type:
    """The ThreadedHostNode that forwards ImgFrames from a Python queue (defined once depthai is in)."""
    global _FEEDER
    if _FEEDER is None:
        dai = import_depthai()

        class _Feeder(dai.node.ThreadedHostNode):
            def __init__(self) -> None:
                super().__init__()
                self.out = self.createOutput()
                self.inbox: queue.Queue = queue.Queue()
                self.finished = threading.Event()
                self.error: Exception | None = None

            def run(self) -> None:
                try:
                    while self.isRunning():
                        try:
                            item = self.inbox.get(timeout=0.1)
                        except queue.Empty:
                            continue
                        if item is None:
                            break
                        self.out.send(item)
                except Exception as e:  # reported by McapWriter.close, in the caller's thread
                    self.error = e
                finally:
                    self.finished.set()

        _FEEDER = _Feeder
    return _FEEDER


class McapWriter:
    """Records depth frames to a depthai ``.mcap`` (and its sidecar) through a host-only pipeline.

    Args:
        path: the ``.mcap`` to write; must not exist; its directory must.
        fps: nominal frame rate for the sidecar (None when unknown).
        device: free-form JSON description of the camera, for the sidecar.
        queue_size: frames buffered between :meth:`write` and the recorder; ``write`` blocks
            when it is full (a recording never drops frames).
        compression: a ``dai.RecordConfig.CompressionLevel`` name (NONE, FASTEST, FAST, DEFAULT,
            SLOW, SLOWEST).

    Raises:
        McapExistsError: ``path`` exists.
        SourceError: its directory does not exist, or depthai cannot start the pipeline.
    """

    def __init__(self, path: str | Path, *, fps: float | None = None, device: dict | None = None,
                 queue_size: int = 8, compression: str = DEFAULT_COMPRESSION, hand: str = "unknown") -> None:
        self.path = Path(path)
        if hand not in SOURCE_HANDS:
            raise ValueError(f"hand must be one of {', '.join(SOURCE_HANDS)}, got {hand!r}")
        self.hand = hand
        if self.path.exists():
            raise McapExistsError(f"{self.path}: exists; refusing to overwrite a recording")
        if not self.path.parent.is_dir():
            raise SourceError(f"{self.path}: directory {self.path.parent} does not exist")
        self.fps = fps
        self.device = dict(device or {})
        self.count = 0
        self.intrinsics: Intrinsics | None = None
        self._closed = False
        dai = import_depthai()
        self._pipeline = dai.Pipeline(False)
        self._feeder = self._pipeline.create(_feeder_class())
        self._feeder.inbox = queue.Queue(maxsize=queue_size)
        self._recorder = self._pipeline.create(dai.node.RecordMessage)
        self._recorder.setRecordFile(str(self.path))
        self._recorder.setCompressionLevel(compression_level(compression))
        self._feeder.out.link(self._recorder.input)
        try:
            self._pipeline.start()
        except RuntimeError as e:
            raise SourceError(f"{self.path}: depthai could not start the recording pipeline ({e})") from None

    def write(self, frame: Frame) -> None:
        """Queue ``frame`` for recording (blocks while the recorder is behind).

        Raises ``ValueError`` when closed, :class:`SourceError` when the recorder failed.
        """
        if self.intrinsics is None:
            self.intrinsics = frame.intrinsics
        self.write_message(imgframe_from_frame(frame))

    def write_message(self, msg: Any) -> None:
        """Queue a depthai message as it is (e.g. an ``ImgFrame`` from a device); blocks like :meth:`write`.

        Raises ``ValueError`` when closed, :class:`SourceError` when the recorder failed.
        """
        if self._closed:
            raise ValueError(f"{self.path}: recording is closed")
        self._raise_feeder_error()
        self._feeder.inbox.put(msg)
        self.count += 1

    def _raise_feeder_error(self) -> None:
        if self._feeder.error is not None:
            raise SourceError(f"{self.path}: recording failed ({self._feeder.error})")

    def close(self) -> None:
        """Record every frame written, stop the pipeline and write the sidecar. Idempotent.

        Raises :class:`SourceError` when frames could not be recorded.
        """
        if self._closed:
            return
        self._closed = True
        self._feeder.inbox.put(None)
        deadline = time.monotonic() + FLUSH_TIMEOUT_S
        self._feeder.finished.wait(FLUSH_TIMEOUT_S)
        # RecordMessage drops what is still in its input queue when the pipeline stops: wait for it
        # to take the last frame (it writes a frame before taking the next).
        while self._recorder.input.getSize() > 0 and time.monotonic() < deadline:
            time.sleep(0.002)
        stuck = self._recorder.input.getSize()
        _stop(self._pipeline)  # wait() joins the recorder's thread: only then is the footer written
        self._raise_feeder_error()
        if not self._feeder.finished.is_set() or stuck:
            raise SourceError(f"{self.path}: the recorder did not take every frame within {FLUSH_TIMEOUT_S:g} s")
        write_sidecar(self.path, intrinsics=self.intrinsics, fps=self.fps, device=self.device, frames=self.count,
                      hand=self.hand)

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stop(pipeline: Any) -> None:
    """Stop a host pipeline and join its threads (a node thread alive at interpreter exit aborts)."""
    pipeline.stop()
    pipeline.wait()


# -- replay ------------------------------------------------------------------------------------

class McapSource(Source):
    """Depth frames of a depthai ``.mcap`` (see the module docstring). Iterating again replays
    the file again; frames are numbered from 0 in file order.

    Raises (at open):
        DatasetNotFoundError: the file does not exist.
        DatasetFormatError: not a complete MCAP file, or a malformed sidecar.
    Raises (while iterating):
        SourceError: a message that is not RAW16 depth, a frame without intrinsics (and no
            sidecar), or a replay that stalls.
    """

    def __init__(self, path: str | Path, *, paced: bool = False) -> None:
        self.path = require_file(Path(path), "depthai .mcap recording")
        #: Messages in the file (None: the file has no statistics).
        self.message_count = mcap_message_count(self.path)
        self.notice: str | None = None if self.message_count is not None else (
            f"{self.path}: the MCAP file has no message statistics; depthai may drop the last frames")
        self.name = "replay:mcap"
        self.paced = paced
        meta = read_sidecar(self.path)
        self.intrinsics: Intrinsics | None = meta["intrinsics"] if meta else None
        self.fps: float | None = meta["fps"] if meta else None
        self.device: dict = meta["device"] if meta else {}
        self.expected_frames: int | None = meta["frames"] if meta else None
        self.hand: str = meta["hand"] if meta else "unknown"
        self._pipeline: Any = None
        self._lock = threading.Lock()

    def __iter__(self) -> Iterator[Frame]:
        if self.message_count == 0:
            return
        dai = import_depthai()
        pipeline = dai.Pipeline(False)
        replay = pipeline.create(dai.node.ReplayMessage)
        replay.setReplayFile(str(self.path))
        # Looping and stopping after message_count messages loses no frame at the end (module docstring).
        replay.setLoop(self.message_count is not None)
        if not self.paced:
            replay.setFps(UNPACED_FPS)
        # Blocking: the replay waits for the reader, so no frame is lost.
        out = replay.out.createOutputQueue(maxSize=4, blocking=True)
        with self._lock:
            self._pipeline = pipeline
        try:
            pipeline.start()
            index = 0
            while self.message_count is None or index < self.message_count:
                try:
                    msg = out.get(timedelta(seconds=REPLAY_STALL_S))
                except dai.MessageQueue.QueueException:
                    return  # the pipeline stopped: close(), or ReplayMessage gave up on the file
                if msg is None:
                    if not pipeline.isRunning():
                        return
                    raise SourceError(f"{self.path}: replay delivered nothing for {REPLAY_STALL_S:g} s")
                yield frame_from_imgframe(msg, index=index, source=self.name, fallback_intrinsics=self.intrinsics,
                                          label=f"{self.path} message {index}")
                index += 1
        finally:
            with self._lock:
                self._pipeline = None
            _stop(pipeline)

    def close(self) -> None:
        """Stop a replay in progress (an iteration in another thread ends). Idempotent."""
        with self._lock:
            pipeline = self._pipeline
        if pipeline is not None:
            pipeline.stop()


def open_mcap(path: str | Path, *, paced: bool = False) -> McapSource:
    """``replay:PATH.mcap``: a depthai recording of depth (see :class:`McapSource`)."""
    return McapSource(path, paced=paced)


def mcap_from_spec(spec: SourceSpec) -> McapSource:
    """``replay:PATH.mcap[?paced=1]`` from a parsed URI (``spec.path`` is the file)."""
    spec.check_options({"paced"})
    paced = spec.option("paced", "0")
    if paced not in ("0", "1", "true", "false"):
        raise SourceError(f"{spec.uri}: paced must be 0 or 1, got {paced!r}")
    if not spec.path:
        raise SourceError(f"{spec.uri}: give the file as replay:PATH.mcap")
    return McapSource(spec.path, paced=paced in ("1", "true"))
