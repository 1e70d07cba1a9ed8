"""ZeroMQ wire format v1: what ``hhpe-stream`` publishes, as bytes a client in any language can parse.

A joints message is a ZeroMQ multipart message of three frames (four with raw joints)::

    frame 0  topic      b"hhpe.joints"                                  (exactly these 11 bytes)
    frame 1  header     UTF-8 JSON object, at most MAX_HEADER_BYTES bytes (keys below)
    frame 2  joints     21 x 3 little-endian IEEE float32, row-major: 252 bytes
                        row k = joint JOINT_NAMES[k], columns x, y, z
    frame 3  raw joints (only when the header says "raw_joints": true) the same layout, the
                        unsmoothed estimate; frame 2 then holds the smoothed joints

Joints are millimetres in the camera frame of the depth image (x right, y down, z forward).
Joints without an estimate (``"status": "no_hand"``: no hand found; ``"no_pose"``: a hand was found
but the estimator found no valid pose for it) are NaN.

Header keys (all required unless marked optional; clients must ignore keys they do not know):

    "v"            1                                   the format version (an integer)
    "seq"          int >= 0    per-publisher message counter, +1 per published message; a gap
                               means the transport dropped messages (a slow subscriber at its HWM)
    "frame_index"  int >= 0    the frame's index in its source
    "capture_ns"   int         the frame's capture time, ns, in the source's clock
    "publish_ns"   int         Unix time (CLOCK_REALTIME) of publishing, ns
    "status"       "ok" | "degraded" | "no_hand" | "no_pose"   (no_hand and no_pose: NaN joints)
    "source"       str         the source URI
    "variant"      str         the estimator variant
    "latency_ms"   {str: number >= 0}   per-stage latency in ms, always with "total"
    "dtype"        "<f4"
    "shape"        [21, 3]
    "joint_names"  the 21 names of hhpe.models.hand.JOINT_NAMES in order (fixed in v1)
    "units"        "mm"
    "error_mm"     number >= 0 or null (optional) mean joint error against the source's ground truth
    "degraded"     [str, ...] (optional) what the latency budget degraded for this frame
    "raw_joints"   bool (optional, default false) a 4th frame holds the unsmoothed joints
    "pso_energy"   number or {str: number} (optional) PSO energy, per layer when an object
    "hand"         "right" | "left" (optional) the hand the stream expects (--hand, else the source's, else right)
    "reason"       str (optional) why there is no pose, with "no_pose"

A status message (device reconnects, end of stream) is two frames: topic ``b"hhpe.status"``
and a UTF-8 JSON object with at least ``"v": 1``, ``"publish_ns"`` (int), ``"state"`` (str)
and ``"message"`` (str). Subscribing to the prefix ``b"hhpe."`` receives both kinds.

:func:`decode` rejects anything else with one exception type, :class:`WireFormatError`, and
checks every size before it allocates.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hhpe.models.hand import JOINT_NAMES, N_JOINTS
from hhpe.replay.errors import HhpeError

WIRE_VERSION = 1
TOPIC_JOINTS = b"hhpe.joints"
TOPIC_STATUS = b"hhpe.status"
TOPIC_PREFIX = b"hhpe."
DTYPE = "<f4"
SHAPE = (N_JOINTS, 3)
JOINTS_NBYTES = N_JOINTS * 3 * 4
#: Largest header (or status) JSON accepted, bytes: a real header is well under 2 KiB.
MAX_HEADER_BYTES = 65536
STATUSES = ("ok", "degraded", "no_hand", "no_pose")
UNITS = "mm"

#: Keys that :func:`encode` fills in itself; a caller may not pass them.
_FIXED_KEYS = frozenset({"v", "dtype", "shape", "joint_names", "units", "raw_joints"})
_REQUIRED_INT = ("seq", "frame_index", "capture_ns", "publish_ns")
_REQUIRED_STR = ("source", "variant")


class WireFormatError(HhpeError):
    """A message (or header fields to encode) that does not follow wire format v1."""


@dataclass(frozen=True)
class Message:
    """A decoded joints message.

    Attributes:
        header: the JSON header as a dict (every key, including ones this version ignores).
        joints: (21, 3) float32, mm, camera frame (x right, y down, z forward), our joint order;
            a read-only copy that outlives the ZeroMQ frames. NaN where there is no estimate.
        raw_joints: the unsmoothed joints, same layout, when the publisher smooths; else None.
    """

    header: dict
    joints: np.ndarray
    raw_joints: np.ndarray | None = None

    @property
    def seq(self) -> int:
        return self.header["seq"]

    @property
    def frame_index(self) -> int:
        return self.header["frame_index"]

    @property
    def capture_ns(self) -> int:
        return self.header["capture_ns"]

    @property
    def publish_ns(self) -> int:
        return self.header["publish_ns"]

    @property
    def status(self) -> str:
        return self.header["status"]

    @property
    def latency_ms(self) -> dict[str, float]:
        return self.header["latency_ms"]

    @property
    def error_mm(self) -> float | None:
        return self.header.get("error_mm")


@dataclass(frozen=True)
class StatusMessage:
    """A decoded status message: ``state`` (e.g. ``"reconnecting"``), a human ``message``, the header."""

    header: dict

    @property
    def state(self) -> str:
        return self.header["state"]

    @property
    def message(self) -> str:
        return self.header["message"]


# -- validation (shared by the encoder and the decoder) ---------------------------------------

def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_header(h: Any) -> None:
    """Raise WireFormatError unless ``h`` is a valid v1 joints header."""
    if not isinstance(h, dict):
        raise WireFormatError(f"header must be a JSON object, got {type(h).__name__}")
    if h.get("v") != WIRE_VERSION or not _is_int(h.get("v")):
        raise WireFormatError(f"unsupported wire version {h.get('v')!r}; this hhpe reads {WIRE_VERSION}")
    for key in _REQUIRED_INT:
        if not _is_int(h.get(key)):
            raise WireFormatError(f"header {key!r} must be an integer, got {h.get(key)!r}")
    for key in ("seq", "frame_index"):
        if h[key] < 0:
            raise WireFormatError(f"header {key!r} must be >= 0, got {h[key]}")
    for key in _REQUIRED_STR:
        if not isinstance(h.get(key), str):
            raise WireFormatError(f"header {key!r} must be a string, got {h.get(key)!r}")
    if h.get("status") not in STATUSES:
        raise WireFormatError(f"header 'status' must be one of {', '.join(STATUSES)}, got {h.get('status')!r}")
    lat = h.get("latency_ms")
    if not isinstance(lat, dict) or "total" not in lat:
        raise WireFormatError("header 'latency_ms' must be an object with a 'total' entry")
    for stage, ms in lat.items():
        if not (_is_number(ms) and ms >= 0):
            raise WireFormatError(f"header latency_ms[{stage!r}] must be a number >= 0, got {ms!r}")
    if h.get("dtype") != DTYPE:
        raise WireFormatError(f"header 'dtype' must be {DTYPE!r}, got {h.get('dtype')!r}")
    shape = h.get("shape")
    if not (isinstance(shape, list) and all(_is_int(d) for d in shape) and shape == list(SHAPE)):
        raise WireFormatError(f"header 'shape' must be {list(SHAPE)}, got {shape!r}")
    if h.get("joint_names") != list(JOINT_NAMES):
        raise WireFormatError("header 'joint_names' must be the 21 names of hhpe.models.hand.JOINT_NAMES")
    if h.get("units") != UNITS:
        raise WireFormatError(f"header 'units' must be {UNITS!r}, got {h.get('units')!r}")
    err = h.get("error_mm")
    if err is not None and not (_is_number(err) and err >= 0):
        raise WireFormatError(f"header 'error_mm' must be a number >= 0 or null, got {err!r}")
    degraded = h.get("degraded")
    if degraded is not None and not (isinstance(degraded, list) and all(isinstance(d, str) for d in degraded)):
        raise WireFormatError(f"header 'degraded' must be a list of strings, got {degraded!r}")
    if not isinstance(h.get("raw_joints", False), bool):
        raise WireFormatError(f"header 'raw_joints' must be true or false, got {h.get('raw_joints')!r}")
    energy = h.get("pso_energy")
    if energy is not None and not (_is_number(energy) or (
            isinstance(energy, dict) and all(_is_number(e) for e in energy.values()))):
        raise WireFormatError(f"header 'pso_energy' must be a number or an object of numbers, got {energy!r}")


def _check_status(h: Any) -> None:
    if not isinstance(h, dict):
        raise WireFormatError(f"status must be a JSON object, got {type(h).__name__}")
    if h.get("v") != WIRE_VERSION or not _is_int(h.get("v")):
        raise WireFormatError(f"unsupported wire version {h.get('v')!r}; this hhpe reads {WIRE_VERSION}")
    if not _is_int(h.get("publish_ns")):
        raise WireFormatError(f"status 'publish_ns' must be an integer, got {h.get('publish_ns')!r}")
    for key in ("state", "message"):
        if not isinstance(h.get(key), str):
            raise WireFormatError(f"status {key!r} must be a string, got {h.get(key)!r}")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _parse_json(frame: Any, what: str) -> Any:
    buf = _bytes_view(frame, what)
    if buf.nbytes > MAX_HEADER_BYTES:
        raise WireFormatError(f"{what} is {buf.nbytes} bytes, more than {MAX_HEADER_BYTES}")
    try:
        return json.loads(bytes(buf).decode("utf-8"), parse_constant=_reject_constant)
    except (ValueError, RecursionError) as e:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise WireFormatError(f"{what} is not UTF-8 JSON ({type(e).__name__}: {str(e)[:200]})") from None


def _bytes_view(frame: Any, what: str) -> memoryview:
    """A flat byte view of a frame (bytes, bytearray, memoryview or zmq.Frame), without copying."""
    buf = getattr(frame, "buffer", frame)  # zmq.Frame exposes its bytes as .buffer
    try:
        view = memoryview(buf)
    except TypeError:
        raise WireFormatError(f"{what} is a {type(frame).__name__}, not bytes") from None
    if not view.contiguous:
        raise WireFormatError(f"{what} is not a contiguous buffer")
    return view.cast("B") if view.format != "B" or view.ndim != 1 else view


def _as_frames(frames: Any, most: int) -> list:
    """``frames`` as a list, refusing non-sequences and more than ``most`` frames before copying."""
    if isinstance(frames, str | bytes | bytearray | memoryview | Mapping) or not isinstance(frames, Sequence):
        raise WireFormatError(f"a message is a list of frames, got {type(frames).__name__}")
    if len(frames) > most:
        raise WireFormatError(f"a message has at most {most} frames, got {len(frames)}")
    return list(frames)


def _joints_from(frame: Any, what: str) -> np.ndarray:
    buf = _bytes_view(frame, what)
    if buf.nbytes != JOINTS_NBYTES:
        raise WireFormatError(f"{what} is {buf.nbytes} bytes; {SHAPE[0]}x{SHAPE[1]} {DTYPE} is {JOINTS_NBYTES}")
    joints = np.frombuffer(buf, dtype=DTYPE).reshape(SHAPE).astype(np.float32)  # a native-endian copy
    joints.flags.writeable = False
    return joints


# -- public API --------------------------------------------------------------------------------

def encode(header_fields: Mapping[str, Any], joints: np.ndarray, *,
           raw_joints: np.ndarray | None = None) -> list[bytes]:
    """Frames of one joints message.

    Args:
        header_fields: ``seq``, ``frame_index``, ``capture_ns``, ``status``, ``source``,
            ``variant``, ``latency_ms`` (with ``total``), optionally ``publish_ns`` (default: now,
            Unix ns), ``error_mm``, ``degraded``, ``pso_energy`` and any extra JSON keys.
            ``v``, ``dtype``, ``shape``, ``joint_names``, ``units`` and ``raw_joints`` are filled in.
        joints: (21, 3) joints, mm, camera frame, our joint order (converted to float32).
        raw_joints: the unsmoothed joints when ``joints`` are smoothed; sent as a 4th frame.

    Raises:
        WireFormatError: a fixed key given, a missing or ill-typed field, a non-finite number in
            the header, or joints of the wrong shape.
    """
    fixed = _FIXED_KEYS.intersection(header_fields)
    if fixed:
        raise WireFormatError(f"header fields {sorted(fixed)} are set by the encoder, not the caller")
    header = {"v": WIRE_VERSION, **header_fields, "dtype": DTYPE, "shape": list(SHAPE),
              "joint_names": list(JOINT_NAMES), "units": UNITS}
    header.setdefault("publish_ns", time.time_ns())
    if raw_joints is not None:
        header["raw_joints"] = True
    _check_header(header)
    try:
        text = json.dumps(header, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    except (TypeError, ValueError) as e:
        raise WireFormatError(f"header is not JSON-serialisable ({e})") from None
    frames = [TOPIC_JOINTS, text.encode("utf-8"), _joints_bytes(joints, "joints")]
    if len(frames[1]) > MAX_HEADER_BYTES:
        raise WireFormatError(f"header is {len(frames[1])} bytes, more than {MAX_HEADER_BYTES}")
    if raw_joints is not None:
        frames.append(_joints_bytes(raw_joints, "raw_joints"))
    return frames


def _joints_bytes(joints: np.ndarray, what: str) -> bytes:
    j = np.asarray(joints)
    if j.shape != SHAPE:
        raise WireFormatError(f"{what} must be {SHAPE}, got {j.shape}")
    return np.ascontiguousarray(j, dtype=DTYPE).tobytes()


def decode(frames: Sequence[Any]) -> Message:
    """Parse the frames of one joints message (bytes or ``zmq.Frame``); see the module docstring.

    Raises:
        WireFormatError: wrong frame count or topic, a header that is too large, not UTF-8 JSON
            or not v1, or joint bytes that do not match the header. Nothing else.
    """
    frames = _as_frames(frames, 4)
    n = len(frames)
    if n not in (3, 4):
        raise WireFormatError(f"a joints message has 3 or 4 frames, got {n}")
    topic = _bytes_view(frames[0], "topic")
    if topic != TOPIC_JOINTS:
        raise WireFormatError(f"topic is {bytes(topic[:64])!r}, expected {TOPIC_JOINTS!r}")
    header = _parse_json(frames[1], "header")
    _check_header(header)
    has_raw = header.get("raw_joints", False)
    if n != (4 if has_raw else 3):
        raise WireFormatError(f"header says raw_joints={str(has_raw).lower()} but the message has {n} frames")
    joints = _joints_from(frames[2], "joints frame")
    raw = _joints_from(frames[3], "raw joints frame") if has_raw else None
    return Message(header=header, joints=joints, raw_joints=raw)


def encode_status(*, state: str, message: str, **fields: Any) -> list[bytes]:
    """Frames of a status message (``state`` such as ``"reconnecting"``, a one-line ``message``).

    Raises ``WireFormatError`` for fields that are not JSON.
    """
    header = {"v": WIRE_VERSION, "publish_ns": time.time_ns(), **fields, "state": state, "message": message}
    _check_status(header)
    try:
        text = json.dumps(header, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    except (TypeError, ValueError) as e:
        raise WireFormatError(f"status is not JSON-serialisable ({e})") from None
    return [TOPIC_STATUS, text.encode("utf-8")]


def decode_status(frames: Sequence[Any]) -> StatusMessage:
    """Parse a status message. Raises :class:`WireFormatError` for anything malformed."""
    frames = _as_frames(frames, 2)
    n = len(frames)
    if n != 2:
        raise WireFormatError(f"a status message has 2 frames, got {n}")
    if _bytes_view(frames[0], "topic") != TOPIC_STATUS:
        raise WireFormatError(f"topic is not {TOPIC_STATUS!r}")
    header = _parse_json(frames[1], "status")
    _check_status(header)
    return StatusMessage(header=header)


def decode_any(frames: Sequence[Any]) -> Message | StatusMessage:
    """A joints or a status message, by topic. Raises :class:`WireFormatError`."""
    frames = _as_frames(frames, 4)
    if frames and _bytes_view(frames[0], "topic") == TOPIC_STATUS:
        return decode_status(frames)
    return decode(frames)
