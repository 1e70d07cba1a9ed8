"""NYU Hand Pose dataset (Tompson et al. 2014): reader, writer, and the ``replay:nyu`` source.

On disk (see ``DATASETS.md``): ``<root>/<split>/joint_data.mat`` (MATLAB v5) holds
``joint_xyz`` and ``joint_uvd``, camera first then (N, 36, 3); each frame has
``depth_{view}_{i:07d}.png`` (numbering from 0000001), a 640×480 3-channel 8-bit PNG with
``depth_mm = (G << 8) | B`` (R unused, 0 = no depth). ``joint_xyz`` is in mm with y pointing
*up*; ours is y down, so the reader flips y. The real files hold three cameras (``(3, N, 36,
3)``); the reader takes row ``view - 1``.

Joint mapping to our 21 joints (the table is :data:`hhpe.replay.native.NYU36`): per finger
F1 = pinky, F2 = ring, F3 = middle, F4 = index, TH = thumb, six points each (KNU3_A, KNU3_B,
KNU2_A, KNU2_B, KNU1_A, KNU1_B), then PALM_1 .. PALM_6 (indices 30 .. 35). Ours:

=====================  ======================================
our joint              NYU point
=====================  ======================================
tip                    KNU3_A
DIP (thumb IP)         KNU3_B
PIP (thumb MCP)        KNU2_B
MCP (thumb CMC)        KNU1_A
wrist                  midpoint of PALM_1 and PALM_2 (30, 31)
=====================  ======================================

NYU has no single wrist point (PALM_1 and PALM_2 are the two sides of the wrist): our wrist is
their midpoint, not a labelled point. KNU2_A, KNU1_B and PALM_3..6 are not used by the reader.

hhpe's convention for *writing* NYU files from our 21 joints (synthetic clips,
:func:`hhpe21_to_nyu36`): KNU3_A = tip, KNU3_B = DIP, KNU2_A = midpoint of DIP and PIP,
KNU2_B = PIP, KNU1_A = MCP, KNU1_B = MCP + 0.25·(wrist − MCP); PALM_1 / PALM_2 = wrist ± 22 mm
along the hand's radial axis (the unit vector from the pinky MCP to the index MCP), PALM_3 =
mean of the wrist and the four finger MCPs, PALM_4 = middle MCP, PALM_5 = index MCP,
PALM_6 = pinky MCP. The reader maps such files back to the same 21 joints.
"""

from __future__ import annotations

import os
import re
import zlib
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np
import scipy.io
from scipy.io.matlab import MatReadError

from hhpe.models.camera import NYU_KINECT, Intrinsics
from hhpe.models.hand import N_JOINTS, Joint
from hhpe.replay.errors import DatasetFormatError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.native import (
    NOMINAL_FPS,
    NYU36,
    NYU36_NAMES,
    NYU_EVAL_JOINT_NAMES,
    NYU_EVAL_JOINTS,
    check_index,
    dataset_frame,
    read_png,
    require_dir,
    require_file,
)
from hhpe.replay.sources import IndexedSource, SourceSpec, register_source

__all__ = [
    "NYU36_NAMES",
    "NYU_EVAL_JOINTS",
    "NYU_EVAL_JOINT_NAMES",
    "NyuSource",
    "decode_nyu_depth",
    "encode_nyu_depth",
    "hhpe21_to_nyu36",
    "nyu_depth_name",
    "write_nyu_split",
]

NYU_SPLITS = ("test", "train")
NYU_VIEWS = (1, 2, 3)
NYU_ROOT_ENV = "HHPE_NYU_ROOT"
JOINT_FILE = "joint_data.mat"
#: Test split: rows before this are subject 1, the rest subject 2 (only for the full 8252 rows).
NYU_TEST_ROWS = 8252
NYU_TEST_SUBJECT2_FIRST_ROW = 2440
NYU_DEPTH_SHAPE = (NYU_KINECT.height, NYU_KINECT.width, 3)
#: Writer convention: PALM_1/2 sit this far either side of the wrist along the radial axis, mm.
WRIST_HALF_WIDTH_MM = 22.0
#: Writer convention: KNU1_B lies this fraction of the way from the MCP to the wrist.
KNU1_B_TOWARDS_WRIST = 0.25

_N_NATIVE = len(NYU36_NAMES)
_IDX = {name: k for k, name in enumerate(NYU36_NAMES)}
_MAT_ERRORS = (MatReadError, ValueError, TypeError, IndexError, KeyError, OSError, EOFError,
               NotImplementedError, UnicodeDecodeError, zlib.error)


def nyu_depth_name(view: int, index: int) -> str:
    """File name of frame ``index`` (0-based) of camera ``view``: ``depth_1_0000001.png`` for 0."""
    return f"depth_{view}_{index + 1:07d}.png"


def decode_nyu_depth(bgr: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 in OpenCV's BGR order → (H, W) uint16 depth mm: ``(G << 8) | B``."""
    return (bgr[..., 1].astype(np.uint16) << 8) | bgr[..., 0]


def encode_nyu_depth(depth_mm: np.ndarray) -> np.ndarray:
    """(H, W) uint16 depth mm → (H, W, 3) uint8 BGR: B = low byte, G = high byte, R = 0."""
    depth = np.asarray(depth_mm, dtype=np.uint16)
    bgr = np.zeros((*depth.shape, 3), dtype=np.uint8)
    bgr[..., 0] = depth & 0xFF
    bgr[..., 1] = depth >> 8
    return bgr


# Joints copied one to one between the layouts (all but the wrist), as index arrays.
_OURS_DIRECT = np.array([j for j in range(N_JOINTS) if len(NYU36.sources[j]) == 1])
_NATIVE_DIRECT = np.array([NYU36.sources[j][0] for j in _OURS_DIRECT])
_FINGER_ROOTS = (Joint.INDEX_MCP, Joint.MIDDLE_MCP, Joint.RING_MCP, Joint.PINKY_MCP)


def hhpe21_to_nyu36(joints21_mm: np.ndarray) -> np.ndarray:
    """Our (..., 21, 3) joints → (..., 36, 3) NYU points by hhpe's writing convention.

    Same frame and units as the input (camera frame, mm; the y flip of NYU's files is the
    writer's business). See the module docstring for the convention. Raises ``ValueError`` for
    a wrong shape.
    """
    j = np.asarray(joints21_mm, dtype=np.float64)
    if j.shape[-2:] != (N_JOINTS, 3):
        raise ValueError(f"joints must be (..., 21, 3), got {j.shape}")
    out = np.empty((*j.shape[:-2], _N_NATIVE, 3))
    out[..., _NATIVE_DIRECT, :] = j[..., _OURS_DIRECT, :]
    wrist = j[..., Joint.WRIST, :]
    for finger in ("TH", "F4", "F3", "F2", "F1"):
        dip, pip, mcp = (out[..., _IDX[f"{finger}_{k}"], :] for k in ("KNU3_B", "KNU2_B", "KNU1_A"))
        out[..., _IDX[f"{finger}_KNU2_A"], :] = 0.5 * (dip + pip)
        out[..., _IDX[f"{finger}_KNU1_B"], :] = mcp + (wrist - mcp) * KNU1_B_TOWARDS_WRIST
    radial = j[..., Joint.INDEX_MCP, :] - j[..., Joint.PINKY_MCP, :]
    norm = np.linalg.norm(radial, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        radial = np.where(norm > 0, radial / norm, np.nan)
    out[..., _IDX["PALM_1"], :] = wrist + WRIST_HALF_WIDTH_MM * radial
    out[..., _IDX["PALM_2"], :] = wrist - WRIST_HALF_WIDTH_MM * radial
    out[..., _IDX["PALM_3"], :] = j[..., (Joint.WRIST, *_FINGER_ROOTS), :].mean(axis=-2)
    out[..., _IDX["PALM_4"], :] = j[..., Joint.MIDDLE_MCP, :]
    out[..., _IDX["PALM_5"], :] = j[..., Joint.INDEX_MCP, :]
    out[..., _IDX["PALM_6"], :] = j[..., Joint.PINKY_MCP, :]
    return out


def _flip_y(points: np.ndarray) -> np.ndarray:
    # NYU's xyz has y up, ours y down: the same flip both ways.
    out = np.array(points, copy=True)
    out[..., 1] = -out[..., 1]
    return out


def write_nyu_split(root: str | Path, split: str, depth_frames: Iterable[np.ndarray],
                    joints21_mm: np.ndarray, intrinsics: Intrinsics = NYU_KINECT, *, writers: int = 1) -> Path:
    """Write one split in NYU's layout (view 1 only): ``depth_1_NNNNNNN.png`` and ``joint_data.mat``.

    Args:
        root: dataset root; ``<root>/<split>/`` is created and must be empty if it exists.
        split: ``"test"`` or ``"train"``.
        depth_frames: (480, 640) uint16 depth images, mm, one per joint row.
        joints21_mm: (N, 21, 3) our joints, camera frame, mm, y down.
        intrinsics: camera of the frames (640×480), used for ``joint_uvd``. The reader assumes
            ``NYU_KINECT`` unless told otherwise.
        writers: threads that encode and write the PNGs while the next frames come (OpenCV
            releases the GIL: a frame renderer and the PNG encoders share the cores).

    ``joint_xyz`` is written (1, N, 36, 3) float64 with y up as NYU's, ``joint_uvd`` (1, N, 36,
    3) (u px, v px, depth mm), ``joint_names`` a 1×36 cell of the NYU names. The 21 → 36
    points follow :func:`hhpe21_to_nyu36`.

    ``joint_data.mat`` is written first, then the PNGs in order; every file appears whole (written
    under a temporary name, then renamed), so a reader can follow a split while it is written
    (the bundled clip's first run, :mod:`hhpe.replay.bundled`).

    Returns:
        The split directory.

    Raises:
        ValueError: bad split, shapes, dtypes or frame count (the files written so far stay).
        FileExistsError: the split directory exists and is not empty.
        OSError: a file cannot be written.
    """
    if split not in NYU_SPLITS:
        raise ValueError(f"split must be one of {NYU_SPLITS}, got {split!r}")
    if intrinsics.shape != NYU_DEPTH_SHAPE[:2]:
        raise ValueError(f"NYU frames are 640x480, intrinsics say {intrinsics.width}x{intrinsics.height}")
    joints = np.asarray(joints21_mm, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (N_JOINTS, 3):
        raise ValueError(f"joints21_mm must be (N, 21, 3), got {joints.shape}")
    out_dir = Path(root) / split
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir}: exists and is not empty; refusing to mix two clips")
    out_dir.mkdir(parents=True, exist_ok=True)
    n = joints.shape[0]
    points = hhpe21_to_nyu36(joints)
    names = np.empty((1, _N_NATIVE), dtype=object)
    names[0, :] = NYU36_NAMES
    with _whole(out_dir / JOINT_FILE) as f:
        scipy.io.savemat(f, {
            "joint_xyz": _flip_y(points)[None],
            "joint_uvd": intrinsics.project(points)[None],
            "joint_names": names,
        })
    count = 0
    pending: deque[Future] = deque()

    def encode(path: Path, bgr: np.ndarray) -> None:
        ok, png = cv2.imencode(".png", bgr)
        if not ok:
            raise OSError(f"{path}: OpenCV could not encode the PNG")
        with _whole(path) as f:
            f.write(png.data)

    with ThreadPoolExecutor(max_workers=max(writers, 1), thread_name_prefix="hhpe-nyu-png") as pool:
        for depth in depth_frames:
            if count == n:
                raise ValueError(f"more depth frames than the {n} joint rows")
            depth = np.asarray(depth)
            if depth.dtype != np.uint16 or depth.shape != NYU_DEPTH_SHAPE[:2]:
                raise ValueError(f"depth frame {count} must be (480, 640) uint16, got {depth.dtype} "
                                 f"{depth.shape}")
            path = out_dir / nyu_depth_name(1, count)
            pending.append(pool.submit(encode, path, encode_nyu_depth(depth)))
            while len(pending) > 2 * writers or pending[0].done():   # a few frames in flight at most
                pending.popleft().result()
                if not pending:
                    break
            count += 1
        while pending:
            pending.popleft().result()
    if count != n:
        raise ValueError(f"{count} depth frames for {n} joint rows")
    return out_dir


@contextmanager
def _whole(path: Path) -> Iterator[BinaryIO]:
    """A file written under a temporary name beside ``path`` and renamed to it when complete: a
    reader sees the whole file or none."""
    part = path.with_name(f".{path.name}.part")
    try:
        with open(part, "wb") as f:
            yield f
        os.replace(part, path)
    finally:
        part.unlink(missing_ok=True)


def _load_joints(path: Path, view: int) -> np.ndarray:
    """(N, 36, 3) float64 joints of ``view`` from joint_data.mat, our frame (y down), mm."""
    require_file(path, "NYU joint_data.mat")
    try:
        shapes = {name: shape for name, shape, _ in scipy.io.whosmat(path)}
        mat = scipy.io.loadmat(path, variable_names=("joint_xyz",))
    except _MAT_ERRORS as e:
        raise DatasetFormatError(path, f"not a readable MATLAB file ({type(e).__name__}: {e})") from None
    if "joint_xyz" not in mat:
        raise DatasetFormatError(path, f"has no joint_xyz (variables: {', '.join(sorted(shapes)) or 'none'})")
    xyz = mat["joint_xyz"]
    if not np.issubdtype(xyz.dtype, np.number) or xyz.ndim != 4 or xyz.shape[2:] != (_N_NATIVE, 3):
        raise DatasetFormatError(path, f"joint_xyz is {xyz.dtype} {xyz.shape}; expected numbers "
                                       f"(cameras, N, {_N_NATIVE}, 3)")
    if "joint_uvd" in shapes and tuple(shapes["joint_uvd"]) != xyz.shape:
        raise DatasetFormatError(path, f"joint_uvd has shape {tuple(shapes['joint_uvd'])} but "
                                       f"joint_xyz {xyz.shape}")
    if xyz.shape[0] < view:
        raise DatasetFormatError(path, f"joint_xyz has {xyz.shape[0]} camera(s); view {view} asked for")
    joints = xyz[view - 1].astype(np.float64)
    bad = ~np.isfinite(joints) | (np.abs(joints) > _MAX_JOINT_MM)
    if bad.any():
        frame = int(np.argwhere(bad.any(axis=(1, 2)))[0, 0])
        raise DatasetFormatError(path, f"joint_xyz of view {view} has non-finite or absurd values "
                                       f"(beyond ±{_MAX_JOINT_MM:.0f} mm), first in row {frame}")
    return _flip_y(joints)


#: Larger joint coordinates (mm) than any depth camera sees mark a damaged joint_data.mat
#: (they would also overflow float32).
_MAX_JOINT_MM = 1e6


class NyuSource(IndexedSource):
    """Frames of one NYU split and camera, with labels.

    ``Frame.native_joints_mm`` is (36, 3) float32 in our camera frame (y down), mm, layout
    ``"nyu36"``; ``Frame.joints_mm`` the 21 joints mapped as in the module docstring.
    ``extras["subject"]`` (1 or 2) is set for the full test split (8252 rows).

    Raises (at open):
        SourceError: unknown split or view.
        DatasetNotFoundError: missing root, split directory or joint_data.mat.
        DatasetFormatError: unreadable joint_data.mat, wrong array shapes, PNG count or
            numbering that does not match the joint rows, or a bad first frame.
    """

    name = "replay:nyu"
    fps: float | None = NOMINAL_FPS
    #: NYU's subjects show their right hand (the labels' chirality: +0.99 over the test set;
    #: the bundled clip is rendered as a right hand too).
    hand = "right"
    notice: str | None = None

    def __init__(self, root: str | Path, split: str = "test", view: int = 1, *,
                 intrinsics: Intrinsics = NYU_KINECT) -> None:
        if split not in NYU_SPLITS:
            raise SourceError(f"replay:nyu: split must be one of {', '.join(NYU_SPLITS)}, got {split!r}")
        if view not in NYU_VIEWS:
            raise SourceError(f"replay:nyu: view must be 1, 2 or 3, got {view!r}")
        if intrinsics.shape != NYU_DEPTH_SHAPE[:2]:
            raise SourceError(f"replay:nyu: frames are 640x480, intrinsics say "
                              f"{intrinsics.width}x{intrinsics.height}")
        self.root = require_dir(Path(root), "NYU dataset root")
        self.split_dir = require_dir(self.root / split, f"NYU {split} split directory")
        self.split, self.view, self.intrinsics = split, view, intrinsics
        mat_path = self.split_dir / JOINT_FILE
        native = _load_joints(mat_path, view)
        # The wrist midpoint is taken in float64, then everything is stored as float32.
        self._native = native.astype(np.float32)
        self._joints = NYU36.to_hhpe21(native).astype(np.float32)
        self._check_pngs(mat_path)
        self.read(0)

    def _check_pngs(self, mat_path: Path) -> None:
        n = len(self._native)
        pattern = re.compile(rf"depth_{self.view}_(\d{{7}})\.png")
        numbers = {int(m.group(1)) for e in os.scandir(self.split_dir) if (m := pattern.fullmatch(e.name))}
        if n == 0:
            raise DatasetFormatError(mat_path, "joint_xyz has no rows")
        if numbers != set(range(1, n + 1)):
            missing = sorted(set(range(1, n + 1)) - numbers)
            detail = (f"first missing: {nyu_depth_name(self.view, missing[0] - 1)}" if missing
                      else f"extra: {nyu_depth_name(self.view, max(numbers) - 1)}")
            raise DatasetFormatError(mat_path, f"has {n} joint rows but {self.split_dir} holds "
                                               f"{len(numbers)} depth_{self.view}_*.png ({detail})")

    def __len__(self) -> int:
        return len(self._native)

    def read(self, index: int) -> Frame:
        """Frame ``index``; raises ``IndexError``, or a dataset error naming the PNG."""
        i = check_index(self.name, index, len(self))
        path = self.split_dir / nyu_depth_name(self.view, i)
        img = read_png(path, shape=NYU_DEPTH_SHAPE, dtype=np.uint8, what="NYU depth PNG")
        extras = {}
        if self.split == "test" and len(self) == NYU_TEST_ROWS:
            extras["subject"] = 1 if i < NYU_TEST_SUBJECT2_FIRST_ROW else 2
        return dataset_frame(source=self.name, intrinsics=self.intrinsics, depth_mm=decode_nyu_depth(img),
                             index=i, native_joints_mm=self._native[i], layout=NYU36,
                             joints_mm=self._joints[i], path=path, extras=extras)


def plays_bundled_clip(spec: SourceSpec) -> bool:
    """Whether ``replay:nyu`` with ``spec`` plays hhpe's bundled clip: no PATH and no ``$HHPE_NYU_ROOT``."""
    return spec.scheme == "replay:nyu" and not (spec.path or os.environ.get(NYU_ROOT_ENV))


@register_source("replay:nyu")
def open_nyu(spec: SourceSpec) -> NyuSource:
    """``replay:nyu[:PATH][?split=test|train&view=1|2|3]``.

    The root is PATH, else ``$HHPE_NYU_ROOT``, else hhpe's bundled synthetic clip (test split
    only), which sets the source's ``notice``.
    """
    spec.check_options({"split", "view"})
    split = spec.option("split", "test") or "test"
    view = spec.int_option("view", 1)
    if not plays_bundled_clip(spec):
        return NyuSource(spec.path or os.environ[NYU_ROOT_ENV], split, view)
    if split != "test":
        raise SourceError(f"{spec.uri}: the bundled clip has only the test split; give a PATH or "
                          f"{NYU_ROOT_ENV} for split={split}")
    if view != 1:
        raise SourceError(f"{spec.uri}: the bundled clip has only view 1; give a PATH or {NYU_ROOT_ENV} "
                          f"for view={view}")
    from hhpe.replay.bundled import open_clip  # lazy: only needed without a dataset

    source = open_clip()
    source.notice = (f"replay:nyu: no dataset given (PATH or {NYU_ROOT_ENV}): playing hhpe's bundled "
                     f"synthetic clip, {len(source)} frames, from {source.root}")
    return source
