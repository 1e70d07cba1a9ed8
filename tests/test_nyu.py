"""NYU reader, writer and the replay:nyu source, against fixtures in NYU's exact format."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from dataset_fixtures import (
    expect_error,
    nyu_xyz,
    small_depth,
    truncate_file,
    write_nyu,
)

from hhpe.models.camera import NYU_KINECT
from hhpe.models.hand import POSE_DIM, Joint, forward_kinematics
from hhpe.replay import DatasetFormatError, DatasetNotFoundError, SourceError, nyu, open_source
from hhpe.replay.nyu import NYU_EVAL_JOINT_NAMES, NYU_EVAL_JOINTS, NyuSource, hhpe21_to_nyu36, write_nyu_split

SHAPE = (480, 640)


def _depths(n: int, seed: int) -> np.ndarray:
    return np.stack([small_depth(SHAPE, seed + i) for i in range(n)])


@pytest.fixture
def clip(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    """A 3-frame, one-camera test split: (root, depth (3, 480, 640), xyz as stored (1, 3, 36, 3))."""
    depth = _depths(3, 0)
    xyz = nyu_xyz(1, 3)
    write_nyu(tmp_path, "test", [depth], xyz)
    return tmp_path, depth, xyz


def test_decodes_depth_and_joints_exactly(clip):
    root, depth, xyz = clip
    src = NyuSource(root)
    assert len(src) == 3 and src.fps == 30.0 and src.notice is None
    for i in range(3):
        f = src[i]
        np.testing.assert_array_equal(f.depth_mm, depth[i])   # (G << 8) | B, R ignored
        assert f.depth_mm.dtype == np.uint16 and f.intrinsics == NYU_KINECT
        expected = (xyz[0, i] * [1, -1, 1]).astype(np.float32)  # y up → y down
        np.testing.assert_array_equal(f.native_joints_mm, expected)
        assert f.native_joints_mm.dtype == np.float32 and f.native_layout == "nyu36"
        j = f.joints_mm
        # F1 = pinky (0..5), F2 ring, F3 middle, F4 index (18..23), TH thumb (24..29).
        for ours, native in [(Joint.PINKY_TIP, 0), (Joint.PINKY_DIP, 1), (Joint.PINKY_PIP, 3),
                             (Joint.PINKY_MCP, 4), (Joint.RING_TIP, 6), (Joint.MIDDLE_PIP, 15),
                             (Joint.INDEX_MCP, 22), (Joint.INDEX_TIP, 18), (Joint.THUMB_TIP, 24),
                             (Joint.THUMB_IP, 25), (Joint.THUMB_MCP, 27), (Joint.THUMB_CMC, 28)]:
            np.testing.assert_array_equal(j[ours], expected[native])
        np.testing.assert_allclose(j[Joint.WRIST], (expected[30] + expected[31]) / 2, rtol=1e-6)
        assert f.capture_ns == i * 33_333_333 and f.index == i
        assert f.label == str(root / "test" / f"depth_1_{i + 1:07d}.png")
        assert "subject" not in f.extras


def test_three_camera_layout_picks_the_view(tmp_path):
    depth = [_depths(2, 10 * c) for c in range(3)]
    xyz = nyu_xyz(3, 2, seed=4)
    write_nyu(tmp_path, "train", depth, xyz)
    for view in (1, 2, 3):
        src = NyuSource(tmp_path, "train", view)
        f = src[1]
        np.testing.assert_array_equal(f.depth_mm, depth[view - 1][1])
        np.testing.assert_array_equal(f.native_joints_mm, (xyz[view - 1, 1] * [1, -1, 1]).astype(np.float32))


def test_subject_split_of_the_full_test_set(clip, monkeypatch):
    root, _, _ = clip
    # The real split has 8252 rows; the rule is the same at any size.
    monkeypatch.setattr(nyu, "NYU_TEST_ROWS", 3)
    monkeypatch.setattr(nyu, "NYU_TEST_SUBJECT2_FIRST_ROW", 2)
    assert [f.extras["subject"] for f in NyuSource(root)] == [1, 1, 2]


def _hand_joints(n: int) -> np.ndarray:
    pose = np.zeros((n, POSE_DIM))
    pose[:, 0] = 1.0
    pose[:, 4:7] = np.stack([np.linspace(-40, 40, n), np.linspace(-20, 30, n), np.linspace(450, 650, n)], 1)
    pose[:, 7:] = np.linspace(0.0, 0.3, n)[:, None]
    return forward_kinematics(pose)


def test_writer_files_follow_the_format(tmp_path):
    joints = _hand_joints(2)
    depth = _depths(2, 3)
    out = write_nyu_split(tmp_path, "test", iter(depth), joints)
    assert out == tmp_path / "test"
    bgr = cv2.imread(str(out / "depth_1_0000002.png"), cv2.IMREAD_UNCHANGED)
    assert bgr.shape == (480, 640, 3) and bgr.dtype == np.uint8
    assert (bgr[..., 2] == 0).all()
    np.testing.assert_array_equal(bgr[..., 1].astype(np.uint16) * 256 + bgr[..., 0], depth[1])
    mat = scipy.io.loadmat(out / "joint_data.mat")
    assert mat["joint_xyz"].shape == (1, 2, 36, 3) and mat["joint_uvd"].shape == (1, 2, 36, 3)
    assert [str(n[0]) for n in mat["joint_names"][0]][:2] == ["F1_KNU3_A", "F1_KNU3_B"]
    xyz = mat["joint_xyz"][0]
    np.testing.assert_allclose(xyz[:, 24], joints[:, Joint.THUMB_TIP] * [1, -1, 1])  # stored y up
    uvd = mat["joint_uvd"][0]
    cam = xyz * [1, -1, 1]
    np.testing.assert_allclose(uvd[..., 0], 588.03 * cam[..., 0] / cam[..., 2] + 320)
    np.testing.assert_allclose(uvd[..., 1], 587.07 * cam[..., 1] / cam[..., 2] + 240)
    np.testing.assert_allclose(uvd[..., 2], cam[..., 2])


def test_writer_convention_for_the_extra_points():
    j = _hand_joints(1)[0]
    p = hhpe21_to_nyu36(j)
    # Index finger = F4 (18..23).
    np.testing.assert_allclose(p[20], (j[Joint.INDEX_DIP] + j[Joint.INDEX_PIP]) / 2)
    np.testing.assert_allclose(p[23], j[Joint.INDEX_MCP] + 0.25 * (j[Joint.WRIST] - j[Joint.INDEX_MCP]))
    radial = j[Joint.INDEX_MCP] - j[Joint.PINKY_MCP]
    radial /= np.linalg.norm(radial)
    np.testing.assert_allclose(p[30], j[Joint.WRIST] + 22 * radial)
    np.testing.assert_allclose(p[31], j[Joint.WRIST] - 22 * radial)
    np.testing.assert_allclose(p[32], j[[0, 2, 3, 4, 5]].mean(0))
    np.testing.assert_allclose(p[33:36], j[[Joint.MIDDLE_MCP, Joint.INDEX_MCP, Joint.PINKY_MCP]])


def test_writer_reader_round_trip(tmp_path):
    joints = _hand_joints(3)
    depth = _depths(3, 7)
    write_nyu_split(tmp_path, "test", list(depth), joints)
    src = NyuSource(tmp_path)
    for i, f in enumerate(src):
        np.testing.assert_array_equal(f.depth_mm, depth[i])
        np.testing.assert_array_equal(f.joints_mm[1:], joints[i, 1:].astype(np.float32))
        # Mean of PALM_1 and PALM_2 = wrist ± 22 mm: the wrist, up to float rounding.
        np.testing.assert_allclose(f.joints_mm[0], joints[i, 0].astype(np.float32), rtol=1e-6)


def test_writer_refuses_bad_input(tmp_path):
    joints = _hand_joints(2)
    with pytest.raises(ValueError, match="2 joint rows"):
        write_nyu_split(tmp_path / "a", "test", _depths(1, 0), joints)
    with pytest.raises(ValueError, match="more depth frames"):
        write_nyu_split(tmp_path / "b", "test", _depths(3, 0), joints)
    with pytest.raises(ValueError, match="uint16"):
        write_nyu_split(tmp_path / "c", "test", [np.zeros(SHAPE, np.float32)] * 2, joints)
    write_nyu_split(tmp_path / "d", "test", _depths(2, 0), joints)
    with pytest.raises(FileExistsError):
        write_nyu_split(tmp_path / "d", "test", _depths(2, 0), joints)


def test_eval_subset():
    assert NYU_EVAL_JOINTS == (0, 3, 6, 9, 12, 15, 18, 21, 24, 25, 27, 30, 31, 32)
    assert len(NYU_EVAL_JOINT_NAMES) == 14 and NYU_EVAL_JOINT_NAMES[0] == "pinky tip"
    assert NYU_EVAL_JOINT_NAMES[-1] == "palm"


# -- the replay:nyu source ---------------------------------------------------------------------

def test_uri_options_and_env(tmp_path, monkeypatch):
    write_nyu(tmp_path, "train", [_depths(2, 0), _depths(2, 5)], nyu_xyz(2, 2))
    src = open_source(f"replay:nyu:{tmp_path}?split=train&view=2")
    assert isinstance(src, NyuSource) and (src.split, src.view, len(src)) == ("train", 2, 2)
    assert src.notice is None
    monkeypatch.setenv("HHPE_NYU_ROOT", str(tmp_path))
    assert open_source("replay:nyu?split=train").root == tmp_path
    with pytest.raises(SourceError, match="view"):
        open_source(f"replay:nyu:{tmp_path}?view=4")
    with pytest.raises(SourceError, match="split"):
        open_source(f"replay:nyu:{tmp_path}?split=val")


def test_bundled_clip_when_no_dataset_is_given(clip, monkeypatch):
    root, _, _ = clip
    monkeypatch.delenv("HHPE_NYU_ROOT", raising=False)
    fake = types.ModuleType("hhpe.replay.bundled")
    fake.open_clip = lambda: NyuSource(root)
    monkeypatch.setitem(sys.modules, "hhpe.replay.bundled", fake)
    src = open_source("replay:nyu")
    assert len(src) == 3
    assert src.notice.startswith("replay:nyu: no dataset given (PATH or HHPE_NYU_ROOT)")
    assert "3 frames" in src.notice and str(root) in src.notice
    with pytest.raises(SourceError, match="only the test split"):
        open_source("replay:nyu?split=train")
    with pytest.raises(SourceError, match="only view 1"):
        open_source("replay:nyu?view=2")


# -- broken input --------------------------------------------------------------------------------

def test_missing_directories_and_files(clip):
    root, _, _ = clip
    with expect_error(DatasetNotFoundError, root / "train", "not found"):
        NyuSource(root, "train")
    (root / "test" / "joint_data.mat").unlink()
    with expect_error(DatasetNotFoundError, root / "test" / "joint_data.mat", "not found"):
        NyuSource(root)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_unreadable_mat(clip, damage):
    root, _, _ = clip
    mat = root / "test" / "joint_data.mat"
    if damage == "garbage":
        mat.write_bytes(b"this is not a MATLAB file" * 10)
    elif damage == "truncated":
        truncate_file(mat, 0.3)
    else:
        mat.write_bytes(b"")
    with expect_error(DatasetFormatError, mat, "MATLAB"):
        NyuSource(root)


def test_wrong_mat_content(clip):
    root, _, xyz = clip
    mat = root / "test" / "joint_data.mat"
    scipy.io.savemat(mat, {"joint_xyz": xyz[0]})  # camera axis missing
    with expect_error(DatasetFormatError, mat, "joint_xyz", "(cameras, N, 36, 3)"):
        NyuSource(root)
    scipy.io.savemat(mat, {"joint_uvd": xyz})
    with expect_error(DatasetFormatError, mat, "no joint_xyz"):
        NyuSource(root)
    scipy.io.savemat(mat, {"joint_xyz": xyz, "joint_uvd": xyz[:, :2]})
    with expect_error(DatasetFormatError, mat, "joint_uvd"):
        NyuSource(root)
    scipy.io.savemat(mat, {"joint_xyz": xyz})
    with expect_error(DatasetFormatError, mat, "1 camera(s)"):
        NyuSource(root, view=2)
    for value in (np.nan, np.inf, 1e300):
        bad = xyz.copy()
        bad[0, 1, 7, 2] = value
        scipy.io.savemat(mat, {"joint_xyz": bad})
        with expect_error(DatasetFormatError, mat, "non-finite or absurd", "row 1"):
            NyuSource(root)


def test_rows_and_pngs_must_match(clip):
    root, _, _ = clip
    mat = root / "test" / "joint_data.mat"
    scipy.io.savemat(mat, {"joint_xyz": nyu_xyz(1, 4)})
    with expect_error(DatasetFormatError, mat, "4 joint rows", "3 depth_1", "depth_1_0000004.png"):
        NyuSource(root)
    scipy.io.savemat(mat, {"joint_xyz": nyu_xyz(1, 2)})
    with expect_error(DatasetFormatError, mat, "2 joint rows", "extra: depth_1_0000003.png"):
        NyuSource(root)
    scipy.io.savemat(mat, {"joint_xyz": nyu_xyz(1, 3)})
    (root / "test" / "depth_1_0000002.png").rename(root / "test" / "depth_1_0000009.png")
    with expect_error(DatasetFormatError, mat, "depth_1_0000002.png"):
        NyuSource(root)
