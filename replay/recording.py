"""hhpe's own recording format: a directory of 16-bit PNGs plus JSON, and the ``replay:PATH`` source.

Layout (version 2)::

    DIR/meta.json       {"format": "hhpe-recording", "version": 2,
                         "intrinsics": {"fx", "fy", "cx", "cy", "width", "height"},
                         "fps": float or null, "device": {free-form},
                         "hand": "right" | "left" | "unknown",
                         "joint_order": [the 21 names of hhpe.models.hand.JOINT_NAMES],
                         "created": ISO 8601 time, UTC}          (indented, human-readable)
    DIR/frames.jsonl    one JSON object per frame, appended as frames are written:
                         {"index": i, "file": "depth/000000.png", "capture_ns": int,
                          "joints_mm": null or 21 entries}
    DIR/depth/NNNNNN.png  16-bit single-channel PNG, depth in mm, 0 = no measurement

``joints_mm`` entries are ``[x, y, z]`` in mm, camera frame (x right, y down, z forward), in
``joint_order``; a joint without a value (NaN in ``Frame.joints_mm``) is ``null``, and a single
NaN coordinate is a ``null`` inside its triple, so NaN round-trips and the file stays strict
JSON. Values are written from float32 with Python's shortest repr, so they read back exactly.
Every frame's PNG is written before its line, and each line is flushed as it is written: a
recording cut short reads back up to its last complete frame.

``hand`` is the hand the frames show, as recorded (``hhpe-record --hand``); the stream's
``--hand`` defaults to it. Version 1 (the same without ``hand``) still reads, as ``unknown``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Collection
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import JOINT_NAMES, N_JOINTS
from hhpe.replay.errors import DatasetFormatError, HhpeError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.native import check_index, read_label_lines, read_png, require_dir, require_file
from hhpe.replay.sources import SOURCE_HANDS, IndexedSource, Source, SourceSpec, register_source

RECORDING_FORMAT = "hhpe-recording"
RECORDING_VERSION = 2
#: The versions this hhpe reads (1: no ``hand``).
READABLE_VERSIONS = (1, 2)
META_FILE = "meta.json"
FRAMES_FILE = "frames.jsonl"
DEPTH_DIR = "depth"
_FRAME_KEYS = {"index", "file", "capture_ns", "joints_mm"}


class RecordingExistsError(HhpeError, FileExistsError):
    """The recording directory exists and is not empty (or is a file)."""


def depth_file(index: int) -> str:
    """Path of frame ``index``'s PNG relative to the recording directory."""
    return f"{DEPTH_DIR}/{index:06d}.png"


def joints_to_json(joints_mm: np.ndarray | None) -> list | None:
    """(21, 3) joints → JSON value: rows of 3 numbers, ``null`` for NaN (a row all NaN → ``null``).

    Raises ``ValueError`` for a wrong shape or an infinite value.
    """
    if joints_mm is None:
        return None
    j = np.asarray(joints_mm, dtype=np.float32)
    if j.shape != (N_JOINTS, 3):
        raise ValueError(f"joints_mm must be (21, 3), got {j.shape}")
    if np.isinf(j).any():
        raise ValueError("joints_mm has infinite values")
    return [None if np.isnan(row).all() else [None if math.isnan(v) else v for v in row.tolist()]
            for row in j]


def joints_from_json(value: Any) -> np.ndarray | None:
    """Inverse of :func:`joints_to_json`: (21, 3) float32 with NaN for ``null``; ``ValueError`` if bad."""
    if value is None:
        return None
    if not isinstance(value, list) or len(value) != N_JOINTS:
        raise ValueError(f"joints_mm must be null or a list of {N_JOINTS} joints")
    out = np.full((N_JOINTS, 3), np.nan, dtype=np.float32)
    for k, row in enumerate(value):
        if row is None:
            continue
        if not isinstance(row, list) or len(row) != 3 or not all(
                v is None or (isinstance(v, int | float) and not isinstance(v, bool)) for v in row):
            raise ValueError(f"joints_mm[{k}] must be null or [x, y, z] numbers (or null), got {row!r}")
        out[k] = [np.nan if v is None else v for v in row]
    return out


def _meta_text(meta: dict) -> str:
    return json.dumps(meta, indent=2, allow_nan=False) + "\n"


class RecordingWriter:
    """Writes frames to a new recording directory (see the module docstring).

    Args:
        directory: where to write; created, or an existing empty directory.
        intrinsics: the intrinsics every frame must have.
        fps: nominal frame rate, or None when unknown.
        device: free-form JSON-serialisable description of the camera.
        hand: the hand the frames show, ``right``, ``left`` or ``unknown``.
        beside: names of files that another recorder writes into the directory next to ours (the
            RealSense SDK's own recording, ``hhpe-record --keep-sdk-recording``); they may exist already.

    Raises:
        RecordingExistsError: ``directory`` is a file, or a directory holding anything but ``beside``.
        ValueError: ``fps`` or ``hand`` is not valid.
        TypeError: ``device`` is not JSON-serialisable.
        OSError: a file cannot be written.
    """

    def __init__(self, directory: str | Path, *, intrinsics: Intrinsics, fps: float | None = None,
                 device: dict | None = None, hand: str = "unknown", beside: Collection[str] = ()) -> None:
        self.directory = Path(directory)
        if hand not in SOURCE_HANDS:
            raise ValueError(f"hand must be one of {', '.join(SOURCE_HANDS)}, got {hand!r}")
        if self.directory.exists() and (not self.directory.is_dir()
                                        or any(e.name not in beside for e in self.directory.iterdir())):
            raise RecordingExistsError(f"{self.directory}: exists and is not an empty directory; "
                                       f"refusing to overwrite a recording")
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive or None, got {fps}")
        self.intrinsics = intrinsics
        self._meta = {
            "format": RECORDING_FORMAT,
            "version": RECORDING_VERSION,
            "intrinsics": intrinsics.to_dict(),
            "fps": None if fps is None else float(fps),
            "device": dict(device or {}),
            "hand": hand,
            "joint_order": list(JOINT_NAMES),
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        meta_text = _meta_text(self._meta)   # a device that is not JSON fails before anything is written
        (self.directory / DEPTH_DIR).mkdir(parents=True, exist_ok=True)
        self._replace_meta(meta_text)
        self._frames = (self.directory / FRAMES_FILE).open("w", encoding="utf-8")
        self.count = 0

    def _replace_meta(self, text: str) -> None:
        # A new file renamed over the old one: a reader never sees half of it.
        tmp = self.directory / f".{META_FILE}.tmp"
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, self.directory / META_FILE)

    def update_device(self, **items: Any) -> None:
        """Add or change entries of meta.json's ``device`` while recording (meta.json is rewritten).

        Raises ``TypeError`` for a value that is not JSON-serialisable (meta.json is then left as it
        was), ``OSError`` if it cannot be written.
        """
        meta = {**self._meta, "device": {**self._meta["device"], **items}}
        self._replace_meta(_meta_text(meta))
        self._meta = meta

    def write(self, frame: Frame) -> None:
        """Append ``frame`` (its PNG, then its line). Raises ``ValueError`` for other intrinsics,
        infinite joints or a closed writer, ``OSError`` if the PNG cannot be written."""
        if self._frames.closed:
            raise ValueError(f"{self.directory}: recording is closed")
        if frame.intrinsics != self.intrinsics:
            raise ValueError(f"{self.directory}: frame {frame.index} has intrinsics {frame.intrinsics}, "
                             f"the recording {self.intrinsics}")
        joints = joints_to_json(frame.joints_mm)
        rel = depth_file(self.count)
        path = self.directory / rel
        # OpenCV's default PNG settings: measured faster than an explicit zlib level 1 (7 vs 9 ms
        # for a 640x480 frame) at a similar size.
        if not cv2.imwrite(str(path), frame.depth_mm):
            raise OSError(f"{path}: OpenCV could not write the PNG")
        record = {"index": self.count, "file": rel, "capture_ns": int(frame.capture_ns), "joints_mm": joints}
        self._frames.write(json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n")
        self._frames.flush()
        self.count += 1

    def close(self) -> None:
        """Close frames.jsonl. Idempotent."""
        self._frames.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON (hhpe writes null)")


def _load_json(text: str) -> Any:
    return json.loads(text, parse_constant=_reject_constant)


def _read_meta(path: Path) -> tuple[Intrinsics, float | None, dict, str]:
    require_file(path, "recording meta.json")
    try:
        meta = _load_json(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetFormatError(path, f"not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != RECORDING_FORMAT:
        raise DatasetFormatError(path, f"not an {RECORDING_FORMAT} meta file (format is "
                                       f"{meta.get('format') if isinstance(meta, dict) else meta!r})")
    version = meta.get("version")
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise DatasetFormatError(path, f"version {version!r}; this hhpe reads "
                                       f"{', '.join(map(str, READABLE_VERSIONS))}")
    try:
        intrinsics = Intrinsics.from_dict(meta["intrinsics"])
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetFormatError(path, f"bad intrinsics ({type(e).__name__}: {e})") from None
    fps = meta.get("fps")
    if fps is not None and not (isinstance(fps, int | float) and not isinstance(fps, bool) and fps > 0):
        raise DatasetFormatError(path, f"fps must be a positive number or null, got {fps!r}")
    if meta.get("joint_order") != list(JOINT_NAMES):
        raise DatasetFormatError(path, "joint_order is not hhpe's 21 joints (hhpe.models.hand.JOINT_NAMES)")
    device = meta.get("device", {})
    if not isinstance(device, dict):
        raise DatasetFormatError(path, f"device must be an object, got {device!r}")
    hand = meta.get("hand", "unknown") if version == 1 else meta.get("hand")
    if hand not in SOURCE_HANDS:
        raise DatasetFormatError(path, f"hand must be one of {', '.join(SOURCE_HANDS)}, got {hand!r}")
    return intrinsics, None if fps is None else float(fps), device, hand


def _parse_frame_line(line: str, k: int) -> tuple[str, int, np.ndarray | None]:
    """(file, capture_ns, joints) of line ``k`` (0-based); ``ValueError`` saying what is wrong."""
    record = _load_json(line)
    if not isinstance(record, dict) or set(record) != _FRAME_KEYS:
        keys = sorted(record) if isinstance(record, dict) else type(record).__name__
        raise ValueError(f"expected the keys {sorted(_FRAME_KEYS)}, got {keys}")
    index, file, capture_ns = record["index"], record["file"], record["capture_ns"]
    if index != k or isinstance(index, bool):
        raise ValueError(f"index is {index!r}, expected {k}")
    if not isinstance(file, str) or Path(file).is_absolute() or ".." in Path(file).parts:
        raise ValueError(f"file must be a path inside the recording, got {file!r}")
    if not isinstance(capture_ns, int) or isinstance(capture_ns, bool):
        raise ValueError(f"capture_ns must be an integer, got {capture_ns!r}")
    return file, capture_ns, joints_from_json(record["joints_mm"])


class RecordingSource(IndexedSource):
    """Frames of an hhpe recording directory.

    ``Frame.joints_mm`` (and ``native_joints_mm``, layout ``"hhpe21"``) are the recorded
    joints, None for frames recorded without them. ``fps``, ``device`` and ``hand`` come from
    meta.json.

    Raises (at open):
        DatasetNotFoundError: missing directory, meta.json or frames.jsonl.
        DatasetFormatError: malformed meta.json or frames.jsonl (the message names the line),
            PNGs in ``depth/`` that do not match the listed frames, or a bad first frame.
    """

    name = "replay"
    notice: str | None = None

    def __init__(self, directory: str | Path) -> None:
        self.directory = require_dir(Path(directory), "recording directory")
        self.intrinsics, self.fps, self.device, self.hand = _read_meta(self.directory / META_FILE)
        frames_path = self.directory / FRAMES_FILE
        lines = read_label_lines(frames_path, "recording frames.jsonl")
        notices = []
        if lines and not frames_path.read_bytes().endswith(b"\n"):
            # A recording cut short while writing its last line: that frame is incomplete.
            try:
                _parse_frame_line(lines[-1], len(lines) - 1)
            except ValueError:
                lines.pop()
                notices.append(f"the last line of {frames_path.name} is incomplete")
        self._files: list[Path] = []
        self._capture_ns: list[int] = []
        self._joints: list[np.ndarray | None] = []
        for k, line in enumerate(lines):
            try:
                file, capture_ns, joints = _parse_frame_line(line, k)
            except ValueError as e:
                raise DatasetFormatError(frames_path, f"line {k + 1}: {e}") from None
            self._files.append(self.directory / file)
            self._capture_ns.append(capture_ns)
            self._joints.append(joints)
        notices += self._check_pngs(frames_path)
        if notices:
            self.notice = (f"{self.directory}: a recording cut short ({'; '.join(notices)}): playing its "
                           f"{len(self._files)} complete frames")
        if lines:
            self.read(0)

    def _check_pngs(self, frames_path: Path) -> list[str]:
        """Every listed PNG exists once; unlisted PNGs are an error, except the one of the next
        frame (written before its line when the recording was cut short): returns that notice."""
        depth_dir = require_dir(self.directory / DEPTH_DIR, "recording depth directory")
        present = {e.name for e in os.scandir(depth_dir) if e.name.endswith(".png")}
        listed: set[str] = set()
        for k, f in enumerate(self._files):
            if f.parent != depth_dir or f.name not in present:
                problem = "is not in depth/" if f.parent != depth_dir else "does not exist"
                raise DatasetFormatError(frames_path, f"line {k + 1}: {f} {problem}")
            if f.name in listed:
                raise DatasetFormatError(frames_path, f"line {k + 1}: {f} is listed twice")
            listed.add(f.name)
        unlisted = present - listed
        next_png = Path(depth_file(len(self._files))).name
        if unlisted == {next_png}:
            return [f"{DEPTH_DIR}/{next_png} has no line"]
        if unlisted:
            raise DatasetFormatError(frames_path, f"lists {len(listed)} frames but {depth_dir} holds "
                                                  f"{len(present)} PNGs (not listed: {min(unlisted)})")
        return []

    def __len__(self) -> int:
        return len(self._files)

    def read(self, index: int) -> Frame:
        """Frame ``index``; raises ``IndexError``, or a dataset error naming the PNG."""
        i = check_index(self.name, index, len(self))
        path = self._files[i]
        joints = self._joints[i]
        return Frame(
            depth_mm=read_png(path, shape=self.intrinsics.shape, dtype=np.uint16, what="recording depth PNG"),
            intrinsics=self.intrinsics,
            capture_ns=self._capture_ns[i],
            source=self.name,
            index=i,
            joints_mm=None if joints is None else joints.copy(),
            native_joints_mm=None if joints is None else joints.copy(),
            native_layout=None if joints is None else "hhpe21",
            label=str(path),
        )


@register_source("replay")
def open_recording(spec: SourceSpec) -> Source:
    """``replay:PATH``: the recording directory PATH (no options), or ``replay:PATH.mcap``: a
    depthai recording played through depthai's host-only ReplayMessage (hhpe.device.mcap)."""
    if spec.path and spec.path.endswith(".mcap"):
        from hhpe.device.mcap import mcap_from_spec

        return mcap_from_spec(spec)
    spec.check_options(set())
    if not spec.path:
        raise SourceError(f"{spec.uri}: give the recording directory as replay:PATH")
    return RecordingSource(spec.path)
