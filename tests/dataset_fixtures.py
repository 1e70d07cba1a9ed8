"""Tiny dataset fixtures written in the datasets' exact on-disk formats (see DATASETS.md).

Written by hand with numpy, OpenCV, scipy.io.savemat and struct, independently of the readers
in hhpe.replay, so the tests check the readers against the formats rather than against
themselves (hhpe's own recording format aside: its writer is part of the format). Every writer
takes the values exactly as they lie on disk (NYU's y up, MSRA's negative z) and leaves the
conversions to the tests.
"""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

# -- generic ----------------------------------------------------------------------------------


def small_depth(shape: tuple[int, int], seed: int, *, high: int = 5000) -> np.ndarray:
    """(H, W) uint16 of zeros with a small random patch (quick to encode), mm."""
    rng = np.random.default_rng(seed)
    depth = np.zeros(shape, dtype=np.uint16)
    h, w = shape
    top, left = rng.integers(0, h - 20), rng.integers(0, w - 30)
    depth[top:top + 20, left:left + 30] = rng.integers(1, high, (20, 30))
    # Values that need both bytes (NYU's G and B channels), and the extremes.
    depth[0, :4] = (1, 255, 256, 65535)
    return depth


def write_png(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img), path
    return path


def corrupt_file(path: Path) -> None:
    """Flip bytes in the middle of a file (a PNG's CRC then fails)."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])
    path.write_bytes(bytes(data))


def truncate_file(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@contextlib.contextmanager
def expect_error(exc_type: type[BaseException], path: Path | str, *words: str) -> Iterator[None]:
    """The block raises ``exc_type`` whose message names ``path`` and contains ``words``."""
    with pytest.raises(exc_type) as info:
        yield
    message = str(info.value)
    assert str(path) in message, message
    for word in words:
        assert word in message, message


# -- NYU --------------------------------------------------------------------------------------

NYU_NAMES = [f"{f}_{k}" for f in ("F1", "F2", "F3", "F4", "TH")
             for k in ("KNU3_A", "KNU3_B", "KNU2_A", "KNU2_B", "KNU1_A", "KNU1_B")] + \
            [f"PALM_{i}" for i in range(1, 7)]


def nyu_png(path: Path, depth_mm: np.ndarray, *, red: int = 77) -> Path:
    """NYU depth PNG: 3 channels, depth = (G << 8) | B; R gets junk the reader must ignore."""
    bgr = np.empty((*depth_mm.shape, 3), dtype=np.uint8)
    bgr[..., 0] = (depth_mm & 0xFF).astype(np.uint8)   # B: low byte
    bgr[..., 1] = (depth_mm >> 8).astype(np.uint8)     # G: high byte
    bgr[..., 2] = red
    return write_png(path, bgr)


def write_nyu(root: Path, split: str, depth_by_view: Sequence[np.ndarray], xyz: np.ndarray,
              uvd: np.ndarray | None = None) -> Path:
    """One NYU split: ``depth_by_view[c]`` (N, 480, 640) uint16 for camera c + 1, and
    joint_data.mat with ``joint_xyz`` = ``xyz`` (C, N, 36, 3), y up, as stored."""
    split_dir = root / split
    split_dir.mkdir(parents=True, exist_ok=True)
    for c, frames in enumerate(depth_by_view):
        for i, depth in enumerate(frames):
            nyu_png(split_dir / f"depth_{c + 1}_{i + 1:07d}.png", depth)
    names = np.empty((1, 36), dtype=object)
    names[0, :] = NYU_NAMES
    scipy.io.savemat(split_dir / "joint_data.mat", {
        "joint_xyz": xyz,
        "joint_uvd": np.zeros_like(xyz) if uvd is None else uvd,
        "joint_names": names,
    })
    return split_dir


def nyu_xyz(cameras: int, n: int, seed: int = 0) -> np.ndarray:
    """(C, N, 36, 3) float64 NYU-style joints, y up, z in front of the camera, mm."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-150, 150, (cameras, n, 36, 3))
    xyz[..., 2] = rng.uniform(400, 900, (cameras, n, 36))
    return xyz


# -- ICVL -------------------------------------------------------------------------------------

def icvl_line(rel: str, uvd: np.ndarray) -> str:
    return rel + " " + " ".join(repr(float(v)) for v in np.asarray(uvd).reshape(-1)) + "\n"


def write_icvl(root: Path, split: str, label_files: dict[str, Sequence[tuple[str, np.ndarray, np.ndarray]]],
               *, trailing: str = "") -> None:
    """ICVL split: per label file name, rows of (path relative to Depth/, (240, 320) uint16 depth,
    (16, 3) uvd). ``trailing`` is appended to each label file (blank lines)."""
    folder = root / ("Testing" if split == "test" else "Training")
    for name, rows in label_files.items():
        text = "".join(icvl_line(rel, uvd) for rel, _, uvd in rows)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text + trailing)
        for rel, depth, _ in rows:
            write_png(folder / "Depth" / rel, depth)


def icvl_uvd(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, 320, 16), rng.uniform(0, 240, 16), rng.uniform(300, 600, 16)], axis=1)


# -- MSRA -------------------------------------------------------------------------------------

def msra_bin(path: Path, box: np.ndarray, *, left: int, top: int, width: int = 320, height: int = 240,
             header: tuple[int, ...] | None = None) -> Path:
    """MSRA .bin: 6 little-endian uint32 (width, height, left, top, right, bottom), then the
    box's float32 depths row-major."""
    box = np.asarray(box, dtype="<f4")
    h, w = box.shape
    if header is None:
        header = (width, height, left, top, left + w, top + h)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(struct.pack("<6I", *header) + box.tobytes())
    return path


def write_msra_sequence(folder: Path, boxes: Sequence[tuple[int, int, np.ndarray]], stored_joints: np.ndarray,
                        *, count: int | None = None) -> None:
    """A gesture folder: ``boxes`` of (left, top, float32 box) and joint.txt with
    ``stored_joints`` (N, 21, 3) exactly as MSRA stores them (y up, z negative); ``count`` overrides N."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, (left, top, box) in enumerate(boxes):
        msra_bin(folder / f"{i:06d}_depth.bin", box, left=left, top=top)
    n = len(stored_joints) if count is None else count
    lines = [f"{n}\n"] + [" ".join(f"{v:.6f}" for v in row.reshape(-1)) + "\n" for row in stored_joints]
    (folder / "joint.txt").write_text("".join(lines))


def msra_stored_joints(n: int, seed: int) -> np.ndarray:
    """(N, 21, 3) joints as MSRA stores them: y up, z negative, mm (values exact in %.6f)."""
    rng = np.random.default_rng(seed)
    j = np.round(rng.uniform(-120, 120, (n, 21, 3)), 3)
    j[..., 2] = -np.round(rng.uniform(250, 500, (n, 21)), 3)
    return j


# -- one tiny dataset per replay reader (the reader contract and the fuzz tests) ---------------

#: replay:png's camera, the SR305's (tests/test_png.py): the URI options of a tiny PNG folder.
PNG_CAMERA = "unit_mm=1&fx=476.007&fy=476.007&cx=313.683&cy=242.755"


def tiny_nyu(root: Path, n: int = 3) -> tuple[str, list[Path]]:
    """An NYU test split of ``n`` frames: (URI, the frames' files in frame order)."""
    split = write_nyu(root, "test", [np.stack([small_depth((480, 640), i) for i in range(n)])], nyu_xyz(1, n))
    return f"replay:nyu:{root}", [split / f"depth_1_{i + 1:07d}.png" for i in range(n)]


def tiny_icvl(root: Path, n: int = 3) -> tuple[str, list[Path]]:
    """An ICVL test split of ``n`` frames in two label files (``n - 1`` and 1)."""
    rows = [(f"test_seq_{1 + (k == n - 1)}/image_{k:04d}.png", small_depth((240, 320), k), icvl_uvd(k))
            for k in range(n)]
    write_icvl(root, "test", {"test_seq_1.txt": rows[:-1], "test_seq_2.txt": rows[-1:]})
    return f"replay:icvl:{root}", [root / "Testing" / "Depth" / rel for rel, _, _ in rows]


def tiny_msra(root: Path, n: int = 3) -> tuple[str, list[Path]]:
    """One MSRA subject and gesture of ``n`` frames."""
    rng = np.random.default_rng(0)
    boxes = [(10, 20, rng.uniform(200, 600, (12, 17)).astype(np.float32)) for _ in range(n)]
    folder = root / "P0" / "1"
    write_msra_sequence(folder, boxes, msra_stored_joints(n, 0))
    return f"replay:msra:{root}", [folder / f"{k:06d}_depth.bin" for k in range(n)]


def tiny_recording(root: Path, n: int = 3) -> tuple[str, list[Path]]:
    """An hhpe recording of ``n`` 160x120 labelled frames (written by hhpe's writer: the format's own)."""
    from hhpe.models.camera import Intrinsics
    from hhpe.replay.frame import Frame
    from hhpe.replay.recording import RecordingWriter, depth_file

    k = Intrinsics(fx=200.0, fy=200.0, cx=80.0, cy=60.0, width=160, height=120)
    with RecordingWriter(root / "rec", intrinsics=k, fps=30.0, device={"name": "tiny"}) as w:
        for i in range(n):
            w.write(Frame(depth_mm=small_depth(k.shape, i), intrinsics=k, capture_ns=33_000_000 * i, source="tiny",
                          index=i, joints_mm=np.full((21, 3), 100.0 + i, dtype=np.float32)))
    return f"replay:{root / 'rec'}", [root / "rec" / depth_file(i) for i in range(n)]


def tiny_png(root: Path, n: int = 3) -> tuple[str, list[Path]]:
    """A replay:png folder of ``n`` 8x6 16-bit PNGs named 0.png, 1.png, ..."""
    paths = [write_png(root / f"{k}.png", ((np.arange(48).reshape(6, 8) * 997 + 131 * k) % 65536).astype(np.uint16))
             for k in range(n)]
    return f"replay:png:{root}?{PNG_CAMERA}", paths


#: Each replay reader's tiny dataset, by the name the tests parametrise with.
TINY_DATASETS = {"nyu": tiny_nyu, "icvl": tiny_icvl, "msra": tiny_msra, "recording": tiny_recording,
                 "png": tiny_png}
