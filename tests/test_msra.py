"""MSRA 2015 reader and the replay:msra source, against fixtures in MSRA's exact format."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from dataset_fixtures import expect_error, msra_bin, msra_stored_joints, write_msra_sequence

from hhpe.models.camera import MSRA_CAMERA
from hhpe.models.hand import Joint
from hhpe.replay import DatasetFormatError, DatasetNotFoundError, SourceError, open_source
from hhpe.replay.msra import MsraSource


def _boxes(n: int, seed: int) -> list[tuple[int, int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(int(rng.integers(0, 200)), int(rng.integers(0, 150)),
             rng.uniform(200, 600, (int(rng.integers(5, 40)), int(rng.integers(5, 60)))).astype(np.float32))
            for _ in range(n)]


def _expected_depth(left: int, top: int, box: np.ndarray) -> np.ndarray:
    depth = np.zeros((240, 320), dtype=np.uint16)
    h, w = box.shape
    depth[top:top + h, left:left + w] = np.floor(box.astype(np.float64) + 0.5)  # values here never tie
    return depth


@pytest.fixture
def dataset(tmp_path: Path):
    """P0 with gestures 1 and IP (2 frames each), P2 with T (3 frames)."""
    seqs = {}
    for k, (subject, gesture, n) in enumerate([("P0", "IP", 2), ("P0", "1", 2), ("P2", "T", 3)]):
        boxes, joints = _boxes(n, k), msra_stored_joints(n, k)
        write_msra_sequence(tmp_path / subject / gesture, boxes, joints)
        seqs[subject, gesture] = (boxes, joints)
    return tmp_path, seqs


def test_decodes_depth_and_joints(dataset):
    root, seqs = dataset
    src = MsraSource(root)
    assert len(src) == 7 and src.notice is None
    # Subject-major, gestures in the dataset's order (1 … 9, I, IP, …, T, …).
    order = [("P0", "1", 0), ("P0", "1", 1), ("P0", "IP", 0), ("P0", "IP", 1),
             ("P2", "T", 0), ("P2", "T", 1), ("P2", "T", 2)]
    for i, (subject, gesture, k) in enumerate(order):
        f = src[i]
        boxes, stored = seqs[subject, gesture]
        assert f.extras == {"subject": subject, "gesture": gesture}
        assert f.label == str(root / subject / gesture / f"{k:06d}_depth.bin")
        np.testing.assert_array_equal(f.depth_mm, _expected_depth(*boxes[k]))
        assert f.intrinsics == MSRA_CAMERA and f.capture_ns == i * 33_333_333
        native = (stored[k] * [1, -1, -1]).astype(np.float32)  # y up → down, z negative → forward
        np.testing.assert_array_equal(f.native_joints_mm, native)
        assert (f.native_joints_mm[:, 2] > 0).all() and f.native_layout == "msra21"
        j = f.joints_mm
        # wrist; index mcp..tip (1..4); middle (5..8); ring (9..12); little (13..16); thumb (17..20).
        for ours, m in [(Joint.WRIST, 0), (Joint.INDEX_MCP, 1), (Joint.INDEX_TIP, 4), (Joint.MIDDLE_PIP, 6),
                        (Joint.RING_DIP, 11), (Joint.PINKY_MCP, 13), (Joint.PINKY_TIP, 16),
                        (Joint.THUMB_CMC, 17), (Joint.THUMB_MCP, 18), (Joint.THUMB_IP, 19),
                        (Joint.THUMB_TIP, 20)]:
            np.testing.assert_array_equal(j[ours], native[m])
        assert sorted(map(tuple, j.tolist())) == sorted(map(tuple, native.tolist()))


def test_depth_conversion_rounds_clips_and_zeroes_non_finite(tmp_path):
    box = np.array([[512.4, 512.6, -3.0], [70000.0, np.nan, np.inf], [-np.inf, 0.0, 65535.0]], np.float32)
    write_msra_sequence(tmp_path / "P1" / "Y", [(317, 237, box)], msra_stored_joints(1, 0))
    d = MsraSource(tmp_path)[0].depth_mm
    np.testing.assert_array_equal(d[237:240, 317:320], [[512, 513, 0], [65535, 0, 0], [0, 0, 65535]])
    assert d.sum(dtype=np.int64) == 512 + 513 + 2 * 65535


def test_options(dataset):
    root, _ = dataset
    src = open_source(f"replay:msra:{root}?subjects=P2")
    assert isinstance(src, MsraSource) and len(src) == 3
    # Explicit lists are read in the order given.
    src = open_source(f"replay:msra:{root}?subjects=P0&gestures=IP,1")
    assert [f.extras["gesture"] for f in src] == ["IP", "IP", "1", "1"]
    # An explicitly asked gesture must exist for every chosen subject (P0 has no T).
    with expect_error(DatasetNotFoundError, root / "P0" / "T", "not found"):
        open_source(f"replay:msra:{root}?gestures=T")


def test_option_errors(dataset, monkeypatch):
    root, _ = dataset
    with pytest.raises(SourceError, match="unknown subject P9"):
        open_source(f"replay:msra:{root}?subjects=P9")
    with pytest.raises(SourceError, match="unknown gesture X"):
        open_source(f"replay:msra:{root}?gestures=X")
    monkeypatch.delenv("HHPE_MSRA_ROOT", raising=False)
    with pytest.raises(SourceError, match="HHPE_MSRA_ROOT"):
        open_source("replay:msra")
    with expect_error(DatasetNotFoundError, root / "P5", "not found"):
        MsraSource(root, subjects=["P5"])


# -- broken input --------------------------------------------------------------------------------

def test_missing_root_and_subjects(tmp_path):
    with expect_error(DatasetNotFoundError, tmp_path, "no MSRA subject folder"):
        MsraSource(tmp_path)
    (tmp_path / "P3" / "1").mkdir(parents=True)
    with expect_error(DatasetNotFoundError, tmp_path / "P3" / "1" / "joint.txt", "not found"):
        MsraSource(tmp_path)


@pytest.mark.parametrize("header_fix, words", [
    (lambda h: (640, 480, *h[2:]), ("640x480", "expected 320x240")),
    (lambda h: (*h[:4], 321, h[5]), ("right=321", "not inside")),
    (lambda h: (h[0], h[1], h[4] + 1, *h[3:]), ("not inside",)),
])
def test_bad_header(dataset, header_fix, words):
    root, seqs = dataset
    left, top, box = seqs["P0", "1"][0][1]
    header = (320, 240, left, top, left + box.shape[1], top + box.shape[0])
    path = msra_bin(root / "P0" / "1" / "000001_depth.bin", box, left=left, top=top,
                    header=header_fix(header))
    src = MsraSource(root)
    with expect_error(DatasetFormatError, path, *words):
        src.read(1)


def test_a_bin_with_trailing_bytes(dataset):   # truncated ones: test_reader_contract.py
    root, _ = dataset
    path = root / "P2" / "T" / "000002_depth.bin"
    path.write_bytes(path.read_bytes() + struct.pack("<f", 1.0))
    src = MsraSource(root)
    with expect_error(DatasetFormatError, path, "trailing bytes"):
        src.read(6)


def test_counts_must_match(dataset):
    root, seqs = dataset
    folder = root / "P0" / "IP"
    boxes, joints = seqs["P0", "IP"]
    label = folder / "joint.txt"
    write_msra_sequence(folder, boxes, joints, count=3)
    with expect_error(DatasetFormatError, label, "line 1 says 3 frames but 2 joint lines follow"):
        MsraSource(root)
    write_msra_sequence(folder, boxes, joints)
    (folder / "000001_depth.bin").unlink()
    with expect_error(DatasetFormatError, label, "says 2 frames", "holds 1", "000001_depth.bin"):
        MsraSource(root)
    write_msra_sequence(folder, [*boxes, boxes[0]], joints)
    with expect_error(DatasetFormatError, label, "holds 3", "extra: 000002_depth.bin"):
        MsraSource(root)


@pytest.mark.parametrize("text, words", [
    ("", ("empty",)),
    ("two\n", ("line 1", "'two' is not a frame count")),
    ("1\n" + "1.0 " * 62 + "\n", ("line 2", "expected 63 fields, found 62")),
    ("1\n" + "1.0 " * 62 + "x\n", ("line 2", "'x' is not a number")),
])
def test_malformed_joint_txt(tmp_path, text, words):
    folder = tmp_path / "P0" / "1"
    write_msra_sequence(folder, _boxes(1, 0), msra_stored_joints(1, 0))
    (folder / "joint.txt").write_text(text)
    with expect_error(DatasetFormatError, folder / "joint.txt", *words):
        MsraSource(tmp_path)
