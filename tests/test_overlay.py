"""Overlay pictures: what they draw where, the PNG files, and the --overlay flags of hhpe-eval and hhpe-replay."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hhpe.models.hand import FINGER_NAMES, JOINT_FINGER, Joint
from hhpe.pipeline.cli.eval import eval_main
from hhpe.pipeline.cli.replay import replay_main
from hhpe.pipeline.overlay import (
    BAND_PX,
    FINGER_BGR,
    OverlayError,
    render_overlay,
    slug,
    write_overlay,
)
from hhpe.replay.errors import HhpeError
from hhpe.replay.sources import open_source


@pytest.fixture(scope="module")
def frame():
    return open_source("synthetic:nyu?seed=3&frames=2")[0]


def _pixels(frame, joints_mm: np.ndarray) -> np.ndarray:
    """(21, 2) int u, v of the joints: the pixels of the full-frame part of the picture."""
    return np.rint(frame.intrinsics.project(joints_mm)[:, :2]).astype(int)


def _has_colour(img: np.ndarray, bgr: tuple[int, int, int]) -> bool:
    return bool(np.all(img == np.array(bgr, np.uint8), axis=-1).any())


def _has_white(img: np.ndarray) -> bool:
    """Whether some pixel is (nearly: thin lines are anti-aliased) the truth's white; the depth's
    greys are tinted (red at most 0.8 of blue), so they never are."""
    return bool(np.all(img >= 240, axis=-1).any())


def test_joints_are_drawn_in_their_fingers_colours_where_they_project(frame, tmp_path):
    img = render_overlay(frame.depth_mm, frame.intrinsics, joints_mm=frame.joints_mm, title="seed 3", status="ok")
    h, w = frame.depth_mm.shape
    assert img.shape == (h + BAND_PX, w + h, 3) and img.dtype == np.uint8
    path = write_overlay(tmp_path / "new" / "folder" / "000000.png", img)
    back = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert back is not None and back.shape == img.shape and np.array_equal(back, img)

    uv = _pixels(frame, frame.joints_mm)
    assert np.all((uv >= 0) & (uv < (w, h)))  # the hand is in view
    # A joint's dot is its finger's colour at its pixel, unless another joint's dot lies over it.
    gap = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + np.eye(21) * 1e9
    isolated = np.flatnonzero(gap.min(axis=1) > 6)
    assert Joint.THUMB_TIP in isolated and len(isolated) >= 10
    for j in isolated:
        assert tuple(img[uv[j, 1], uv[j, 0]]) == FINGER_BGR[JOINT_FINGER[j]], Joint(j).name
    # Without the estimate the same pixel is depth, not thumb.
    bare = render_overlay(frame.depth_mm, frame.intrinsics)
    u, v = uv[Joint.THUMB_TIP]
    assert tuple(bare[v, u]) != FINGER_BGR[1]
    # Every finger is in the zoom panel too, drawn at its scale.
    zoom = img[:h, w:]
    for f in range(1, len(FINGER_NAMES) + 1):
        assert np.all(zoom == np.array(FINGER_BGR[f], np.uint8), axis=-1).sum() > 50, FINGER_NAMES[f - 1]


def test_the_truth_is_drawn_white_and_the_estimate_over_it(frame):
    h, w = frame.depth_mm.shape
    only_truth = render_overlay(frame.depth_mm, frame.intrinsics, truth_mm=frame.joints_mm)[:h]
    assert not any(_has_colour(only_truth, FINGER_BGR[f]) for f in range(1, 6))
    u, v = _pixels(frame, frame.joints_mm)[Joint.MIDDLE_MCP]
    assert _has_white(only_truth[v - 3:v + 4, u - 3:u + 4])
    # An estimate 20 mm off, and its error in the picture's text line.
    off = frame.joints_mm + np.array([20.0, 0.0, 0.0], np.float32)
    both = render_overlay(frame.depth_mm, frame.intrinsics, joints_mm=off, truth_mm=frame.joints_mm)
    assert _has_white(both[:h, :w]) and _has_colour(both[:h, :w], FINGER_BGR[1])
    uo, vo = _pixels(frame, off)[Joint.THUMB_TIP]
    assert tuple(both[vo, uo]) == FINGER_BGR[1]


def test_nan_joints_draw_no_skeleton(frame):
    h, w = frame.depth_mm.shape
    nan = np.full((21, 3), np.nan, np.float32)
    img = render_overlay(frame.depth_mm, frame.intrinsics, joints_mm=nan, truth_mm=nan, status="no_hand")
    assert img.shape == (h + BAND_PX, w + h, 3)
    assert not any(_has_colour(img[:h], c) for c in FINGER_BGR[1:])
    full = img[:h, :w]    # (the zoom panel's grey caption can hit the wrist's grey)
    assert not _has_colour(full, FINGER_BGR[0]) and not _has_white(full)
    # A finger without joints is left out; the others are drawn.
    partial = frame.joints_mm.copy()
    partial[JOINT_FINGER == 1] = np.nan
    img = render_overlay(frame.depth_mm, frame.intrinsics, joints_mm=partial)
    assert not _has_colour(img[:h], FINGER_BGR[1]) and _has_colour(img[:h], FINGER_BGR[2])
    # No depth at all and no estimate: a picture still.
    empty = np.zeros_like(frame.depth_mm)
    img = render_overlay(empty, frame.intrinsics, joints_mm=nan, status="no_hand")
    assert img.shape == (h + BAND_PX, w + h, 3) and not img[:h, :w].any()


def test_unwritable_overlay_path_is_a_typed_error_naming_it(frame, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    img = render_overlay(frame.depth_mm, frame.intrinsics)
    with pytest.raises(OverlayError, match="a-file") as e:
        write_overlay(blocker / "000000.png", img)
    assert isinstance(e.value, HhpeError)


def test_slug_names_a_folder():
    assert slug("synthetic:nyu-test?frames=3") == "synthetic_nyu-test_frames_3"
    assert slug("hier_sa?skip=l1.ref1+l3.ref1") == "hier_sa_skip_l1.ref1_l3.ref1"
    assert slug("../..") == "_"


@pytest.mark.slow
def test_eval_overlay_writes_one_picture_per_frame(tmp_path, capsys):
    out = tmp_path / "overlays"
    assert eval_main(["--source", "synthetic:nyu-test?frames=3", "--variants", "hier_sa", "--overlay", str(out)]) == 0
    pictures = sorted(out.rglob("*.png"))
    folder = out / "synthetic_nyu-test_frames_3" / "hier_sa"
    # Each frame's overlay and the picture of its fit (hhpe.pipeline.fit).
    assert pictures == [folder / f"{i:06d}{kind}.png" for i in range(3) for kind in (".fit", "")]
    img = cv2.imread(str(folder / "000000.png"), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (480 + BAND_PX, 640 + 480, 3)
    assert "3 overlay and 3 fit pictures in" in capsys.readouterr().out


def test_replay_overlay_writes_pictures(tmp_path, capsys):
    out = tmp_path / "replay"
    assert replay_main(["--source", "synthetic:nyu?frames=4", "--frames", "4", "--overlay", str(out),
                        "--variant", "hier_sa", "--overlay-every", "2"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["000000.png", "000002.png"]
    assert f"wrote 2 overlay pictures (hier_sa) to {out}" in capsys.readouterr().out
    img = cv2.imread(str(out / "000002.png"), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (480 + BAND_PX, 640 + 480, 3)


@pytest.mark.parametrize("main, args", [
    (eval_main, ["--source", "synthetic:nyu-test?frames=1", "--variants", "hier_sa"]),
    (replay_main, ["--source", "synthetic:nyu?frames=1", "--variant", "hier_sa"]),
])
def test_unwritable_overlay_dir_is_one_line_and_exit_code_2(main, args, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    assert main([*args, "--overlay", str(blocker / "overlays")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ": error: " in err[0] and str(blocker) in err[0] and "Traceback" not in err[0]
