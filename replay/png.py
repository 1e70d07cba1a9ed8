"""``replay:png:DIR``: a folder of 16-bit depth PNGs from any camera, as a source of unlabelled frames.

URI (options override the sidecar; every value is a number but ``hand``)::

    replay:png:DIR[?unit_mm=0.125&fx=476.007&fy=476.007&cx=313.683&cy=242.755&fps=30&hand=right]

or the same keys in the sidecar ``DIR/camera.json`` (:data:`SIDECAR`), e.g.
``{"unit_mm": 0.125, "fx": 476.007, "fy": 476.007, "cx": 313.683, "cy": 242.755, "hand": "right"}``.

- ``unit_mm`` (required, > 0): millimetres per PNG count (RealSense SR305: 0.125; most cameras: 1).
  Depth becomes ``round(count × unit_mm)`` mm as uint16 (``np.rint``: halves to even); 0 stays 0
  (no depth), and so does anything under 0.5 mm. Beyond 65535 mm (only with ``unit_mm`` > 1) it is
  clipped to 65535: as far as a uint16 frame can say, far behind every working range, so a
  background rather than a hole.
- ``fx``, ``fy`` (required, > 0), ``cx``, ``cy`` (required): pinhole intrinsics of the depth image,
  pixels. Width and height are the first PNG's.
- ``fps`` (> 0, default 30): the frame period of ``Frame.capture_ns = index × 1e9 / fps``. File
  names only order the frames (they need not be timestamps: the SR305 folders hold every 20th frame
  as ``0.png, 20.png, ...``).
- ``hand``: ``right``, ``left`` or ``unknown`` (default), the source's :attr:`PngFolderSource.hand`.

Frames: every ``*.png`` of DIR (not its subfolders), in numeric order of their names when every
name (without ``.png``) is a non-negative integer, else in lexicographic order. No joint labels.

Errors name the option, key or file and what is wrong: :class:`SourceError` for a missing, unknown or
bad option; :class:`DatasetNotFoundError` for a missing folder or file, or a folder without PNGs;
:class:`DatasetFormatError` for a bad sidecar, or a PNG that is corrupt, 8-bit, in colour or of
another size than the first.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.native import NOMINAL_FPS, check_index, decode_png, require_dir
from hhpe.replay.sources import IndexedSource, SourceSpec, register_source

#: The sidecar of a PNG folder: its camera, in the keys of :data:`KEYS`.
SIDECAR = "camera.json"
#: What the URI options and the sidecar may give (``hand`` is a word, the rest numbers).
NUMBERS = ("unit_mm", "fx", "fy", "cx", "cy", "fps")
KEYS = (*NUMBERS, "hand")
HANDS = ("right", "left", "unknown")
_REQUIRED = ("unit_mm", "fx", "fy", "cx", "cy")
_POSITIVE = ("unit_mm", "fx", "fy", "fps")


class PngFolderSource(IndexedSource):
    """The depth PNGs of one folder, in order; random access (see the module docstring).

    Attributes:
        hand: ``"right"``, ``"left"`` or ``"unknown"``: which hand the frames show.
        unit_mm: millimetres per PNG count.
        intrinsics: of every frame (the first PNG's size).
        paths: the PNGs, in frame order.

    Raises (at open): :class:`SourceError`, :class:`DatasetNotFoundError`,
    :class:`DatasetFormatError` as the module docstring says; the first PNG is read to check it.
    """

    name = "replay:png"
    notice: str | None = None

    def __init__(self, folder: str | Path, *, unit_mm: float, fx: float, fy: float, cx: float, cy: float,
                 fps: float = NOMINAL_FPS, hand: str = "unknown") -> None:
        values = {"unit_mm": unit_mm, "fx": fx, "fy": fy, "cx": cx, "cy": cy, "fps": fps}
        for key, v in values.items():
            _check_number(key, v, f"{self.name}: {key}")
        if hand not in HANDS:
            raise SourceError(f"{self.name}: hand must be one of {', '.join(HANDS)}, got {hand!r}")
        self.folder = require_dir(Path(folder), "PNG folder")
        self.paths = png_files(self.folder)
        self.unit_mm, self.fps, self.hand = float(unit_mm), float(fps), hand
        self._period_ns = 1e9 / self.fps
        first = self._decode(self.paths[0])
        h, w = first.shape
        try:
            self.intrinsics = Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h)
        except ValueError as e:
            raise DatasetFormatError(self.paths[0], f"cannot be a depth frame: {e}") from None

    def __len__(self) -> int:
        return len(self.paths)

    def read(self, index: int) -> Frame:
        """Frame ``index``; raises ``IndexError``, or a dataset error naming the PNG."""
        i = check_index(self.name, index, len(self))
        path = self.paths[i]
        counts = self._decode(path)
        if counts.shape != self.intrinsics.shape:
            raise DatasetFormatError(path, f"is {counts.shape[1]}x{counts.shape[0]}, but the folder's first "
                                           f"frame {self.paths[0].name} is {self.intrinsics.width}x"
                                           f"{self.intrinsics.height}: one folder, one camera mode")
        return Frame(depth_mm=to_mm(counts, self.unit_mm), intrinsics=self.intrinsics,
                     capture_ns=round(i * self._period_ns), source=self.name, index=i, label=str(path))

    @staticmethod
    def _decode(path: Path) -> np.ndarray:
        """The PNG's counts, (H, W) uint16, exactly as stored."""
        img = decode_png(path, "depth PNG")
        if img.ndim != 2:
            kind = "colour" if img.shape[2] >= 3 else "grey + alpha"
            raise DatasetFormatError(path, f"is a {img.shape[2]}-channel ({kind}) PNG; a depth PNG has one "
                                           f"16-bit channel")
        if img.dtype != np.uint16:
            raise DatasetFormatError(path, f"is an {img.dtype.itemsize * 8}-bit PNG ({img.dtype}); a depth PNG is "
                                           f"16-bit (8 bits cannot hold depth: an image, or depth scaled for viewing?)")
        return img


def to_mm(counts: np.ndarray, unit_mm: float) -> np.ndarray:
    """PNG counts (H, W) uint16 → depth (H, W) uint16 mm: ``rint(counts × unit_mm)``, clipped to 65535."""
    if unit_mm == 1.0:
        return counts
    mm = np.rint(counts * unit_mm)
    np.minimum(mm, 65535.0, out=mm)
    return mm.astype(np.uint16)


def png_files(folder: Path) -> list[Path]:
    """The ``*.png`` files of ``folder``, numerically ordered when every stem is an integer, else by name.

    Raises:
        DatasetNotFoundError: there are none.
    """
    names = [e.name for e in os.scandir(folder) if e.name.lower().endswith(".png") and e.is_file()]
    if not names:
        raise DatasetNotFoundError(folder, "no depth PNGs (*.png) in the folder")
    stems = [n[:-4] for n in names]
    if all(s.isdigit() and s.isascii() for s in stems):
        names = [n for _, n in sorted(zip((int(s) for s in stems), names, strict=True))]
    else:
        names.sort()
    return [folder / n for n in names]


def _check_number(key: str, value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SourceError(f"{where} must be a finite number, got {value!r}")
    if key in _POSITIVE and value <= 0:
        raise SourceError(f"{where} must be positive, got {value!r}")
    return float(value)


def read_sidecar(folder: Path) -> dict[str, float | str]:
    """The camera keys of ``folder/camera.json`` ({} when there is none).

    Raises:
        DatasetFormatError: not JSON, not an object, an unknown key, or a value of the wrong type.
    """
    path = folder / SIDECAR
    try:
        text = path.read_text()
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetFormatError(path, f"cannot read the camera sidecar: {getattr(e, 'strerror', None) or e}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetFormatError(path, f"is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    if not isinstance(data, dict):
        raise DatasetFormatError(path, f"must hold a JSON object of {', '.join(KEYS)}; got {type(data).__name__}")
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise DatasetFormatError(path, f"unknown key(s) {', '.join(unknown)}; it takes {', '.join(KEYS)}")
    for key, value in data.items():
        if key == "hand":
            if value not in HANDS:
                raise DatasetFormatError(path, f"hand must be one of {', '.join(HANDS)}, got {value!r}")
            continue
        try:
            _check_number(key, value, key)
        except SourceError as e:
            raise DatasetFormatError(path, str(e)) from None
    return data


@register_source("replay:png")
def open_png(spec: SourceSpec) -> PngFolderSource:
    """``replay:png:DIR[?unit_mm=..&fx=..&fy=..&cx=..&cy=..&fps=..&hand=..]`` (module docstring)."""
    spec.check_options(set(KEYS))
    if not spec.path:
        raise SourceError(f"{spec.uri}: give the folder, replay:png:DIR")
    folder = require_dir(Path(spec.path), "PNG folder")
    camera: dict[str, float | str] = dict(read_sidecar(folder))
    for key, raw in spec.options.items():
        if key == "hand":
            camera[key] = raw
            continue
        try:
            camera[key] = float(raw)
        except ValueError:
            raise SourceError(f"{spec.uri}: option {key}={raw!r} is not a number") from None
        _check_number(key, camera[key], f"{spec.uri}: option {key}")
    missing = [k for k in _REQUIRED if k not in camera]
    if missing:
        raise SourceError(f"{spec.uri}: {', '.join(missing)} missing: give them as options (?{missing[0]}=...) "
                          f"or in {folder / SIDECAR}")
    return PngFolderSource(folder, unit_mm=float(camera["unit_mm"]), fx=float(camera["fx"]), fy=float(camera["fy"]),
                           cx=float(camera["cx"]), cy=float(camera["cy"]), fps=float(camera.get("fps", NOMINAL_FPS)),
                           hand=str(camera.get("hand", "unknown")))
