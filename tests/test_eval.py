"""hhpe-eval's metrics and its command line with the shipped models."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import DEFAULT_SHAPE, forward_kinematics
from hhpe.pipeline.cli.eval import eval_main
from hhpe.pipeline.estimator import available_variants
from hhpe.pipeline.eval import hidden_joints, metrics


def _hands(n: int) -> np.ndarray:
    """``n`` copies of a left hand in the rest pose, 500 mm in front of the camera: its palm (−z of
    its hand frame) towards the camera, so the thumb curls across the view, not away from it."""
    pose = np.zeros(52)
    pose[0] = 1.0
    pose[4:7] = [0, 0, 500]
    return np.broadcast_to(forward_kinematics(pose, DEFAULT_SHAPE.with_side("left")), (n, 21, 3)).copy()


def test_metrics_on_known_errors():
    truth = _hands(3)
    pred = truth.copy()
    pred[0, :, 0] += 5.0       # every joint 5 mm off
    pred[1, :, 0] += 25.0      # every joint 25 mm off
    pred[2] = np.nan           # no hand found
    found = np.array([True, True, False])
    m = metrics(pred, truth, found, np.array([1.0, 2.0, 3.0]))
    assert m["mean_error_mm"] == 15.0
    assert m["frames_within_mm"]["10"] == 1 / 3 and m["frames_within_mm"]["30"] == 2 / 3
    assert m["joints_within_mm"]["20"] == 1 / 3
    assert len(m["per_joint_error_mm"]) == 21 and m["per_joint_error_mm"][0] == 15.0
    assert m["bone_length_error_mm"] < 1e-9  # translated skeletons keep their bones
    assert m["no_hand_frames"] == 1 and m["ms_per_frame"] == 2.0
    # Joints a dataset does not label are not scored.
    truth[:, 12] = np.nan
    m = metrics(pred, truth, found, np.ones(3))
    assert m["per_joint_error_mm"][12] is None and m["mean_error_mm"] == 15.0


def test_failure_breakdown_names_the_worst_joint_and_the_curled_finger():
    truth = _hands(4)
    pred = truth.copy()
    middle_root, middle_tip = 3, 18
    reach = truth[0, middle_tip] - truth[0, middle_root]
    pred[0, middle_tip] -= 40.0 * reach / np.linalg.norm(reach)   # middle tip 40 mm short of the true reach
    pred[1, :, 0] += 10.0                                          # 10 mm off everywhere: not failing
    pred[2, 0, 1] += 35.0                                          # the wrist 35 mm off: on no finger
    pred[3] = np.nan                                               # no hand: not broken down
    fl = metrics(pred, truth, np.array([True, True, True, False]), np.ones(4))["failures"]
    assert fl["threshold_mm"] == 30.0 and fl["frames"] == 2
    assert fl["worst_joint"] == {"wrist": 0.5, "middle_tip": 0.5}
    r = fl["reach_error_mm"]
    np.testing.assert_allclose(r["middle"]["failing"], -40.0, atol=1e-6)
    np.testing.assert_allclose(r["middle"]["all"], -40.0 / 3, atol=1e-6)
    assert r["index"]["failing"] is None and r["index"]["all"] == 0.0
    np.testing.assert_allclose(fl["finger_error_mm"], [0, 0, 0, 40.0], atol=1e-6)  # only the middle tip's frame
    # A finger the source does not label has no reach.
    truth[:, 20] = np.nan
    fl = metrics(pred, truth, np.array([True, True, True, False]), np.ones(4))["failures"]
    assert fl["reach_error_mm"]["pinky"] is None and fl["frames"] == 2
    truth[:, 13] = np.nan   # nor the middle DIP: that layer of the chain has no error to average
    fl = metrics(pred, truth, np.array([True, True, True, False]), np.ones(4))["failures"]
    assert fl["finger_error_mm"][2] is None and np.isclose(fl["finger_error_mm"][3], 40.0)
    json.dumps(fl, allow_nan=False)
    # The rest pose's fingers lie across the view; one pointing straight away from the camera counts.
    assert fl["away_from_camera"] == {"cos": 0.3, "failing": 0.0, "all": 0.0}
    truth = _hands(2)
    truth[0, middle_tip] = truth[0, middle_root] + [0.0, 0.0, 80.0]
    pred = truth.copy()
    pred[0, middle_tip, 0] += 40.0
    away = metrics(pred, truth, np.array([True, True]), np.ones(2))["failures"]["away_from_camera"]
    assert away["failing"] == 1.0 and away["all"] == 1 / 10


def test_a_joint_is_hidden_where_the_depth_image_shows_something_in_front_of_it():
    K = Intrinsics(fx=100.0, fy=100.0, cx=50.0, cy=50.0, width=100, height=100)
    depth = np.full((100, 100), 500, np.uint16)    # a wall 500 mm away
    depth[10:20, 10:20] = 0                        # a hole with no measurement
    depth[50, 50] = 400                            # one flying pixel: the 3×3 median ignores it
    joints = np.array([[0, 0, 505],     # on the wall's surface: visible
                       [0, 0, 520],     # 20 mm behind it: within a finger's radius and the margin
                       [0, 0, 540],     # 40 mm behind it: hidden
                       [-175, -175, 500],  # over the hole (pixel 15, 15): nothing measured, hidden
                       [500, 0, 500],   # projects outside the image: hidden
                       [0, 0, np.nan],  # not labelled: not hidden (and not scored)
                       [0, 0, -10]],    # behind the camera: hidden
                      dtype=np.float64)
    assert hidden_joints(depth, K, joints).tolist() == [False, False, True, True, True, False, True]


def test_occlusion_breakdown_separates_visible_and_hidden_joints():
    truth = _hands(4)
    pred = truth.copy()
    pred[0, :, 0] += 4.0          # every joint 4 mm off
    pred[1, :, 0] += 8.0
    pred[1, 18, 0] += 32.0        # ... and the middle tip 40 mm: failing, and hidden below
    pred[2, :, 0] += 6.0
    pred[3] = np.nan              # no hand found
    hidden = np.zeros((4, 21), bool)
    hidden[1, 18] = hidden[2, 5] = True
    found = np.array([True, True, True, False])
    o = metrics(pred, truth, found, np.ones(4), hidden)["occlusion"]
    assert o["hidden_mm"] == 25.0
    assert o["joints_hidden"] == 2 / 63
    np.testing.assert_allclose(o["error_hidden_mm"], (40.0 + 6.0) / 2)
    np.testing.assert_allclose(o["error_visible_mm"], (21 * 4 + 20 * 8 + 20 * 6) / 61)
    # frames 0 and 3 have every joint visible; frame 3 has no pose, so it is not within 30 mm
    assert o["frames_all_visible"] == 0.5 and o["all_visible_within_30mm"] == 0.5
    assert o["failing_worst_hidden"] == 1.0
    assert "occlusion" not in metrics(pred, truth, found, np.ones(4))
    json.dumps(o, allow_nan=False)


@pytest.mark.slow
def test_eval_command_with_the_shipped_models(tmp_path):
    out, png = tmp_path / "r.json", tmp_path / "r.png"
    variants = available_variants()
    rc = eval_main(["--source", "synthetic:nyu-test?frames=12", "--variants", ",".join(variants),
                    "--json", str(out), "--plot", str(png)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["source"] == "synthetic:nyu-test?frames=12" and r["frames"] == 12
    for name in variants:
        v = r["variants"][name]
        assert set(v) >= {"mean_error_mm", "per_joint_error_mm", "frames_within_mm", "joints_within_mm",
                          "bone_length_error_mm", "ms_per_frame", "failures", "occlusion"}
        assert 0 <= v["occlusion"]["joints_hidden"] < 0.5
        assert len(v["per_joint_error_mm"]) == 21
        assert list(v["frames_within_mm"]) == [str(d) for d in range(10, 81, 10)]
        assert 0 < v["mean_error_mm"] < 100
        assert v["fit"]["frames_fitted"] == 12 and "per_frame" not in v["fit"]   # summaries only
    assert "per_frame" not in r["truth_fit"]
    # The PSO variant outputs real hands; the raw CNN's bones vary.
    assert "hybr_hier_sa" in variants
    assert r["variants"]["hybr_hier_sa"]["bone_length_error_mm"] < 0.01
    assert r["variants"]["hier_sa"]["bone_length_error_mm"] > 0.5
    assert png.stat().st_size > 1000
    assert eval_main(["--source", "replay:nyu?split=train"]) == 2  # the bundled clip has no train split


def test_eval_records_its_results_in_the_model_folders_manifest(tmp_path, capsys):
    """`--record KEY`: the command and each variant's summary land in manifest.json's evaluation,
    the rest of the manifest (and the models' check against it) as it was."""
    import shutil

    from hhpe.pipeline.estimator import ModelSet, default_models_dir

    models = tmp_path / "m"
    shutil.copytree(default_models_dir(), models)
    before = json.loads((models / "manifest.json").read_text())
    argv = ["--source", "synthetic:nyu-test?frames=4", "--variants", "hier_sa", "--models", str(models),
            "--record", "smoke", "--json", str(tmp_path / "r.json")]
    assert eval_main(argv) == 0
    after = json.loads((models / "manifest.json").read_text())
    got = after["evaluation"]["smoke"]
    assert got["command"].startswith("hhpe-eval --source 'synthetic:nyu-test?frames=4'")
    r = json.loads((tmp_path / "r.json").read_text())["variants"]["hier_sa"]
    assert got["results"]["synthetic:nyu-test?frames=4"]["hier_sa"]["mean_error_mm"] == round(r["mean_error_mm"], 2)
    assert got["frames"] == {"synthetic:nyu-test?frames=4": 4}
    rest = {k: v for k, v in after.items() if k != "evaluation"}
    assert rest == {k: v for k, v in before.items() if k != "evaluation"}
    assert {k for k in after["evaluation"] if k != "smoke"} == set(before["evaluation"])
    ModelSet(models).verify("hier_sa.init")
    with pytest.raises(SystemExit):
        eval_main(["--source", "synthetic:nyu-test?frames=4", "--record", "a/b"])
    assert "'a/b'" in capsys.readouterr().err


@pytest.mark.slow
def test_oracle_and_skip_variants_say_where_the_error_comes_from(tmp_path):
    """`hier_sa?oracle=L+…` passes the true joints of those layers on (they score 0, and with every
    layer so the pose is the truth); `?skip=` leaves a refinement stage out (its layer changes,
    the layers before it do not)."""
    out = tmp_path / "r.json"
    variants = ["hier_sa", "hier_sa?oracle=0+1+2+3", "hier_sa?oracle=0", "hybr_hier_sa?generations=2&oracle=0+1+2+3",
                "hier_sa?skip=l1.ref1"]
    assert eval_main(["--source", "synthetic:nyu-test?frames=6", "--variants", ",".join(variants),
                      "--json", str(out)]) == 0
    r = json.loads(out.read_text())["variants"]
    pj = {v: np.array(r[v]["per_joint_error_mm"]) for v in variants}
    for v in variants:   # per layer: the mean of its joints' errors
        np.testing.assert_allclose(r[v]["per_layer_error_mm"], [pj[v][:6].mean()] + [
            pj[v][5 * k + 1: 5 * k + 6].mean() for k in (1, 2, 3)])
    assert r["hier_sa?oracle=0+1+2+3"]["mean_error_mm"] < 1e-3
    assert r["hybr_hier_sa?generations=2&oracle=0+1+2+3"]["mean_error_mm"] < 5     # the PSO's hand on the true joints
    assert np.all(pj["hier_sa?oracle=0"][:6] < 1e-3) and np.all(pj["hier_sa?oracle=0"][6:] > 0.1)
    assert not np.allclose(pj["hier_sa?oracle=0"][6:], pj["hier_sa"][6:])
    np.testing.assert_allclose(pj["hier_sa?skip=l1.ref1"][:6], pj["hier_sa"][:6])
    assert not np.allclose(pj["hier_sa?skip=l1.ref1"][6:11], pj["hier_sa"][6:11])


@pytest.mark.parametrize("spec, says", [
    ("hier_sa?oracle=4", "layers are 0-3"), ("hier_sa?oracle=a", "is not valid"),
    ("hier_sa?skip=l2.ref2", "not a refinement stage"), ("hier_sa?skip=l1", "not a refinement stage"),
    ("holi?oracle=0", "holi does not take oracle"), ("hier_sa?generations=3", "hier_sa does not take generations"),
])
def test_bad_diagnostic_options_are_errors_naming_them(spec, says):
    from hhpe.pipeline.diagnostics import create_diagnostic
    from hhpe.pipeline.estimator import VariantOptionError, create_estimator

    with pytest.raises(VariantOptionError, match=says):
        create_diagnostic(spec)
    # The run time takes no diagnostic, and says it is one.
    if "oracle" in spec or "skip" in spec:
        with pytest.raises(VariantOptionError, match="hhpe-eval diagnostic"):
            create_estimator(spec)


def test_an_oracle_variant_without_ground_truth_is_an_error_not_a_guess():
    from hhpe.pipeline.diagnostics import OracleError, create_diagnostic
    from hhpe.replay.sources import open_source

    f = open_source("synthetic:nyu-test?frames=1")[0]
    est = create_diagnostic("hier_sa?oracle=1")
    with pytest.raises(OracleError, match="given none"):
        est(f.depth_mm, f.intrinsics)
    est.truth = f.joints_mm
    assert est(f.depth_mm, f.intrinsics).status == "ok"


def test_wrong_hand_frames_count_centres_far_from_every_true_joint():
    from hhpe.pipeline.eval import wrong_hand_frames

    truth = np.zeros((4, 21, 3))
    truth[:, :, 2] = 600.0
    truth[:, 20] = [0.0, 90.0, 600.0]                        # a fingertip 90 mm up
    truth[3, :20] = np.nan                                   # a frame labelling one joint only
    centres = np.array([[0.0, 0.0, 650.0],                   # 50 mm from the palm: the hand
                        [0.0, 185.0, 600.0],                 # 95 mm beyond the fingertip: still the hand
                        [250.0, 0.0, 600.0],                 # a blob beside it: another thing
                        [np.nan, np.nan, np.nan]])           # no hand found: not counted here
    assert wrong_hand_frames(centres, truth) == 1
    centres[3] = [0.0, -20.0, 600.0]                         # 110 mm from the one labelled joint
    assert wrong_hand_frames(centres, truth) == 2


def test_a_replay_read_in_order_is_evaluated_on_its_first_frames():
    """A RealSense recording has no random access: hhpe-eval reads its first frames once (and
    closes it) instead of failing on len()."""
    pytest.importorskip("pyrealsense2")
    from pathlib import Path

    from hhpe.pipeline.eval import evaluate

    bag = Path(__file__).parent / "data" / "realsense_sw.bag"
    r = evaluate(f"replay:bag:{bag}", ["hier_sa"], frames=2)   # no progress callback: silent
    assert r["frames"] == 2 and not r["labelled"]
    assert r["variants"]["hier_sa"]["no_hand_frames"] + r["variants"]["hier_sa"]["fit"]["frames_fitted"] == 2
