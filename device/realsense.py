"""Intel RealSense cameras through pyrealsense2: the live ``realsense[:SERIAL]`` source, with
reconnection after an unplug, and ``replay:bag:FILE``, the SDK's own recordings.

``realsense`` opens the first RealSense found, ``realsense:SERIAL`` a given one (its serial number,
as ``rs-enumerate-devices`` or the RealSense Viewer shows it). Options::

    realsense[:SERIAL][?width=640&height=480&fps=30&filters=spatial,temporal,holes&preset=hand
                       &hand=right&timeout=2&attempts=30&backoff=0.5&max_backoff=5]

- ``width``, ``height``, ``fps``: the z16 depth stream to ask for (default 640x480 at 30; a mode the
  camera does not have is a one-line :class:`SourceError` naming it).
- ``filters``: SDK post-processing, off by default; a comma list of ``spatial``, ``temporal``,
  ``holes`` (hole filling, "farthest from around"), always applied in that order, in the depth
  domain, on the host. Each filter costs host CPU time on every frame.
- ``preset``: a visual preset of the depth sensor by its SDK name, ``hand``, ``high_accuracy``,
  ``default``, ... (D4xx); default: leave the camera's.
- ``hand``: ``right``, ``left`` or ``unknown`` (default): which hand the frames show; a camera
  cannot know (:attr:`RealSenseSource.hand`).
- ``timeout`` (s without a frame that counts as a lost camera, default 2), ``attempts``,
  ``backoff``, ``max_backoff``: the reconnect policy (:func:`hhpe.device.reconnect.policy_from_spec`).

What a frame holds (see :func:`frame_from_rs`):

- ``depth_mm``: the z16 counts times the device's depth unit (``depth_units``, metres per count:
  0.001 on D4xx and L515, 0.000125 on SR305, as the sensor reports it), rounded to uint16
  millimetres exactly as ``replay:png`` rounds (:func:`hhpe.replay.png.to_mm`); 0 = no depth.
  The unit is read from every frame (``depth_frame.get_units()``), so a unit changed while
  streaming applies at once.
- ``intrinsics``: the depth stream profile's pinhole intrinsics, for every frame (the distortion
  model is in ``extras``; its coefficients are not applied: zero on D4xx depth).
- ``capture_ns``: the frame's device timestamp (``get_timestamp()``, ms) in ns. Its clock is in
  ``extras["timestamp_domain"]``: ``global_time`` (the host's wall clock, D4xx default),
  ``hardware_clock`` (the camera's) or ``system_time`` (host arrival).
- ``extras``: ``frame_number``, ``timestamp_domain``, ``depth_units_m``, ``distortion`` and
  ``dropped_before``: frames the camera numbered but never delivered just before this one (a gap in
  frame numbers); :attr:`RealSenseSource.dropped_frames` sums them.

``RealSenseSource(record_sdk=PATH)`` also has the SDK record each session to its own file
(``rs.config.enable_record_to_file``: a ROS 2 ``.db3`` from SDK 2.57 on, :func:`sdk_recording_suffix`),
which ``replay:bag:PATH`` plays; ``hhpe-record --keep-sdk-recording`` uses it.

``replay:bag:FILE[?paced=0&hand=unknown]`` plays a recording of the SDK (the RealSense Viewer's
``.bag``, ROS 1; the ``.db3``, ROS 2 bag, that SDK 2.57 and later record) through its playback
device: by default as fast as it is read (``set_real_time(False)``: no frame dropped; the stream
paces replays itself from ``capture_ns``), or at the recorded pace with ``paced=1``.

pyrealsense2 is imported only when a camera or file is opened, so importing this module (the
source registry does) costs nothing and needs no SDK. Without the SDK, without a camera, or with
a missing or unreadable recording, opening raises one typed one-line error.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np

from hhpe.device.reconnect import (
    DEFAULT_RECONNECT,
    RECONNECT_OPTIONS,
    DeviceDescription,
    DeviceGone,
    DeviceNotFoundError,
    DeviceStatus,
    ReconnectingSource,
    ReconnectPolicy,
    float_option,
    policy_from_spec,
    session_file,
)
from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import DatasetFormatError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.native import require_file
from hhpe.replay.png import to_mm
from hhpe.replay.sources import SOURCE_HANDS, Source, SourceSpec, register_source

#: How to get the SDK, for the error that says it is missing.
INSTALL_HINT = "pip install 'hhpe-stream[realsense]'"
#: The SDK's post-processing filters we offer, in the order they are applied.
FILTERS = ("spatial", "temporal", "holes")
#: A wait for a frame is cut into polls this long, so that close() ends an iteration promptly.
POLL_S = 0.1
#: A replay that delivers nothing for this long, and has not ended, is stalled.
REPLAY_STALL_S = 10.0
#: The first SDK release that records ROS 2 ``.db3`` (and refuses ``.bag`` names); before it, ROS 1 ``.bag``.
ROS2_RECORDING_SDK = (2, 57)


class RealSenseUnavailableError(DeviceNotFoundError):
    """pyrealsense2 is not installed, or its native library cannot load."""


def sdk_recording_suffix(version: str) -> str:
    """The file extension SDK ``version`` (``pyrealsense2.__version__``, e.g. ``"2.59.1"``) records to:
    ``.db3`` from 2.57 on (it refuses any other name), ``.bag`` before."""
    try:
        major_minor = tuple(int(v) for v in version.split(".")[:2])
    except ValueError:
        raise SourceError(f"realsense: cannot read the SDK's version {version!r}") from None
    return ".db3" if major_minor >= ROS2_RECORDING_SDK else ".bag"


def import_realsense() -> Any:
    """pyrealsense2, imported on first use.

    Raises:
        RealSenseUnavailableError: not installed, or installed but not loadable (libusb missing).
    """
    try:
        import pyrealsense2
    except ImportError as e:
        if e.name == "pyrealsense2" or (e.name or "").startswith("pyrealsense2."):
            raise RealSenseUnavailableError(f"realsense: pyrealsense2 is not installed ({INSTALL_HINT})") from None
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        hint = "; install libusb-1.0 (Debian/Ubuntu: apt-get install libusb-1.0-0)" if "libusb" in why else ""
        raise RealSenseUnavailableError(f"realsense: pyrealsense2 is installed but cannot load ({why}){hint}") from None
    return pyrealsense2


# -- conversion of SDK frames to our Frames ----------------------------------------------------

def unit_mm(depth_units_m: float) -> float:
    """Millimetres per count from the SDK's ``depth_units`` (metres per count, a float32).

    The float32 is read as the shortest decimal that gives it back (0.0001250000059 → 0.000125), the
    unit the device was set to, so 0.125 mm counts round exactly as ``replay:png?unit_mm=0.125`` does.
    """
    u = float(Decimal(str(np.float32(depth_units_m))) * 1000)
    if not (np.isfinite(u) and u > 0):
        raise SourceError(f"realsense: depth unit {depth_units_m!r} m is not a positive number")
    return u


def intrinsics_of(profile: Any, width: int, height: int) -> Intrinsics:
    """Pinhole intrinsics of a video stream profile for a ``width`` x ``height`` frame.

    Raises ``SourceError`` when the profile's intrinsics are for another size or are not a camera.
    """
    try:
        k = profile.as_video_stream_profile().get_intrinsics()
    except RuntimeError as e:
        raise SourceError(f"realsense: the depth stream has no intrinsics ({e})") from None
    if (k.width, k.height) != (width, height):
        raise SourceError(f"realsense: a {width}x{height} depth frame, but its stream's intrinsics are for "
                          f"{k.width}x{k.height}")
    try:
        return Intrinsics(fx=k.fx, fy=k.fy, cx=k.ppx, cy=k.ppy, width=width, height=height)
    except ValueError as e:
        raise SourceError(f"realsense: bad intrinsics on the depth stream ({e})") from None


def frame_from_rs(frame: Any, *, index: int, source: str, size: tuple[int, int] | None = None,
                  dropped_before: int = 0, label: str = "") -> Frame:
    """Our :class:`Frame` from an SDK depth frame (or a frameset holding one); see the module docstring.

    Args:
        frame: a ``pyrealsense2.frame``.
        index: the frame's position in its source.
        source: the source's name, for ``Frame.source`` and the errors.
        size: (width, height) the stream was asked for; a frame of another size is refused.
        dropped_before: frames lost just before this one, for ``extras``.

    Raises:
        SourceError: not a z16 depth frame, of another size than asked, or without intrinsics.
    """
    rs = import_realsense()
    if frame.is_frameset():
        depth = frame.as_frameset().get_depth_frame()
        if not depth:
            raise SourceError(f"{source}: frame set {frame.get_frame_number()} holds no depth frame")
        frame = depth
    number = int(frame.get_frame_number())
    profile = frame.get_profile()
    if not frame.is_depth_frame():
        raise SourceError(f"{source}: frame {number} is a {profile.stream_name()} frame, not depth")
    if profile.format() != rs.format.z16:
        raise SourceError(f"{source}: depth frame {number} is {profile.format().name}, not z16")
    depth = frame.as_depth_frame()
    width, height = int(depth.get_width()), int(depth.get_height())
    if size is not None and (width, height) != tuple(size):
        raise SourceError(f"{source}: depth frame {number} is {width}x{height}, but the stream was asked "
                          f"for {size[0]}x{size[1]}")
    intrinsics = intrinsics_of(profile, width, height)
    counts = np.asanyarray(depth.get_data())
    if counts.dtype != np.uint16 or counts.shape != (height, width):
        raise SourceError(f"{source}: depth frame {number} holds {counts.dtype} {counts.shape}, expected "
                          f"uint16 {(height, width)}")
    units_m = float(depth.get_units())
    mm = to_mm(counts, unit_mm(units_m))
    # The SDK owns the frame's memory (and reuses it): keep a copy of our own.
    mm = mm.copy() if mm is counts else mm
    k = profile.as_video_stream_profile().get_intrinsics()
    return Frame(
        depth_mm=mm, intrinsics=intrinsics, capture_ns=round(float(frame.get_timestamp()) * 1e6), source=source,
        index=index, label=label or f"{source} frame {number}",
        extras={"frame_number": number, "timestamp_domain": frame.get_frame_timestamp_domain().name,
                "depth_units_m": units_m, "distortion": k.model.name, "dropped_before": int(dropped_before)},
    )


# -- sessions: a started pipeline, a frame queue or a syncer -------------------------------------

def make_filters(names: tuple[str, ...]) -> list[Any]:
    """The SDK filter objects for ``names`` (of :data:`FILTERS`), in :data:`FILTERS` order."""
    if not names:
        return []
    rs = import_realsense()
    makers = {"spatial": rs.spatial_filter, "temporal": rs.temporal_filter, "holes": rs.hole_filling_filter}
    return [makers[name]() for name in FILTERS if name in names]


class RealSenseSession:
    """An open camera: where its frames come from and what stops it.

    Args:
        frames: anything with the SDK's ``try_wait_for_frames(timeout_ms)`` (a started
            ``pipeline``, a ``syncer``) or ``try_wait_for_frame(timeout_ms)`` (a ``frame_queue``):
            a real camera's pipeline, or in tests a ``software_device`` sensor's queue.
        device_info: what to say about the device (JSON-serialisable).
        filters: SDK processing blocks applied to every depth frame, in order.
        stop: called once by :meth:`close` (e.g. ``pipeline.stop``).

    ``get`` returns the next depth frame (filtered), or raises :class:`DeviceGone` when none comes
    within the timeout, the SDK reports an error, or the session was closed. It counts frames
    lost in between from the gaps in frame numbers (``dropped_before``, ``dropped``).
    """

    def __init__(self, frames: Any, *, device_info: dict, filters: list[Any] | None = None,
                 stop: Callable[[], None] | None = None) -> None:
        self._wait = getattr(frames, "try_wait_for_frames", None) or frames.try_wait_for_frame
        self.device_info = dict(device_info)
        self.filters = list(filters or [])
        self._stop = stop
        self._closed = threading.Event()
        self._last_number: int | None = None
        self.dropped_before = 0
        self.dropped = 0

    def get(self, timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._closed.is_set():
                raise DeviceGone("closed")
            left = deadline - time.monotonic()
            if left <= 0:
                raise DeviceGone(f"no frame for {timeout_s:g} s")
            try:
                ok, frame = self._wait(max(1, int(min(left, POLL_S) * 1000)))
            except RuntimeError as e:
                raise DeviceGone(f"the SDK stopped delivering ({str(e).splitlines()[0] if str(e) else 'error'})") \
                    from None
            if ok:
                break
        number = int(frame.get_frame_number())
        last, self._last_number = self._last_number, number
        # A gap in the numbers is frames lost on the way (USB, a full queue); a smaller number, a restart.
        self.dropped_before = number - last - 1 if last is not None and number > last + 1 else 0
        self.dropped += self.dropped_before
        for f in self.filters:
            frame = f.process(frame)
        return frame

    def close(self) -> None:
        """Stop the device (idempotent); a ``get`` in another thread ends within ``POLL_S``."""
        if self._closed.is_set():
            return
        self._closed.set()
        if self._stop is not None:
            try:
                self._stop()
            except RuntimeError:   # stopping a pipeline whose device is already gone
                pass


# -- devices -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class RealSenseConfig:
    """What the camera streams, and how the host treats it."""

    width: int = 640                     # depth image, px
    height: int = 480
    fps: int = 30
    filters: tuple[str, ...] = ()        # of FILTERS
    preset: str | None = None            # the depth sensor's visual preset, by SDK name; None: as it is
    frame_timeout_s: float = 2.0         # no frame for this long: the camera counts as lost
    first_frame_timeout_s: float = 5.0   # the same for a session's first frame (auto-exposure settles)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.filters) - set(FILTERS))
        if unknown:
            raise ValueError(f"unknown filter(s) {', '.join(unknown)}; known: {', '.join(FILTERS)}")


DEFAULT_CONFIG = RealSenseConfig()

DeviceFinder = Callable[[], list[DeviceDescription]]
SessionOpener = Callable[[str | None, RealSenseConfig, Path | None], RealSenseSession]


def _info(rs: Any, dev: Any, key: str) -> str:
    info = getattr(rs.camera_info, key)
    return str(dev.get_info(info)) if dev.supports(info) else ""


def find_devices() -> list[DeviceDescription]:
    """The RealSense cameras the SDK can see now (milliseconds; opens none of them)."""
    rs = import_realsense()
    out = []
    for dev in rs.context().query_devices():
        out.append(DeviceDescription(device_id=_info(rs, dev, "serial_number"), name=_info(rs, dev, "name"),
                                     protocol=_info(rs, dev, "usb_type_descriptor"),
                                     platform=_info(rs, dev, "product_line")))
    return out


def preset_value(sensor: Any, name: str) -> float:
    """The value of the visual preset ``name`` (``hand``, ``high_accuracy``, ...) on ``sensor``.

    Raises ``SourceError`` when the sensor has no presets or none by that name (naming those it has).
    """
    rs = import_realsense()
    option = rs.option.visual_preset
    if not sensor.supports(option):
        raise SourceError(f"realsense: this depth sensor has no visual presets (asked for {name!r})")
    r = sensor.get_option_range(option)
    known = {}
    for value in np.arange(r.min, r.max + 0.5, max(r.step, 1.0)):
        description = sensor.get_option_value_description(option, float(value))
        if description:
            known[description.strip().lower().replace(" ", "_")] = float(value)
    key = name.strip().lower().replace(" ", "_")
    if key not in known:
        raise SourceError(f"realsense: no visual preset {name!r} on this camera; it has "
                          f"{', '.join(known) or 'none'}")
    return known[key]


def depth_sensor_of(dev: Any) -> Any:
    """The sensor of ``dev`` that has the ``depth_units`` option: the depth sensor.

    Found by its option rather than ``first_depth_sensor()``, which a recording device
    (``enable_record_to_file``) around a ``software_device`` does not answer. Raises ``SourceError``
    when no sensor has the option.
    """
    rs = import_realsense()
    for sensor in dev.query_sensors():
        if sensor.supports(rs.option.depth_units):
            return sensor
    raise SourceError("realsense: the device has no depth sensor (no sensor with the depth_units option)")


def open_device(serial: str | None, config: RealSenseConfig, record_to: Path | None = None, *,
                device: Any = None) -> RealSenseSession:
    """Start the z16 depth stream of a RealSense camera (needs hardware).

    Args:
        serial: the camera's serial number; None for the first one found.
        config: what to stream.
        record_to: the SDK also records the session to this file (``enable_record_to_file``; its
            extension must be :func:`sdk_recording_suffix`'s); complete once the session is closed.
        device: an SDK device to stream from instead of finding one (``pipeline.set_device``): the
            seam where tests hand in a ``software_device``.

    Raises:
        SourceError: the SDK cannot start that stream (a mode the camera lacks, a busy device, a file it
            cannot record to) or set the preset.
    """
    rs = import_realsense()
    name = f"realsense{':' + serial if serial else ''}"
    pipeline = rs.pipeline()
    cfg = rs.config()
    if device is not None:
        pipeline.set_device(device)
    elif serial:
        cfg.enable_device(serial)
    cfg.enable_stream(rs.stream.depth, config.width, config.height, rs.format.z16, config.fps)
    if record_to is not None:
        cfg.enable_record_to_file(str(record_to))
    try:
        profile = pipeline.start(cfg)
    except RuntimeError as e:
        recording = f", recording to {record_to}" if record_to is not None else ""
        raise SourceError(f"{name}: the SDK could not start a {config.width}x{config.height} z16 depth stream at "
                          f"{config.fps} fps{recording} ({str(e).splitlines()[0] if str(e) else type(e).__name__}); "
                          f"rs-enumerate-devices lists the modes") from None
    try:
        dev = profile.get_device()
        sensor = depth_sensor_of(dev)
        if config.preset:
            sensor.set_option(rs.option.visual_preset, preset_value(sensor, config.preset))
        info = {"kind": "realsense", "device_id": _info(rs, dev, "serial_number"), "name": _info(rs, dev, "name"),
                "firmware": _info(rs, dev, "firmware_version"), "product_line": _info(rs, dev, "product_line"),
                "depth_units_m": float(sensor.get_option(rs.option.depth_units)),
                "size": [config.width, config.height], "fps": config.fps, "filters": list(config.filters),
                "preset": config.preset, "pyrealsense2": getattr(rs, "__version__", "")}
    except (RuntimeError, SourceError) as e:
        pipeline.stop()
        if isinstance(e, SourceError):
            raise
        raise SourceError(f"{name}: the SDK could not configure the camera ({e})") from None
    return RealSenseSession(pipeline, device_info=info, filters=make_filters(config.filters), stop=pipeline.stop)


# -- the live source ---------------------------------------------------------------------------

class RealSenseSource(ReconnectingSource):
    """Depth frames from a RealSense camera, reconnecting after an unplug (see the module docstring).

    Args:
        serial: the camera's serial number; None for the first one found.
        config: depth stream, filters, preset, frame timeouts.
        reconnect: backoff between reconnect attempts.
        hand: which hand the frames show (``SOURCE_HANDS``); a camera cannot tell.
        on_status: called with every :class:`DeviceStatus` (from the iterating thread).
        find: lists cameras (default: :func:`find_devices`); a seam for tests.
        open_session: opens one (default: :func:`open_device`); a seam for tests, which hand in a
            :class:`RealSenseSession` around a ``software_device``'s frame queue.
        record_sdk: the SDK also records the first session to this file (``enable_record_to_file``;
            extension :func:`sdk_recording_suffix`), each later one, after a reconnect, to
            ``NAME.1.db3``, ``NAME.2.db3``... (:func:`~hhpe.device.reconnect.session_file`).

    Attributes:
        status, status_history, device_info, reconnects: see ``ReconnectingSource``.
        dropped_frames: frames lost between delivered ones, over every session.
        sdk_recordings: the files the SDK records to (with ``record_sdk``), one per session opened so far.

    Raises (at open):
        RealSenseUnavailableError: pyrealsense2 is missing or cannot load.
        DeviceNotFoundError: no RealSense is connected, or not ``serial``; in milliseconds.
        SourceError: the SDK cannot start the stream.
    """

    name = "realsense"
    kind, kind_long, id_name, connect_hint = "RealSense", "RealSense camera", "serial", "connect one to a USB 3 port"

    def __init__(self, serial: str | None = None, *, config: RealSenseConfig = DEFAULT_CONFIG,
                 reconnect: ReconnectPolicy = DEFAULT_RECONNECT, hand: str = "unknown",
                 on_status: Callable[[DeviceStatus], None] | None = None, find: DeviceFinder | None = None,
                 open_session: SessionOpener | None = None, record_sdk: str | Path | None = None) -> None:
        if hand not in SOURCE_HANDS:
            raise SourceError(f"realsense: hand must be one of {', '.join(SOURCE_HANDS)}, got {hand!r}")
        self.name = f"realsense:{serial}" if serial else "realsense"
        self.config = config
        self.fps = float(config.fps)
        self.hand = hand
        self.dropped_frames = 0
        self.record_sdk = None if record_sdk is None else Path(record_sdk)
        self.sdk_recordings: list[Path] = []
        # Looked up at call time, so a test can replace the module's functions for a whole CLI run.
        self._find = find or (lambda: find_devices())
        self._open = open_session or (lambda *args: open_device(*args))
        super().__init__(serial, reconnect=reconnect, frame_timeout_s=config.frame_timeout_s,
                         first_frame_timeout_s=config.first_frame_timeout_s, on_status=on_status)

    def _start_session(self) -> RealSenseSession:
        if self.record_sdk is None:
            return self._open(self.device_id, self.config, None)
        # A failed open leaves no session: the next attempt records to the same name again.
        path = session_file(self.record_sdk, self._sessions)
        session = self._open(self.device_id, self.config, path)
        self.sdk_recordings.append(path)
        return session

    def _frame(self, session: RealSenseSession, msg: Any, index: int) -> Frame:
        self.dropped_frames += session.dropped_before
        return frame_from_rs(msg, index=index, source=self.name, size=(self.config.width, self.config.height),
                             dropped_before=session.dropped_before)


def _hand_option(spec: SourceSpec) -> str:
    hand = spec.option("hand", "unknown")
    if hand not in SOURCE_HANDS:
        raise SourceError(f"{spec.uri}: hand must be one of {', '.join(SOURCE_HANDS)}, got {hand!r}")
    return hand


def config_from_spec(spec: SourceSpec) -> tuple[RealSenseConfig, ReconnectPolicy, str]:
    """Stream configuration, reconnect policy and hand of a ``realsense[:SERIAL]?...`` URI.

    Raises ``SourceError`` for unknown or malformed options.
    """
    spec.check_options({"width", "height", "fps", "filters", "preset", "hand", "timeout", *RECONNECT_OPTIONS})
    sizes = {}
    for key, default in (("width", 640), ("height", 480), ("fps", 30)):
        sizes[key] = spec.int_option(key, default)
        if sizes[key] < 1:
            raise SourceError(f"{spec.uri}: {key} must be >= 1, got {sizes[key]}")
    raw = spec.option("filters", "")
    filters = tuple(f.strip() for f in raw.split(",") if f.strip())
    unknown = sorted(set(filters) - set(FILTERS))
    if unknown:
        raise SourceError(f"{spec.uri}: unknown filter(s) {', '.join(unknown)}; filters takes a comma list of "
                          f"{', '.join(FILTERS)}")
    config = RealSenseConfig(**sizes, filters=filters, preset=spec.option("preset") or None,
                             frame_timeout_s=float_option(spec, "timeout", 2.0, minimum=0.05))
    return config, policy_from_spec(spec), _hand_option(spec)


@register_source("realsense")
def open_realsense(spec: SourceSpec) -> RealSenseSource:
    """``realsense[:SERIAL][?width=640&height=480&fps=30&filters=&preset=&hand=unknown&timeout=2&attempts=30...]``."""
    config, policy, hand = config_from_spec(spec)
    return RealSenseSource(spec.path, config=config, reconnect=policy, hand=hand)


# -- replay of the SDK's recordings ------------------------------------------------------------

def _reason(e: RuntimeError) -> str:
    """The SDK's reason in one of its errors (after ``Reason:`` when there is one), one line."""
    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    return text.partition("Reason: ")[2] or text


class _HandOff:
    """SDK frames handed from the playback's thread to the reader through a small blocking queue.

    The callback blocks while the queue is full, which holds the (non-real-time) playback back:
    a slow reader loses no frame. ``try_wait_for_frame`` is the SDK's frame-queue call, so a
    :class:`RealSenseSession` reads it.
    """

    def __init__(self, size: int = 4) -> None:
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=size)
        self.closed = threading.Event()

    def put(self, frame: Any) -> None:
        while not self.closed.is_set():
            try:
                self._queue.put(frame, timeout=POLL_S)
                return
            except queue.Full:
                continue

    def try_wait_for_frame(self, timeout_ms: int) -> tuple[bool, Any]:
        try:
            return True, self._queue.get(timeout=timeout_ms / 1000)
        except queue.Empty:
            return False, None

    def empty(self) -> bool:
        return self._queue.empty()


class BagSource(Source):
    """Depth frames of a RealSense recording (``.bag`` or ``.db3``), played by the SDK (module docstring).

    Iterating again plays the file again; frames are numbered from 0 in file order. The file is
    opened as a playback device (``context.load_device``) whose ``set_real_time`` is set before its
    depth sensor starts: set after ``pipeline.start``, as with ``config.enable_device_from_file``,
    it comes too late (measured: a second playback of the same file then delivered only its last frame).

    Raises (at open):
        RealSenseUnavailableError: pyrealsense2 is missing or cannot load.
        DatasetNotFoundError: the file does not exist.
        DatasetFormatError: the SDK cannot play it (not a recording, truncated, corrupt), or it has
            no z16 depth stream; the error names the file.
    Raises (while iterating):
        SourceError: a frame that is not z16 depth, or a playback that stalls.
    """

    name = "replay:bag"

    def __init__(self, path: str | Path, *, paced: bool = False, hand: str = "unknown") -> None:
        self.path = require_file(Path(path), "RealSense recording (.bag or .db3)")
        if hand not in SOURCE_HANDS:
            raise SourceError(f"{self.name}: hand must be one of {', '.join(SOURCE_HANDS)}, got {hand!r}")
        self.paced = paced
        self.hand = hand
        self.dropped_frames = 0
        self._lock = threading.Lock()
        self._playing: tuple[Any, _HandOff] | None = None
        self._closed = False
        rs = import_realsense()
        dev, _, profile = self._load()   # now, so that a bad file fails at open
        self.fps: float | None = float(profile.fps()) or None
        self.device = {"name": _info(rs, dev, "name"), "device_id": _info(rs, dev, "serial_number"),
                       "duration_s": dev.as_playback().get_duration().total_seconds()}

    def _load(self) -> tuple[Any, Any, Any]:
        """(playback device, its depth sensor, the z16 depth profile) of the file."""
        rs = import_realsense()
        try:
            dev = rs.context().load_device(str(self.path))
        except RuntimeError as e:
            raise DatasetFormatError(self.path, f"the RealSense SDK cannot play it ({_reason(e)})") from None
        streams = []
        for sensor in dev.query_sensors():
            for p in sensor.get_stream_profiles():
                streams.append(p.stream_name())
                if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16:
                    return dev, sensor, p
        raise DatasetFormatError(self.path, f"holds no z16 depth stream (it has {', '.join(streams) or 'none'})")

    def __iter__(self) -> Iterator[Frame]:
        rs = import_realsense()
        dev, sensor, profile = self._load()
        playback = dev.as_playback()
        playback.set_real_time(self.paced)
        handoff = _HandOff()
        with self._lock:
            if self._closed:
                return
            self._playing = (sensor, handoff)
        sensor.open(profile)
        sensor.start(handoff.put)
        session = RealSenseSession(handoff, device_info=self.device)
        index = 0
        waited_s = 0.0
        try:
            while True:
                try:
                    frame = session.get(POLL_S)
                except DeviceGone:
                    # The playback stops after handing over its last frame (the hand-off holds it back).
                    if self._closed or (playback.current_status() == rs.playback_status.stopped and handoff.empty()):
                        return
                    waited_s += POLL_S
                    if waited_s >= REPLAY_STALL_S:
                        raise SourceError(f"{self.path}: the playback delivered nothing for {REPLAY_STALL_S:g} s "
                                          f"and did not end") from None
                    continue
                waited_s = 0.0
                self.dropped_frames += session.dropped_before
                yield frame_from_rs(frame, index=index, source=self.name, dropped_before=session.dropped_before,
                                    label=f"{self.path} frame {frame.get_frame_number()}")
                del frame   # the SDK's frame pool is small: hold no frame longer than needed
                index += 1
        finally:
            with self._lock:
                self._playing = None
            _stop_playback(sensor, handoff)

    def close(self) -> None:
        """Stop a playback in progress (an iteration in another thread ends). Idempotent."""
        with self._lock:
            self._closed = True
            playing, self._playing = self._playing, None
        if playing is not None:
            _stop_playback(*playing)


def _stop_playback(sensor: Any, handoff: _HandOff) -> None:
    """Stop a playback's sensor (idempotent): release the callback first, which may wait on the hand-off."""
    handoff.closed.set()
    try:
        sensor.stop()
        sensor.close()
    except RuntimeError:   # already stopped
        pass


@register_source("replay:bag")
def open_bag(spec: SourceSpec) -> BagSource:
    """``replay:bag:FILE[?paced=0&hand=unknown]``: a RealSense ``.bag`` / ``.db3`` recording."""
    spec.check_options({"paced", "hand"})
    if not spec.path:
        raise SourceError(f"{spec.uri}: give the file as replay:bag:FILE")
    paced = spec.option("paced", "0")
    if paced not in ("0", "1", "true", "false"):
        raise SourceError(f"{spec.uri}: paced must be 0 or 1, got {paced!r}")
    return BagSource(spec.path, paced=paced in ("1", "true"), hand=_hand_option(spec))
