"""OAK cameras through depthai 3.x: the ``oak[:MXID]`` source, with reconnection after an unplug.

``oak`` opens the first OAK found, ``oak:MXID`` a given one (its MXID / device id, as
``depthai.Device.getAllAvailableDevices()`` lists it). Options: ``fps`` (default 30), ``size``
(``640x400``), ``preset`` (StereoDepth preset, default ``DEFAULT``), ``attempts`` (reconnect
attempts before giving up, default 30; 0 = forever), ``backoff`` (first delay, s, default 0.5),
``max_backoff`` (s, default 5), ``timeout`` (s without a frame that counts as a lost device, default 2;
a session's first frame may take 15 s while the device boots).

What a frame holds (see :func:`frame_from_imgframe`):

- ``depth_mm``: StereoDepth's ``depth`` output, uint16 millimetres, 0 = no measurement.
- ``intrinsics``: from the frame's own ``getTransformation().getIntrinsicMatrix()``: the
  rectified, aligned depth image as delivered (raw calibration intrinsics do not match it).
- ``capture_ns``: the device's capture timestamp, ``ImgFrame.getTimestamp()``, which depthai
  has already translated into the host's monotonic clock (``time.monotonic_ns()`` on Linux),
  so ``time.monotonic_ns() - capture_ns`` is the latency since capture. depthai's Python API
  gives timestamps as ``datetime.timedelta``: microsecond resolution. The device's own clock
  (``getTimestampDevice()``) and sequence number are in ``extras``.

depthai is imported only when a device is opened, with ``DEPTHAI_LEVEL=error`` unless the
user set it, so importing this module (the source registry does) costs nothing.

After an unplug (the output queue closes, or no frame arrives for ``timeout`` s) the source
reconnects with exponential backoff (:class:`ReconnectPolicy`) and reports each step as a
:class:`DeviceStatus` (``status`` attribute and the ``on_status`` callback), which the stream
publishes. It raises :class:`DeviceLostError` when the attempts run out.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hhpe.device.reconnect import (  # noqa: F401 (re-exported: hhpe.device.oak's public names)
    DEFAULT_RECONNECT,
    RECONNECT_OPTIONS,
    STATUS_HISTORY,
    DeviceDescription,
    DeviceGone,
    DeviceLostError,
    DeviceNotFoundError,
    DeviceState,
    DeviceStatus,
    ReconnectingSource,
    ReconnectPolicy,
    float_option,
    policy_from_spec,
    session_file,
)
from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.sources import SourceSpec, register_source

#: Queue size of the depth output: the newest frame only (latest-frame semantics on the host).
OUTPUT_QUEUE_SIZE = 1


def import_depthai() -> Any:
    """depthai, imported on first use with its USB warning silenced (``DEPTHAI_LEVEL=error``
    unless the user set a level)."""
    os.environ.setdefault("DEPTHAI_LEVEL", "error")
    import depthai

    return depthai


def timedelta_ns(td: _dt.timedelta) -> int:
    """A ``datetime.timedelta`` (depthai's timestamps) as integer nanoseconds, exactly."""
    return ((td.days * 86_400 + td.seconds) * 1_000_000 + td.microseconds) * 1_000


def ns_timedelta(ns: int) -> _dt.timedelta:
    """Nanoseconds → ``timedelta``, truncated to the microsecond (depthai's resolution)."""
    return _dt.timedelta(microseconds=int(ns) // 1_000)


# -- conversion between depthai ImgFrames and our Frames --------------------------------------

def intrinsics_of(msg: Any, fallback: Intrinsics | None = None) -> Intrinsics:
    """Pinhole intrinsics of an ``ImgFrame`` from its transformation, or ``fallback`` when it
    carries none (an invalid transformation, or one whose size is not the frame's).

    Raises ``SourceError`` when there is neither.
    """
    width, height = int(msg.getWidth()), int(msg.getHeight())
    tr = msg.getTransformation()
    if tr.isValid() and tuple(tr.getSize()) == (width, height):
        k = np.asarray(tr.getIntrinsicMatrix(), dtype=np.float64)
        try:
            return Intrinsics(fx=k[0, 0], fy=k[1, 1], cx=k[0, 2], cy=k[1, 2], width=width, height=height)
        except ValueError as e:
            raise SourceError(f"frame {msg.getSequenceNum()}: bad intrinsics in its transformation ({e})") from None
    if fallback is not None:
        if fallback.shape != (height, width):
            raise SourceError(f"frame {msg.getSequenceNum()} is {width}x{height} but the stored intrinsics are "
                              f"{fallback.width}x{fallback.height}")
        return fallback
    raise SourceError(f"frame {msg.getSequenceNum()} carries no intrinsics (no valid transformation) "
                      f"and none are stored with it")


def frame_from_imgframe(msg: Any, *, index: int, source: str, fallback_intrinsics: Intrinsics | None = None,
                        label: str = "") -> Frame:
    """Our :class:`Frame` from a depthai RAW16 depth ``ImgFrame`` (see the module docstring).

    Raises:
        SourceError: not a 16-bit single-channel frame, or no intrinsics.
    """
    dai = import_depthai()
    if not isinstance(msg, dai.ImgFrame):
        raise SourceError(f"{source}: expected a depth ImgFrame, got {type(msg).__name__}")
    if msg.getType() != dai.ImgFrame.Type.RAW16:
        raise SourceError(f"{source}: frame {msg.getSequenceNum()} is {msg.getType().name}, not RAW16 depth")
    intrinsics = intrinsics_of(msg, fallback_intrinsics)
    depth = msg.getFrame()  # a copy owned by numpy
    if depth.dtype != np.uint16 or depth.shape != intrinsics.shape:
        raise SourceError(f"{source}: frame {msg.getSequenceNum()} is {depth.dtype} {depth.shape}, "
                          f"expected uint16 {intrinsics.shape}")
    return Frame(
        depth_mm=np.ascontiguousarray(depth), intrinsics=intrinsics, capture_ns=timedelta_ns(msg.getTimestamp()),
        source=source, index=index, label=label or f"{source} sequence {msg.getSequenceNum()}",
        extras={"sequence_num": int(msg.getSequenceNum()),
                "device_timestamp_ns": timedelta_ns(msg.getTimestampDevice())},
    )


def imgframe_from_frame(frame: Frame, *, sequence_num: int | None = None) -> Any:
    """A RAW16 ``ImgFrame`` holding ``frame``: depth, intrinsics as its transformation, and
    ``capture_ns`` as both timestamps (truncated to the microsecond)."""
    dai = import_depthai()
    msg = dai.ImgFrame()
    msg.setCvFrame(np.ascontiguousarray(frame.depth_mm, dtype=np.uint16), dai.ImgFrame.Type.RAW16)
    k = frame.intrinsics
    msg.setTransformation(dai.ImgTransformation(k.width, k.height, [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy],
                                                                    [0.0, 0.0, 1.0]]))
    msg.setSequenceNum(frame.index if sequence_num is None else sequence_num)
    ts = ns_timedelta(frame.capture_ns)
    msg.setTimestamp(ts)
    msg.setTimestampDevice(ts)
    return msg


# -- devices -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class OakConfig:
    """What the OAK pipeline streams."""

    size: tuple[int, int] = (640, 400)   # (width, height) of the depth image, px
    fps: float = 30.0
    preset: str = "DEFAULT"              # dai.node.StereoDepth.PresetMode name
    frame_timeout_s: float = 2.0         # no frame for this long: the device counts as lost
    first_frame_timeout_s: float = 15.0  # the same for a session's first frame (the device boots)


class OakSession:
    """An open device pipeline: its depth output queue and what stops it.

    ``get`` returns the next depthai ``ImgFrame``, or raises :class:`DeviceGone` when the
    device went away (the queue closed, the pipeline stopped, or no frame within the timeout).
    """

    def __init__(self, queue: Any, *, device_info: dict, pipeline: Any = None) -> None:
        self.queue = queue
        self.pipeline = pipeline
        self.device_info = dict(device_info)

    def get(self, timeout_s: float) -> Any:
        dai = import_depthai()
        try:
            msg = self.queue.get(_dt.timedelta(seconds=timeout_s))
        except (dai.MessageQueue.QueueException, RuntimeError) as e:
            raise DeviceGone(f"the depth queue closed ({e or type(e).__name__})") from None
        if msg is None:
            if self.pipeline is not None and not self.pipeline.isRunning():
                raise DeviceGone("the pipeline stopped")
            raise DeviceGone(f"no frame for {timeout_s:g} s")
        return msg

    def close(self) -> None:
        """Stop the pipeline (and with it the device) and close the queue. Idempotent."""
        if self.pipeline is not None:
            try:
                self.pipeline.stop()
                self.pipeline.wait()  # join the host threads: one alive at interpreter exit aborts
            except RuntimeError:  # stopping a pipeline whose device is already gone
                pass
        try:
            self.queue.close()
        except RuntimeError:
            pass


DeviceFinder = Callable[[], list[DeviceDescription]]
SessionOpener = Callable[[str | None, OakConfig, Path | None], OakSession]


def find_devices() -> list[DeviceDescription]:
    """The OAKs depthai can see now (about 0.5 s; never the 11 s connection timeout)."""
    dai = import_depthai()
    out = []
    for info in dai.Device.getAllAvailableDevices():
        out.append(DeviceDescription(device_id=info.getDeviceId(), name=str(info.name),
                                     state=getattr(info.state, "name", str(info.state)),
                                     protocol=getattr(info.protocol, "name", str(info.protocol)),
                                     platform=getattr(info.platform, "name", str(info.platform))))
    return out


def open_device(device_id: str | None, config: OakConfig, record_mcap: Path | None = None) -> OakSession:
    """Start a StereoDepth pipeline on an OAK (needs hardware).

    Args:
        device_id: the device to open (None: the first available).
        config: depth size, fps, preset.
        record_mcap: also record the depth stream to this .mcap with depthai's RecordMessage.

    Raises:
        SourceError: depthai cannot open the device or build the pipeline.
    """
    dai = import_depthai()
    try:
        preset = dai.node.StereoDepth.PresetMode.__members__[config.preset]
    except KeyError:
        raise SourceError(f"unknown StereoDepth preset {config.preset!r}; known: "
                          f"{', '.join(dai.node.StereoDepth.PresetMode.__members__)}") from None
    device = None
    try:
        device = dai.Device(dai.DeviceInfo(device_id)) if device_id else dai.Device()
        pipeline = dai.Pipeline(device)
        stereo = pipeline.create(dai.node.StereoDepth).build(autoCreateCameras=True, presetMode=preset,
                                                             size=tuple(config.size), fps=config.fps)
        queue = stereo.depth.createOutputQueue(maxSize=OUTPUT_QUEUE_SIZE, blocking=False)
        if record_mcap is not None:
            recorder = pipeline.create(dai.node.RecordMessage)
            recorder.setRecordFile(str(record_mcap))
            # FAST: depthai's DEFAULT compression takes longer than a frame period (see device.mcap).
            recorder.setCompressionLevel(dai.RecordConfig.CompressionLevel.FAST)
            stereo.depth.link(recorder.input)
        pipeline.start()
    except RuntimeError as e:
        if device is not None:
            device.close()
        raise SourceError(f"oak{':' + device_id if device_id else ''}: depthai could not start the device "
                          f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    info = {"kind": "oak", "device_id": device.getDeviceId(), "name": device.getDeviceName(),
            "depthai": dai.__version__, "stereo_preset": config.preset, "size": list(config.size),
            "fps": config.fps}
    return OakSession(queue, device_info=info, pipeline=pipeline)


# -- the source --------------------------------------------------------------------------------

class OakSource(ReconnectingSource):
    """Depth frames from an OAK, reconnecting after an unplug (see the module docstring and
    :class:`~hhpe.device.reconnect.ReconnectingSource`).

    Args:
        device_id: MXID / device id to open; None for the first one found.
        config: depth size, fps, preset, frame timeout.
        reconnect: backoff between reconnect attempts.
        record_mcap: also record depthai's own .mcap of the depth stream here (after a
            reconnect, session ``k`` records to ``NAME.k.mcap``).
        on_status: called with every :class:`DeviceStatus` (from the iterating thread).
        find: lists devices (default: this module's :func:`find_devices`); a seam for tests.
        open_session: opens a device (default: this module's :func:`open_device`); a seam for tests.

    Attributes:
        status: the latest :class:`DeviceStatus`.
        device_info: what the open session says about the device (JSON-serialisable).
        reconnects: how many times the device came back.

    Raises (at open):
        DeviceNotFoundError: no OAK is connected, or not ``device_id``; within about a second.
        SourceError: depthai cannot open it.
    """

    name = "oak"
    kind, kind_long, id_name, connect_hint = "OAK", "OAK device", "id", "connect one"

    def __init__(self, device_id: str | None = None, *, config: OakConfig = OakConfig(),
                 reconnect: ReconnectPolicy = DEFAULT_RECONNECT, record_mcap: str | Path | None = None,
                 on_status: Callable[[DeviceStatus], None] | None = None,
                 find: DeviceFinder | None = None, open_session: SessionOpener | None = None) -> None:
        self.name = f"oak:{device_id}" if device_id else "oak"
        self.config = config
        self.fps = config.fps
        self.record_mcap = None if record_mcap is None else Path(record_mcap)
        # Looked up at call time, so a test can replace the module's functions for a whole CLI run.
        self._find = find or (lambda: find_devices())
        self._open = open_session or (lambda *args: open_device(*args))
        super().__init__(device_id, reconnect=reconnect, frame_timeout_s=config.frame_timeout_s,
                         first_frame_timeout_s=config.first_frame_timeout_s, on_status=on_status)

    def _start_session(self) -> OakSession:
        mcap = None if self.record_mcap is None else session_file(self.record_mcap, self._sessions)
        return self._open(self.device_id, self.config, mcap)

    def _frame(self, session: OakSession, msg: Any, index: int) -> Frame:
        return frame_from_imgframe(msg, index=index, source=self.name)


def _parse_size(spec: SourceSpec, raw: str) -> tuple[int, int]:
    w, x, h = raw.partition("x")
    try:
        size = (int(w), int(h))
    except ValueError:
        raise SourceError(f"{spec.uri}: size must be WIDTHxHEIGHT, got {raw!r}") from None
    if not x or min(size) < 1:
        raise SourceError(f"{spec.uri}: size must be WIDTHxHEIGHT, got {raw!r}")
    return size


def config_from_spec(spec: SourceSpec) -> tuple[OakConfig, ReconnectPolicy]:
    """The device configuration and reconnect policy of an ``oak[:MXID]?...`` URI.

    Raises ``SourceError`` for unknown or malformed options.
    """
    spec.check_options({"fps", "size", "preset", "timeout", *RECONNECT_OPTIONS})
    config = OakConfig(
        size=_parse_size(spec, spec.option("size", "640x400")),
        fps=float_option(spec, "fps", 30.0, minimum=1.0),
        preset=spec.option("preset", "DEFAULT").upper(),
        frame_timeout_s=float_option(spec, "timeout", 2.0, minimum=0.05),
    )
    return config, policy_from_spec(spec)


@register_source("oak")
def open_oak(spec: SourceSpec) -> OakSource:
    """``oak[:MXID][?fps=30&size=640x400&preset=DEFAULT&attempts=30&backoff=0.5&max_backoff=5&timeout=2]``."""
    config, policy = config_from_spec(spec)
    return OakSource(spec.path, config=config, reconnect=policy)
