"""MSRA 2015 hand gesture dataset (Sun et al., cvpr15_MSRAHandGestureDB): reader and source.

On disk (see ``DATASETS.md``): subjects ``P0`` … ``P8``, each with 17 gesture folders
(:data:`MSRA_GESTURES`), each holding ``NNNNNN_depth.bin`` frames and a ``joint.txt``.

- ``.bin``: a header of 6 little-endian uint32 (img_width, img_height, left, top, right,
  bottom), then (right − left)·(bottom − top) little-endian float32 depths in mm, row-major, for
  the bounding box only; the reader pastes the box into a 320×240 image of zeros, rounds to
  uint16 mm (clipped to 0 … 65535; non-finite values become 0 = no depth).
- ``joint.txt``: the frame count N, then N lines of 63 floats (21 joints × xyz mm). z is stored
  negative and y points up; the reader negates both, giving our camera frame (y down, z forward).

Joint mapping (:data:`hhpe.replay.native.MSRA21`) is one to one: wrist → wrist; index, middle,
ring, little mcp/pip/dip/tip → our MCP/PIP/DIP/TIP; the thumb's mcp/pip/dip/tip → our
THUMB_CMC/THUMB_MCP/THUMB_IP/THUMB_TIP (MSRA names the thumb's joints like a finger's).
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hhpe.models.camera import MSRA_CAMERA, Intrinsics
from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.native import (
    MSRA21,
    NOMINAL_FPS,
    check_index,
    dataset_frame,
    parse_rows,
    read_bytes,
    read_label_lines,
    require_dir,
)
from hhpe.replay.sources import IndexedSource, SourceSpec, register_source

MSRA_SUBJECTS: tuple[str, ...] = tuple(f"P{k}" for k in range(9))
MSRA_GESTURES: tuple[str, ...] = ("1", "2", "3", "4", "5", "6", "7", "8", "9",
                                  "I", "IP", "L", "MP", "RP", "T", "TIP", "Y")
MSRA_ROOT_ENV = "HHPE_MSRA_ROOT"
JOINT_FILE = "joint.txt"
#: Header: img_width, img_height, left, top, right, bottom.
_HEADER = np.dtype("<u4")
_HEADER_WORDS = 6
_HEADER_BYTES = _HEADER_WORDS * _HEADER.itemsize
_DEPTH = np.dtype("<f4")
_UINT16_MAX = np.iinfo(np.uint16).max
_BIN_PATTERN = re.compile(r"(\d{6})_depth\.bin")
#: MSRA's y and z point up and backwards; ours down and forwards.
_AXIS_SIGN = np.array([1.0, -1.0, -1.0], dtype=np.float32)


def msra_depth_name(index: int) -> str:
    """File name of frame ``index`` of a gesture folder: ``000000_depth.bin`` for 0."""
    return f"{index:06d}_depth.bin"


def read_msra_bin(path: Path, intrinsics: Intrinsics = MSRA_CAMERA) -> np.ndarray:
    """One ``.bin`` frame → (H, W) uint16 depth mm, the box pasted into zeros.

    Raises:
        DatasetNotFoundError: the file does not exist.
        DatasetFormatError: truncated header or data, trailing bytes, an image size other
            than ``intrinsics``', or a box outside the image.
    """
    data = read_bytes(path, "MSRA depth file")
    if len(data) < _HEADER_BYTES:
        raise DatasetFormatError(path, f"truncated: {len(data)} bytes, shorter than the "
                                       f"{_HEADER_BYTES}-byte header")
    width, height, left, top, right, bottom = (int(v) for v in np.frombuffer(data, _HEADER, _HEADER_WORDS))
    if (width, height) != (intrinsics.width, intrinsics.height):
        raise DatasetFormatError(path, f"header says the image is {width}x{height}; expected "
                                       f"{intrinsics.width}x{intrinsics.height}")
    if not (left <= right <= width and top <= bottom <= height):
        raise DatasetFormatError(path, f"header box left={left} top={top} right={right} bottom={bottom} "
                                       f"is not inside the {width}x{height} image")
    box_h, box_w = bottom - top, right - left
    expected = _HEADER_BYTES + box_h * box_w * _DEPTH.itemsize
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "has trailing bytes"
        raise DatasetFormatError(path, f"{what}: {len(data)} bytes, the header's {box_w}x{box_h} box "
                                       f"needs {expected}")
    box = np.frombuffer(data, _DEPTH, box_h * box_w, offset=_HEADER_BYTES).reshape(box_h, box_w)
    depth = np.zeros((height, width), dtype=np.uint16)
    box = np.where(np.isfinite(box), box, 0.0)
    depth[top:bottom, left:right] = np.clip(np.rint(box), 0, _UINT16_MAX)
    return depth


@dataclass(frozen=True)
class _Sequence:
    subject: str
    gesture: str
    folder: Path
    native: np.ndarray  # (N, 21, 3) float32, our camera frame


def _load_sequence(folder: Path, subject: str, gesture: str) -> _Sequence:
    label = folder / JOINT_FILE
    lines = read_label_lines(label, "MSRA joint.txt")
    if not lines:
        raise DatasetFormatError(label, "is empty (expected the frame count on line 1)")
    try:
        n = int(lines[0].strip())
    except ValueError:
        raise DatasetFormatError(label, f"line 1: {lines[0].strip()!r} is not a frame count") from None
    if n < 1 or len(lines) - 1 != n:
        raise DatasetFormatError(label, f"line 1 says {n} frames but {len(lines) - 1} joint lines follow")
    _, values = parse_rows(label, lines[1:], n_values=3 * MSRA21.n_native, first_line=2)
    numbers = {int(m.group(1)) for e in os.scandir(folder) if (m := _BIN_PATTERN.fullmatch(e.name))}
    if numbers != set(range(n)):
        missing = sorted(set(range(n)) - numbers)
        detail = f"first missing: {msra_depth_name(missing[0])}" if missing else \
            f"extra: {msra_depth_name(max(numbers))}"
        raise DatasetFormatError(label, f"says {n} frames but {folder} holds {len(numbers)} "
                                        f"*_depth.bin ({detail})")
    native = values.reshape(n, MSRA21.n_native, 3).astype(np.float32) * _AXIS_SIGN
    return _Sequence(subject, gesture, folder, native)


def _select(parent: Path, wanted: Sequence[str] | None, known: tuple[str, ...], what: str) -> list[str]:
    """The folders to read: ``wanted`` (all must exist), or every known one present."""
    if wanted is None:
        return [k for k in known if (parent / k).is_dir()]
    unknown = [w for w in wanted if w not in known]
    if unknown:
        raise SourceError(f"replay:msra: unknown {what} {', '.join(unknown)}; known: {', '.join(known)}")
    for w in wanted:
        require_dir(parent / w, f"MSRA {what} folder")
    return list(wanted)


class MsraSource(IndexedSource):
    """Frames of chosen MSRA 2015 subjects and gestures, subject-major in the given orders.

    ``Frame.native_joints_mm`` is (21, 3) float32 in our camera frame (y down, z forward), mm,
    layout ``"msra21"``; ``Frame.joints_mm`` the same joints in our order. ``extras`` holds
    ``subject`` ("P0" …) and ``gesture`` ("1" … "Y").

    Args:
        root: the folder holding ``P0`` … ``P8``.
        subjects: subjects to read, default every one of P0 … P8 present.
        gestures: gestures to read per subject, default every one of the 17 present
            (a subject lacking an explicitly asked gesture is an error).

    Raises (at open):
        SourceError: an unknown subject or gesture name.
        DatasetNotFoundError: missing root, subject or gesture folder, joint.txt; no subject.
        DatasetFormatError: malformed joint.txt, a frame count that does not match the lines or
            the .bin files, or a bad first frame.
    """

    name = "replay:msra"
    fps: float | None = NOMINAL_FPS
    #: The dataset's documentation does not say which hand its subjects show: ``unknown`` (the
    #: stream then expects a right hand unless told ``--hand``).
    hand = "unknown"
    notice: str | None = None

    def __init__(self, root: str | Path, subjects: Sequence[str] | None = None,
                 gestures: Sequence[str] | None = None, *, intrinsics: Intrinsics = MSRA_CAMERA) -> None:
        self.root = require_dir(Path(root), "MSRA dataset root")
        self.intrinsics = intrinsics
        chosen = _select(self.root, subjects, MSRA_SUBJECTS, "subject")
        if not chosen:
            raise DatasetNotFoundError(self.root, "no MSRA subject folder (P0 … P8) found")
        self._sequences: list[_Sequence] = []
        for subject in chosen:
            for gesture in _select(self.root / subject, gestures, MSRA_GESTURES, "gesture"):
                self._sequences.append(_load_sequence(self.root / subject / gesture, subject, gesture))
        if not self._sequences:
            raise DatasetNotFoundError(self.root, f"no gesture folders under {', '.join(chosen)}")
        self._starts = np.cumsum([0] + [len(s.native) for s in self._sequences])
        self._joints = [MSRA21.to_hhpe21(s.native) for s in self._sequences]
        self.read(0)

    def __len__(self) -> int:
        return int(self._starts[-1])

    def read(self, index: int) -> Frame:
        """Frame ``index``; raises ``IndexError``, or a dataset error naming the .bin file."""
        i = check_index(self.name, index, len(self))
        s = int(np.searchsorted(self._starts, i, side="right")) - 1
        seq, k = self._sequences[s], i - int(self._starts[s])
        path = seq.folder / msra_depth_name(k)
        depth = read_msra_bin(path, self.intrinsics)
        return dataset_frame(source=self.name, intrinsics=self.intrinsics, depth_mm=depth, index=i,
                             native_joints_mm=seq.native[k], layout=MSRA21, joints_mm=self._joints[s][k],
                             path=path, extras={"subject": seq.subject, "gesture": seq.gesture})


def _list_option(spec: SourceSpec, key: str) -> list[str] | None:
    raw = spec.option(key)
    if raw is None:
        return None
    items = [x.strip() for x in raw.split(",") if x.strip()]
    if not items:
        raise SourceError(f"{spec.uri}: option {key} is empty")
    return items


@register_source("replay:msra")
def open_msra(spec: SourceSpec) -> MsraSource:
    """``replay:msra:PATH[?subjects=P0,P3&gestures=1,IP]``; PATH defaults to ``$HHPE_MSRA_ROOT``."""
    spec.check_options({"subjects", "gestures"})
    root = spec.path or os.environ.get(MSRA_ROOT_ENV) or None
    if root is None:
        raise SourceError(f"{spec.uri}: give the MSRA root as replay:msra:PATH or in {MSRA_ROOT_ENV}")
    return MsraSource(root, _list_option(spec, "subjects"), _list_option(spec, "gestures"))
