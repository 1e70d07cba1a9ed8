"""ICVL reader and the replay:icvl source, against fixtures in ICVL's exact format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dataset_fixtures import (
    expect_error,
    icvl_line,
    icvl_uvd,
    small_depth,
    write_icvl,
)

from hhpe.models.camera import ICVL_CAMERA
from hhpe.models.hand import Joint
from hhpe.replay import DatasetFormatError, DatasetNotFoundError, SourceError, open_source
from hhpe.replay.icvl import IcvlSource

SHAPE = (240, 320)


def _rows(seq: str, n: int, seed: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    return [(f"{seq}/image_{k:04d}.png", small_depth(SHAPE, seed + k), icvl_uvd(seed + k)) for k in range(n)]


def _backproject(uvd: np.ndarray) -> np.ndarray:
    # ICVL intrinsics of the standard tables: fx 240.99, fy 240.96, cx 160, cy 120.
    u, v, d = uvd[:, 0], uvd[:, 1], uvd[:, 2]
    return np.stack([(u - 160) * d / 240.99, (v - 120) * d / 240.96, d], axis=1)


@pytest.fixture
def test_split(tmp_path: Path):
    rows = {"test_seq_1.txt": _rows("test_seq_1", 2, 0), "test_seq_2.txt": _rows("test_seq_2", 3, 10)}
    write_icvl(tmp_path, "test", rows, trailing="\n\n")  # blank trailing lines are fine
    return tmp_path, rows["test_seq_1.txt"] + rows["test_seq_2.txt"]


def test_decodes_depth_and_joints(test_split):
    root, rows = test_split
    src = IcvlSource(root)
    assert len(src) == 5 and src.notice is None
    for i, (rel, depth, uvd) in enumerate(rows):
        f = src[i]
        np.testing.assert_array_equal(f.depth_mm, depth)
        assert f.intrinsics == ICVL_CAMERA and f.label == str(root / "Testing" / "Depth" / rel)
        native = _backproject(uvd)
        np.testing.assert_allclose(f.native_joints_mm, native, rtol=1e-6)
        assert f.native_joints_mm.dtype == np.float32 and f.native_layout == "icvl16"
        j = f.joints_mm
        # palm; thumb root, mid, tip (1..3); index (4..6); middle; ring; pinky (13..15).
        for ours, k in [(Joint.THUMB_CMC, 1), (Joint.THUMB_MCP, 2), (Joint.THUMB_TIP, 3),
                        (Joint.INDEX_MCP, 4), (Joint.INDEX_PIP, 5), (Joint.INDEX_TIP, 6),
                        (Joint.MIDDLE_MCP, 7), (Joint.RING_PIP, 11), (Joint.PINKY_TIP, 15)]:
            np.testing.assert_array_equal(j[ours], f.native_joints_mm[k])
        missing = [Joint.WRIST, Joint.THUMB_IP, Joint.INDEX_DIP, Joint.MIDDLE_DIP, Joint.RING_DIP,
                   Joint.PINKY_DIP]
        assert np.isnan(j[missing]).all()
        assert not np.isnan(np.delete(j, missing, axis=0)).any()
        assert f.extras["sequence"] == ("test_seq_1" if i < 2 else "test_seq_2")
        assert f.capture_ns == i * 33_333_333


def test_train_split_and_uri(tmp_path):
    rows = _rows("201403121135", 2, 0) + _rows("201405151126", 1, 5)
    write_icvl(tmp_path, "train", {"labels.txt": rows})
    src = open_source(f"replay:icvl:{tmp_path}?split=train")
    assert isinstance(src, IcvlSource) and len(src) == 3
    assert [f.extras["sequence"] for f in src] == ["201403121135", "201403121135", "201405151126"]
    np.testing.assert_array_equal(src[2].depth_mm, rows[2][1])


def test_uri_errors(tmp_path, monkeypatch, test_split):
    root, _ = test_split
    monkeypatch.delenv("HHPE_ICVL_ROOT", raising=False)
    with pytest.raises(SourceError, match="HHPE_ICVL_ROOT"):
        open_source("replay:icvl")
    monkeypatch.setenv("HHPE_ICVL_ROOT", str(root))
    assert len(open_source("replay:icvl")) == 5
    with pytest.raises(SourceError, match="split"):
        open_source(f"replay:icvl:{root}?split=val")


# -- broken input --------------------------------------------------------------------------------

def test_missing_directories_and_files(test_split):
    root, _ = test_split
    with expect_error(DatasetNotFoundError, root / "Training", "not found"):
        IcvlSource(root, "train")
    (root / "Testing" / "test_seq_2.txt").unlink()
    with expect_error(DatasetNotFoundError, root / "Testing" / "test_seq_2.txt", "not found"):
        IcvlSource(root)


@pytest.mark.parametrize("line, words", [
    ("test_seq_1/image_0000.png" + " 1.0" * 47 + "\n", ("line 2", "expected 49 fields, found 48")),
    ("test_seq_1/image_0000.png" + " 1.0" * 47 + " abc\n", ("line 2", "'abc' is not a number")),
    ("test_seq_1/image_0000.png" + " 1.0" * 47 + " nan\n", ("line 2", "non-finite")),
    ("\n", ("line 2 is blank",)),
])
def test_malformed_label_lines(test_split, line, words):
    root, rows = test_split
    label = root / "Testing" / "test_seq_1.txt"
    rel, _, uvd = rows[0]
    label.write_text(icvl_line(rel, uvd) + line + icvl_line(rel, uvd))
    with expect_error(DatasetFormatError, label, *words):
        IcvlSource(root)


def test_labelled_png_must_exist(test_split):
    root, _ = test_split
    (root / "Testing" / "Depth" / "test_seq_2" / "image_0001.png").unlink()
    with expect_error(DatasetFormatError, root / "Testing" / "test_seq_2.txt", "line 2",
                      "image_0001.png", "does not exist", "1 of 3"):
        IcvlSource(root)
