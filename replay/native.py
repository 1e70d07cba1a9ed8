"""What the dataset readers share: the datasets' joint layouts mapped to ours, and file checks.

Joint layouts (tables of data, used by the readers and by anything that scores against a
dataset's own joints). Each :class:`LayoutMap` says, for each of our 21 joints
(:class:`hhpe.models.hand.Joint`), which native joint it is, or the midpoint of which two, or
that the dataset has no counterpart (a NaN row in ``Frame.joints_mm``):

- ``nyu36`` (NYU, Tompson et al. 2014): per finger F1 = pinky, F2 = ring, F3 = middle,
  F4 = index, TH = thumb, six points each, KNU3_A, KNU3_B, KNU2_A, KNU2_B, KNU1_A, KNU1_B
  (finger f's points are ``6f .. 6f+5``), then PALM_1 .. PALM_6 (30 .. 35). Ours: tip = KNU3_A,
  DIP (thumb IP) = KNU3_B, PIP (thumb MCP) = KNU2_B, MCP (thumb CMC) = KNU1_A; wrist = midpoint
  of PALM_1 and PALM_2 (the two wrist points). NYU has no single wrist point: ours is a midpoint.
- ``icvl16`` (ICVL, Tang et al. 2014): palm; thumb root, mid, tip; index root, mid, tip; middle,
  ring, pinky likewise. Ours: finger root → MCP, mid → PIP, tip → TIP; thumb root → CMC, mid →
  MCP, tip → TIP. No counterpart for the wrist (ICVL's palm point is the palm centre), the four
  DIPs and the thumb IP. ICVL labels sit at bone centres, so even the mapped joints are only
  approximately our joint centres.
- ``msra21`` (MSRA 2015, Sun et al.): wrist; index mcp, pip, dip, tip; middle, ring, little ×4;
  thumb mcp, pip, dip, tip. One to one; MSRA's thumb "mcp, pip, dip" are our thumb CMC, MCP, IP.

File checks: :func:`read_png` reads a PNG with ``cv2.IMREAD_UNCHANGED`` and checks signature,
completeness, dtype and shape, so a truncated or wrong file is a typed error naming it, never
a silently wrong array.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import JOINT_NAMES, N_JOINTS, Joint
from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError
from hhpe.replay.frame import Frame


@dataclass(frozen=True)
class LayoutMap:
    """A dataset's joint layout and how it maps to our 21 joints.

    Attributes:
        name: layout name as in ``Frame.native_layout``.
        native_names: the dataset's joint names, in its order.
        sources: for each of our 21 joints, the native indices it is taken from: one index (that
            joint), two (their midpoint) or none (no counterpart: NaN).
    """

    name: str
    native_names: tuple[str, ...]
    sources: tuple[tuple[int, ...], ...]

    def __post_init__(self) -> None:
        if len(self.sources) != N_JOINTS:
            raise ValueError(f"{self.name}: need a source for each of {N_JOINTS} joints")
        for src in self.sources:
            if len(src) > 2 or any(not 0 <= k < len(self.native_names) for k in src):
                raise ValueError(f"{self.name}: bad source {src}")

    @property
    def n_native(self) -> int:
        return len(self.native_names)

    @cached_property
    def mapped(self) -> np.ndarray:
        """(21,) bool: which of our joints have a counterpart."""
        return np.array([len(s) > 0 for s in self.sources])

    @property
    def missing(self) -> tuple[str, ...]:
        """Names of our joints without a counterpart in this layout."""
        return tuple(JOINT_NAMES[j] for j, s in enumerate(self.sources) if not s)

    @cached_property
    def _pair_indices(self) -> tuple[np.ndarray, np.ndarray]:
        first = np.array([s[0] if s else 0 for s in self.sources])
        second = np.array([s[-1] if s else 0 for s in self.sources])
        return first, second

    def to_hhpe21(self, native: np.ndarray) -> np.ndarray:
        """(..., K, 3) native joints → (..., 21, 3) ours, same dtype, frame and units.

        A single-source joint is copied exactly (``0.5 * (x + x) == x``); NaN rows where
        there is no counterpart. Raises ``ValueError`` for a wrong shape.
        """
        native = np.asarray(native)
        if native.shape[-2:] != (self.n_native, 3):
            raise ValueError(f"{self.name} joints must be (..., {self.n_native}, 3), got {native.shape}")
        dtype = native.dtype if np.issubdtype(native.dtype, np.floating) else np.dtype(np.float64)
        first, second = self._pair_indices
        out = (native[..., first, :] + native[..., second, :]).astype(dtype) * dtype.type(0.5)
        out[..., ~self.mapped, :] = np.nan
        return out

    @classmethod
    def from_names(cls, name: str, native_names: tuple[str, ...],
                   table: dict[Joint, tuple[str, ...]]) -> LayoutMap:
        """Build from ``{our joint: native names}``; joints not in ``table`` have no counterpart."""
        index = {n: k for k, n in enumerate(native_names)}
        return cls(name, native_names, tuple(tuple(index[n] for n in table.get(j, ())) for j in Joint))


#: Our fingers in ``Joint`` order with their joints per layer (root, layer 1, layer 2, tip).
_OUR_FINGERS: tuple[tuple[str, tuple[Joint, Joint, Joint, Joint]], ...] = tuple(
    (f, tuple(Joint(5 * layer + k + 1) for layer in range(4)))
    for k, f in enumerate(("thumb", "index", "middle", "ring", "pinky"))
)

# NYU: F1 = pinky, F2 = ring, F3 = middle, F4 = index, TH = thumb.
_NYU_FINGER = {"pinky": "F1", "ring": "F2", "middle": "F3", "index": "F4", "thumb": "TH"}
_NYU_KNUCKLES = ("KNU3_A", "KNU3_B", "KNU2_A", "KNU2_B", "KNU1_A", "KNU1_B")
NYU36_NAMES: tuple[str, ...] = (
    tuple(f"{f}_{k}" for f in ("F1", "F2", "F3", "F4", "TH") for k in _NYU_KNUCKLES)
    + tuple(f"PALM_{i}" for i in range(1, 7))
)
#: The NYU point of each of our layers: root (MCP, thumb CMC), PIP (thumb MCP), DIP (thumb IP), tip.
NYU_LAYER_POINT = ("KNU1_A", "KNU2_B", "KNU3_B", "KNU3_A")
NYU36 = LayoutMap.from_names("nyu36", NYU36_NAMES, {
    Joint.WRIST: ("PALM_1", "PALM_2"),
    **{j: (f"{_NYU_FINGER[f]}_{p}",)
       for f, js in _OUR_FINGERS for j, p in zip(js, NYU_LAYER_POINT, strict=True)},
})

#: The standard 14-joint NYU evaluation subset of the 36 (published NYU errors average these).
NYU_EVAL_JOINTS: tuple[int, ...] = (0, 3, 6, 9, 12, 15, 18, 21, 24, 25, 27, 30, 31, 32)
NYU_EVAL_JOINT_NAMES: tuple[str, ...] = (
    "pinky tip", "pinky root", "ring tip", "ring root", "middle tip", "middle root",
    "index tip", "index root", "thumb tip", "thumb mid", "thumb root", "wrist 2", "wrist 1", "palm",
)

# ICVL: root, mid, tip per finger; no DIP (thumb IP) and no wrist.
ICVL16_NAMES: tuple[str, ...] = (
    "palm", *(f"{f}_{p}" for f, _ in _OUR_FINGERS for p in ("root", "mid", "tip")))
ICVL16 = LayoutMap.from_names("icvl16", ICVL16_NAMES, {
    j: (f"{f}_{p}",) for f, (root, mid, _, tip) in _OUR_FINGERS
    for j, p in ((root, "root"), (mid, "mid"), (tip, "tip"))
})

# MSRA: on disk index, middle, ring, little, thumb; mcp, pip, dip, tip each (thumb's are our
# CMC, MCP, IP, tip).
_MSRA_FINGER = {"index": "index", "middle": "middle", "ring": "ring", "pinky": "little", "thumb": "thumb"}
MSRA21_NAMES: tuple[str, ...] = (
    "wrist", *(f"{f}_{p}" for f in ("index", "middle", "ring", "little", "thumb")
               for p in ("mcp", "pip", "dip", "tip")))
MSRA21 = LayoutMap.from_names("msra21", MSRA21_NAMES, {
    Joint.WRIST: ("wrist",),
    **{j: (f"{_MSRA_FINGER[f]}_{p}",) for f, js in _OUR_FINGERS
       for j, p in zip(js, ("mcp", "pip", "dip", "tip"), strict=True)},
})

LAYOUTS: dict[str, LayoutMap] = {m.name: m for m in (NYU36, ICVL16, MSRA21)}


#: The datasets carry no timestamps: frames are numbered at a nominal 30 fps (NYU's Kinect
#: rate; for ICVL and MSRA it is a convention, not a recorded rate),
#: ``capture_ns = index * FRAME_NS_30FPS``.
NOMINAL_FPS = 30.0
FRAME_NS_30FPS = 33_333_333


def dataset_frame(*, source: str, intrinsics: Intrinsics, depth_mm: np.ndarray, index: int,
                  native_joints_mm: np.ndarray, layout: LayoutMap, joints_mm: np.ndarray, path: Path,
                  extras: dict) -> Frame:
    """The Frame of a labelled dataset frame: timestamps at the nominal rate, labels copied."""
    return Frame(
        depth_mm=depth_mm,
        intrinsics=intrinsics,
        capture_ns=index * FRAME_NS_30FPS,
        source=source,
        index=index,
        joints_mm=joints_mm.copy(),
        native_joints_mm=native_joints_mm.copy(),
        native_layout=layout.name,
        label=str(path),
        extras=extras,
    )


# -- files ------------------------------------------------------------------------------------

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: The IEND chunk every complete PNG ends with (length 0, type, CRC).
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def _describe(img: np.ndarray) -> str:
    channels = 1 if img.ndim == 2 else img.shape[2]
    return f"{img.dtype} with {channels} channel(s), {img.shape[1]}x{img.shape[0]}"


def read_bytes(path: Path, what: str) -> bytes:
    """The bytes of ``path``; ``DatasetNotFoundError`` when it is missing, ``DatasetFormatError``
    when it cannot be read (``what`` names the file's kind in the message)."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DatasetNotFoundError(path, f"{what} not found") from None
    except OSError as e:
        raise DatasetFormatError(path, f"cannot read {what}: {e.strerror or e}") from None


def decode_png(path: Path, what: str) -> np.ndarray:
    """A PNG exactly as stored (``cv2.IMREAD_UNCHANGED``), any dtype and shape.

    Raises:
        DatasetNotFoundError: the file does not exist.
        DatasetFormatError: not a PNG, truncated or undecodable.
    """
    data = read_bytes(path, what)
    if not data.startswith(PNG_SIGNATURE):
        raise DatasetFormatError(path, f"{what} is not a PNG file (bad signature, {len(data)} bytes)")
    if not data.endswith(PNG_IEND):
        raise DatasetFormatError(path, f"{what} is truncated ({len(data)} bytes, not ending with the "
                                       f"IEND chunk)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetFormatError(path, f"{what} is corrupt (OpenCV cannot decode it)")
    return img


def read_png(path: Path, *, shape: tuple[int, ...], dtype: type[np.generic], what: str) -> np.ndarray:
    """Read a PNG exactly as stored (``cv2.IMREAD_UNCHANGED``) and check it.

    Args:
        path: the file.
        shape: expected array shape, (H, W) or (H, W, C).
        dtype: expected dtype (``np.uint16``, ``np.uint8``).
        what: what the file is, for messages ("NYU depth PNG").

    Raises:
        DatasetNotFoundError: the file does not exist.
        DatasetFormatError: not a PNG, truncated, undecodable, or of another dtype or shape.
    """
    img = decode_png(path, what)
    if img.dtype != dtype or img.shape != shape:
        want = _describe(np.empty(shape, dtype))
        raise DatasetFormatError(path, f"{what} is {_describe(img)}; expected {want}")
    return img


def require_dir(path: Path, what: str) -> Path:
    """``path`` if it is a directory; raises :class:`DatasetNotFoundError` otherwise."""
    if not path.is_dir():
        raise DatasetNotFoundError(path, f"{what} not found" + (" (it is a file)" if path.exists() else ""))
    return path


def require_file(path: Path, what: str) -> Path:
    """``path`` if it is a file; raises :class:`DatasetNotFoundError` otherwise."""
    if not path.is_file():
        kind = " (it is a directory)" if path.exists() else ""
        raise DatasetNotFoundError(path, f"{what} not found{kind}")
    return path


def check_index(name: str, index: int, n: int) -> int:
    """``index`` as an int in ``range(n)``; raises ``IndexError`` otherwise."""
    i = int(index)
    if not 0 <= i < n:
        raise IndexError(f"{name}: frame {index} out of range (0..{n - 1})")
    return i


def read_label_lines(path: Path, what: str) -> list[str]:
    """The lines of a text label file, trailing blank lines dropped.

    Raises:
        DatasetNotFoundError: the file does not exist.
        DatasetFormatError: it cannot be read or decoded, or a blank line precedes a non-blank one.
    """
    require_file(path, what)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DatasetFormatError(path, f"{what} is not text (byte {e.start} cannot be decoded)") from None
    except OSError as e:
        raise DatasetFormatError(path, f"cannot read {what}: {e.strerror or e}") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    for k, line in enumerate(lines):
        if not line.strip():
            raise DatasetFormatError(path, f"line {k + 1} is blank (only trailing blank lines are allowed)")
    return lines


def parse_rows(path: Path, lines: list[str], *, n_values: int, n_prefix: int = 0,
               first_line: int = 1) -> tuple[list[list[str]], np.ndarray]:
    """Parse lines of ``n_prefix`` words then ``n_values`` finite numbers, whitespace separated.

    Args:
        path: the file the lines come from, for messages.
        lines: the lines (no blank ones).
        n_values: numbers per line.
        n_prefix: leading words per line kept as strings (a file name, ...).
        first_line: line number of ``lines[0]`` in the file (1-based), for messages.

    Returns:
        The prefix words of each line and an (n_lines, n_values) float64 array.

    Raises:
        DatasetFormatError: a line with another number of fields, or a value that is not a
            finite number; the message names the line.
    """
    n_fields = n_prefix + n_values
    values = np.empty((len(lines), n_values), dtype=np.float64)
    prefixes: list[list[str]] = []
    for k, line in enumerate(lines):
        tokens = line.split()
        if len(tokens) != n_fields:
            raise DatasetFormatError(path, f"line {first_line + k}: expected {n_fields} fields, "
                                           f"found {len(tokens)}")
        try:
            values[k] = [float(t) for t in tokens[n_prefix:]]
        except ValueError:
            bad = next(t for t in tokens[n_prefix:] if not _is_float(t))
            raise DatasetFormatError(path, f"line {first_line + k}: {bad!r} is not a number") from None
        prefixes.append(tokens[:n_prefix])
    finite = np.isfinite(values).all(axis=1)
    if not finite.all():
        k = int(np.argmin(finite))
        raise DatasetFormatError(path, f"line {first_line + k}: non-finite value")
    return prefixes, values


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True
