"""ICVL hand posture dataset (Tang et al. 2014): reader and the ``replay:icvl`` source.

On disk (see ``DATASETS.md``): the test split is ``Testing/test_seq_1.txt`` (702 frames) then
``Testing/test_seq_2.txt`` (894), with PNG paths relative to ``Testing/Depth/``; the train split
is ``Training/labels.txt`` with paths relative to ``Training/Depth/``. A label line is
``<relative png path> u1 v1 d1 … u16 v16 d16`` (pixels, mm); depth is a 320×240 single-channel
16-bit PNG in mm. Labels are back-projected with ``ICVL_CAMERA`` into our camera frame (y down).

Joint mapping to our 21 joints (the table is :data:`hhpe.replay.native.ICVL16`):

==========================  ===========================
ICVL joint                  our joint
==========================  ===========================
finger root, mid, tip       MCP, PIP, TIP
thumb root, mid, tip        THUMB_CMC, THUMB_MCP, THUMB_TIP
palm                        (none: the palm centre)
==========================  ===========================

Our wrist, the four DIPs and the thumb IP have no counterpart (NaN rows). ICVL labels sit at
bone centres rather than joint centres, so even the mapped joints are approximate.
"""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from hhpe.models.camera import ICVL_CAMERA, Intrinsics
from hhpe.replay.errors import DatasetFormatError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.native import (
    ICVL16,
    NOMINAL_FPS,
    check_index,
    dataset_frame,
    parse_rows,
    read_label_lines,
    read_png,
    require_dir,
)
from hhpe.replay.sources import IndexedSource, SourceSpec, register_source

ICVL_SPLITS = ("test", "train")
ICVL_ROOT_ENV = "HHPE_ICVL_ROOT"
#: Per split: its directory and label files (read in this order).
ICVL_LABEL_FILES = {
    "test": ("Testing", ("test_seq_1.txt", "test_seq_2.txt")),
    "train": ("Training", ("labels.txt",)),
}
_N_VALUES = 3 * ICVL16.n_native


class IcvlSource(IndexedSource):
    """Frames of one ICVL split, with labels.

    ``Frame.native_joints_mm`` is (16, 3) float32 in our camera frame (y down), mm, layout
    ``"icvl16"``; ``Frame.joints_mm`` the 21 joints with NaN rows where ICVL has no
    counterpart. ``extras["sequence"]`` names the label file's sequence (test) or the first
    folder of the PNG path (train).

    Raises (at open):
        SourceError: unknown split.
        DatasetNotFoundError: missing root, split or depth directory, or label file.
        DatasetFormatError: a malformed label line (the message names file and line), a
            labelled PNG that does not exist, or a bad first frame.
    """

    name = "replay:icvl"
    fps: float | None = NOMINAL_FPS
    #: ICVL's frames, as stored, show a left hand: its labels have a left hand's chirality (-0.92
    #: over the 1596 test labels; the images are mirror images of a right hand, or it is a left
    #: one). Played as they are and tagged ``left``, the estimator mirrors them when its
    #: networks know right hands, and its joints come out in the stored frames' coordinates.
    hand = "left"
    notice: str | None = None

    def __init__(self, root: str | Path, split: str = "test", *,
                 intrinsics: Intrinsics = ICVL_CAMERA) -> None:
        if split not in ICVL_SPLITS:
            raise SourceError(f"replay:icvl: split must be one of {', '.join(ICVL_SPLITS)}, got {split!r}")
        self.root = require_dir(Path(root), "ICVL dataset root")
        folder, label_files = ICVL_LABEL_FILES[split]
        split_dir = require_dir(self.root / folder, f"ICVL {split} directory")
        self.depth_dir = require_dir(split_dir / "Depth", f"ICVL {split} depth directory")
        self.split, self.intrinsics = split, intrinsics
        paths: list[Path] = []
        sequences: list[str] = []
        uvd: list[np.ndarray] = []
        for name in label_files:
            label_path = split_dir / name
            lines = read_label_lines(label_path, "ICVL label file")
            prefixes, values = parse_rows(label_path, lines, n_values=_N_VALUES, n_prefix=1)
            rel = [p[0] for p in prefixes]
            self._check_exist(label_path, rel)
            paths.extend(self.depth_dir / r for r in rel)
            if split == "test":
                sequences.extend([Path(name).stem] * len(rel))
            else:
                sequences.extend(Path(r).parts[0] for r in rel)
            uvd.append(values.reshape(-1, ICVL16.n_native, 3))
        self._paths = paths
        self._sequences = sequences
        self._native = intrinsics.backproject(np.concatenate(uvd)).astype(np.float32)
        self._joints = ICVL16.to_hhpe21(self._native)
        if not paths:
            raise DatasetFormatError(split_dir / label_files[0], "no labelled frames")
        self.read(0)

    def _check_exist(self, label_path: Path, rel: list[str]) -> None:
        """Every labelled PNG exists: one directory listing per folder, not a stat per file."""
        by_dir: dict[Path, list[int]] = defaultdict(list)
        for k, r in enumerate(rel):
            by_dir[(self.depth_dir / r).parent].append(k)
        missing: list[int] = []
        for folder, ks in by_dir.items():
            present = {e.name for e in os.scandir(folder)} if folder.is_dir() else set()
            missing.extend(k for k in ks if Path(rel[k]).name not in present)
        if missing:
            k = min(missing)
            raise DatasetFormatError(label_path, f"line {k + 1} names {self.depth_dir / rel[k]}, which "
                                                 f"does not exist ({len(missing)} of {len(rel)} labelled "
                                                 f"PNGs missing)")

    def __len__(self) -> int:
        return len(self._paths)

    def read(self, index: int) -> Frame:
        """Frame ``index``; raises ``IndexError``, or a dataset error naming the PNG."""
        i = check_index(self.name, index, len(self))
        path = self._paths[i]
        depth = read_png(path, shape=self.intrinsics.shape, dtype=np.uint16, what="ICVL depth PNG")
        return dataset_frame(source=self.name, intrinsics=self.intrinsics, depth_mm=depth, index=i,
                             native_joints_mm=self._native[i], layout=ICVL16, joints_mm=self._joints[i],
                             path=path, extras={"sequence": self._sequences[i]})


@register_source("replay:icvl")
def open_icvl(spec: SourceSpec) -> IcvlSource:
    """``replay:icvl:PATH[?split=test|train]``; PATH defaults to ``$HHPE_ICVL_ROOT``."""
    spec.check_options({"split"})
    root = spec.path or os.environ.get(ICVL_ROOT_ENV) or None
    if root is None:
        raise SourceError(f"{spec.uri}: give the ICVL root as replay:icvl:PATH or in {ICVL_ROOT_ENV}")
    return IcvlSource(root, spec.option("split", "test") or "test")
