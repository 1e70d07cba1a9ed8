"""The fit measure (hhpe.pipeline.fit): the renderer's hand at a pose against depth frames of that
pose, from first principles: the truth explains its own noiseless depth, a hand 20 mm off or of the
wrong side does not; frames it cannot judge are a status; hhpe-eval on folders without labels."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_realdata import SR305, SR305_INTRINSICS, needs_sr305

from hhpe.models import hand as H
from hhpe.models.camera import NYU_KINECT
from hhpe.pipeline.cli.eval import eval_main
from hhpe.pipeline.estimator import NO_JOINTS, Estimate
from hhpe.pipeline.fit import EXPLAINED_MM, RESIDUAL_CAP_MM, FitError, FitMeasure, summarise
from hhpe.pipeline.overlay import slug
from hhpe.pipeline.segment import DepthFrameError, HandLocator
from hhpe.replay import render as R
from hhpe.replay.sampler import sample_poses

K = NYU_KINECT
#: A wrist bent 0.3 rad (palmar) and 0.1 rad (ulnar): the forearm is not straight on.
WRIST = (0.3, 0.1)


def _frames(n: int, *, side: str = "right", scale: float = 1.0, seed: int = 5):
    """``n`` noiseless frames (the ideal sensor: depth rounded to the mm, nothing else) of random
    NYU-like poses, 400-700 mm away: (pose, shape, forearm direction, depth, true joints, centre)."""
    shape = H.DEFAULT_SHAPE.with_side(side).scaled(scale)
    forearm = R.forearm_direction(*WRIST, side)
    renderer = R.Renderer(K, R.IDEAL)
    locator = HandLocator()
    out = []
    for pose in sample_poses(np.random.default_rng(seed), n, K, regime="nyu", z_range=(400, 700), shape=shape):
        r = renderer.render(pose, shape=shape, forearm_dir_hand=forearm)
        locator.reset()
        centre = locator.locate(r.depth_mm, K)
        assert centre is not None
        out.append((pose, shape, forearm, r.depth_mm, r.joints_mm.astype(np.float64), centre))
    return out


@pytest.fixture(scope="module")
def frames():
    return _frames(10)


def test_the_true_pose_explains_its_own_noiseless_depth(frames):
    fm = FitMeasure()
    fitted = []
    for pose, _, forearm, depth, joints, centre in frames:
        # With the true forearm the model is the very surface the frame was rendered from: every
        # pixel agrees and differs only by the sensor's rounding to the mm.
        f = fm.hand(depth, K, joints_mm=joints, centre_mm=centre, pose=pose, forearm_dir_hand=forearm)
        assert f.status == "ok" and f.iou > 0.999 and f.explained > 0.999, f
        assert f.depth_residual_mm <= 0.5 and f.depth_residual_both_mm <= 0.5
        both = fm.maps.observed & fm.maps.model
        assert np.nanmax(fm.maps.residual_mm[both]) <= 0.5 + 1e-3
        # With the forearm fitted to the observation (as for an estimate): nearly so.
        fitted.append(fm.hand(depth, K, joints_mm=joints, centre_mm=centre))
    iou = np.array([f.iou for f in fitted])
    assert iou.min() > 0.9 and iou.mean() > 0.95, iou
    assert min(f.explained for f in fitted) > 0.8
    assert np.median([f.depth_residual_both_mm for f in fitted]) <= 0.5


def test_a_hand_20mm_off_fits_measurably_worse(frames):
    fm = FitMeasure()
    dz = []
    for _, _, _, depth, joints, centre in frames:
        true = fm.hand(depth, K, joints_mm=joints, centre_mm=centre)
        # Sideways, 20 mm is more than a finger's width (2 × 7-10.5 mm): the fingers leave their own image.
        side = fm.hand(depth, K, joints_mm=joints + [20.0, 0.0, 0.0], centre_mm=centre)
        assert side.iou < true.iou - 0.1 and side.explained < true.explained - 0.15, (true, side)
        assert side.depth_residual_mm > true.depth_residual_mm
        # Along the view the silhouette barely changes, but the depths where both are differ by the shift.
        back = fm.hand(depth, K, joints_mm=joints + [0.0, 0.0, 20.0], centre_mm=centre)
        assert back.explained < true.explained - 0.5
        dz.append(back.depth_residual_both_mm)
    assert abs(np.mean(dz) - 20.0) < 5.0, dz


@pytest.mark.slow
def test_the_wrong_hand_fits_worse_and_the_right_scale_better(frames):
    fm = FitMeasure()
    drops = []
    for pose, _, _, depth, joints, centre in frames:
        true = fm.hand(depth, K, joints_mm=joints, centre_mm=centre, pose=pose)
        # The same pose parameters on a left hand: the mirror image through the palm plane (the
        # fingers flex the other way, the thumb stands out of the back).
        left = H.forward_kinematics(pose, H.DEFAULT_SHAPE.with_side("left"))
        wrong = fm.hand(depth, K, joints_mm=left, centre_mm=centre, pose=pose, hand="left")
        assert wrong.iou < true.iou and wrong.explained < true.explained, (true, wrong)
        drops.append(true.iou - wrong.iou)
    assert np.mean(drops) > 0.1, drops
    # A left hand's frames fit a left hand exactly: the palm volume is mirrored as the renderer's.
    for _, _, forearm, depth, joints, centre in _frames(3, side="left"):
        f = fm.hand(depth, K, joints_mm=joints, centre_mm=centre, hand="left", forearm_dir_hand=forearm)
        assert f.iou > 0.999 and f.depth_residual_both_mm <= 0.5, f
    # A big hand: the scale read off its palm joints gives the renderer's radii and palm; the model
    # hand at scale 1 on the same joints is too thin.
    for _, _, forearm, depth, joints, centre in _frames(3, scale=1.25):
        f = fm.hand(depth, K, joints_mm=joints, centre_mm=centre, forearm_dir_hand=forearm)
        assert f.iou > 0.999 and f.hand_scale == pytest.approx(1.25), f
        thin = fm.hand(depth, K, joints_mm=joints, centre_mm=centre, forearm_dir_hand=forearm, hand_scale=1.0)
        assert thin.iou < f.iou - 0.05
        # An estimate without a hand scale is drawn at the model hand's, unless told to read its palm.
        est = Estimate("ok", joints.astype(np.float32), "hier_sa", centre_mm=centre)
        assert fm.estimate(depth, K, est).hand_scale == 1.0
        assert FitMeasure(scale="palm").estimate(depth, K, est).hand_scale == pytest.approx(1.25, abs=1e-4)
    with pytest.raises(FitError, match="scale must be"):
        FitMeasure(scale="auto")


def test_frames_it_cannot_judge_are_a_status_not_an_exception(frames):
    fm = FitMeasure()
    _, _, _, depth, joints, centre = frames[0]
    ok = Estimate("ok", joints.astype(np.float32), "hier_sa", centre_mm=centre)
    assert fm.estimate(depth, K, ok).status == "ok" and fm.maps is not None
    got = fm.estimate(depth, K, Estimate("no_hand", NO_JOINTS, "hier_sa"))
    assert got.status == "no_hand" and got.iou is None and fm.maps is None
    no_pose = Estimate("no_pose", NO_JOINTS, "hybr_hier_sa", centre_mm=centre, reason="palm collapsed")
    got = fm.estimate(depth, K, no_pose)
    assert (got.status, got.reason) == ("no_pose", "palm collapsed")
    nan = joints.copy()
    nan[[3, 17]] = np.nan
    got = fm.estimate(depth, K, Estimate("ok", nan.astype(np.float32), "hier_sa", centre_mm=centre))
    assert got.status == "no_pose" and "[3, 17]" in got.reason
    assert fm.hand(depth, K, joints_mm=joints, centre_mm=None).status == "no_hand"
    assert fm.hand(depth, K, joints_mm=joints, centre_mm=[np.nan, 0, 500]).status == "no_hand"
    got = fm.hand(np.zeros_like(depth), K, joints_mm=joints, centre_mm=centre)
    assert got.status == "empty" and "no observed depth" in got.reason
    got = fm.hand(depth, K, joints_mm=joints + [5000, 0, 0], centre_mm=[5000.0, 0.0, 500.0])
    assert got.status == "empty" and "outside the image" in got.reason
    # A collapsed palm still renders (its scale clipped), and fits badly.
    flat = np.broadcast_to(joints[0], (21, 3)).copy()
    got = fm.hand(depth, K, joints_mm=flat, centre_mm=centre)
    assert got.status == "ok" and got.hand_scale == 0.5 and got.iou < 0.2
    # Wrong arguments are the caller's errors, typed.
    with pytest.raises(FitError, match=r"\(21, 3\)"):
        fm.hand(depth, K, joints_mm=joints[:20], centre_mm=centre)
    with pytest.raises(FitError, match="hand must be"):
        fm.hand(depth, K, joints_mm=joints, centre_mm=centre, hand="both")
    with pytest.raises(DepthFrameError):
        fm.hand(depth.astype(np.float32), K, joints_mm=joints, centre_mm=centre)
    s = summarise([fm.hand(depth, K, joints_mm=joints, centre_mm=centre), got,
                   fm.estimate(depth, K, Estimate("no_hand", NO_JOINTS, "hier_sa"))])
    assert s["frames_fitted"] == 2 and s["no_fit"] == {"no_hand": 1, "no_pose": 0, "empty": 0}
    assert s["per_frame"]["status"] == ["ok", "ok", "no_hand"] and s["per_frame"]["iou"][2] is None
    assert s["explained_mm"] == EXPLAINED_MM and s["residual_cap_mm"] == RESIDUAL_CAP_MM
    assert summarise([])["iou"] is None
    json.dumps(s, allow_nan=False)


def _png_folder(folder, n: int = 3) -> None:
    """A replay:png folder of ``n`` frames of a right hand, as an SR305 writes them (16-bit counts of
    1/8 mm, a camera.json sidecar), rendered with the structured-light sensor model."""
    k = SR305_INTRINSICS
    renderer = R.Renderer(k, R.KINECT)
    folder.mkdir()
    for i, pose in enumerate(sample_poses(np.random.default_rng(7), n, k, regime="nyu", z_range=(450, 650))):
        depth = renderer.render(pose, forearm_dir_hand=R.forearm_direction(*WRIST), seed=i).depth_mm
        assert cv2.imwrite(str(folder / f"{20 * i}.png"), (depth.astype(np.uint32) * 8).astype(np.uint16))
    camera = {"unit_mm": 0.125, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "hand": "right"}
    (folder / "camera.json").write_text(json.dumps(camera))


@pytest.mark.slow
def test_hhpe_eval_reports_the_fit_on_a_folder_without_labels(tmp_path, capsys):
    folder = tmp_path / "sr305-like"
    _png_folder(folder)
    out, pictures = tmp_path / "r.json", tmp_path / "pictures"
    variants = ["hier_sa", "hybr_hier_sa"]
    assert eval_main(["--source", f"replay:png:{folder}", "--variants", ",".join(variants), "--json", str(out),
                      "--overlay", str(pictures), "--per-frame"]) == 0
    printed = capsys.readouterr().out
    assert "(3 frames, no labels)" in printed and "IoU" in printed and "mean mm" not in printed
    r = json.loads(out.read_text())
    assert r["labelled"] is False and "truth_fit" not in r
    for v in variants:
        m = r["variants"][v]
        assert "mean_error_mm" not in m and m["no_hand_frames"] == 0
        fit = m["fit"]
        assert fit["frames_fitted"] == 3 and len(fit["per_frame"]["iou"]) == 3
        # The shipped networks find a rendered hand: their model covers most of it.
        assert 0.4 < fit["iou"] <= 1.0 and 0.3 < fit["explained"] <= 1.0, fit
        assert 0.0 <= fit["depth_residual_both_mm"] <= fit["depth_residual_mm"] <= RESIDUAL_CAP_MM
        written = sorted(p.name for p in (pictures / slug(f"replay:png:{folder}") / v).iterdir())
        assert written == [f"{i:06d}{kind}.png" for i in range(3) for kind in (".fit", "")]
    img = cv2.imread(str(next(pictures.rglob("000000.fit.png"))), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (360 + 30, 3 * 360, 3)
    # No labels: no joint-error curves to plot, one line saying so.
    assert eval_main(["--source", f"replay:png:{folder}", "--variants", "hier_sa", "--plot",
                      str(tmp_path / "p.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "no labelled source" in err[-1] and "Traceback" not in err[-1]


def test_hhpe_eval_reports_the_fit_beside_the_joint_errors_and_the_truths_fit(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert eval_main(["--source", "synthetic:nyu-test?frames=4", "--variants", "hier_sa", "--json", str(out)]) == 0
    assert "(truth)" in capsys.readouterr().out
    r = json.loads(out.read_text())
    m = r["variants"]["hier_sa"]
    assert r["labelled"] is True and m["mean_error_mm"] > 0 and m["fit"]["frames_fitted"] == 4
    # The ground truth explains the sensor's depth better than an estimate 7-10 mm off does.
    t = r["truth_fit"]
    assert t["frames_fitted"] == 4 and t["iou"] > 0.8 and t["iou"] > m["fit"]["iou"]
    assert t["explained"] > m["fit"]["explained"]


@pytest.mark.slow
@needs_sr305
def test_the_real_sr305_right_hand_is_explained_better_as_a_right_hand_than_as_a_left_one(tmp_path):
    """The real frames of a right hand (the data's annotations say so): every frame gets a fit, and
    the estimate made for a right hand explains more of the observed hand, and its depth better,
    than the one made for a left hand (the frame mirrored to the networks' hand and back)."""
    k = SR305_INTRINSICS
    uri = f"replay:png:{SR305 / '20210326-231615'}?unit_mm=0.125&fx={k.fx}&fy={k.fy}&cx={k.cx}&cy={k.cy}"
    fit = {}
    for hand in ("right", "left"):
        out = tmp_path / f"{hand}.json"
        assert eval_main(["--source", uri, "--variants", "hybr_hier_sa", "--hand", hand, "--json", str(out)]) == 0
        fit[hand] = json.loads(out.read_text())["variants"]["hybr_hier_sa"]["fit"]
        assert fit[hand]["frames_fitted"] == 11
    right, left = fit["right"], fit["left"]
    assert right["iou"] > 0.5, right
    assert right["explained"] > left["explained"] + 0.05 and right["depth_residual_mm"] < left["depth_residual_mm"]


def test_the_manifest_summary_of_a_source_without_labels_keeps_the_fit():
    from hhpe.pipeline.eval import summary

    fit = {"iou": 0.681234, "depth_residual_mm": 10.7531, "explained": 0.54987, "frames_fitted": 19}
    rounded = {"iou": 0.6812, "depth_residual_mm": 10.75, "explained": 0.5499, "frames_fitted": 19}
    assert summary({"no_hand_frames": 0, "fit": fit}) == {"no_hand_frames": 0, "fit": rounded}
