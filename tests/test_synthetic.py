"""The synthetic source, the samplers and the source registry."""

from __future__ import annotations

import numpy as np
import pytest

from hhpe.models import hand as H
from hhpe.models.camera import NYU_KINECT
from hhpe.models.rotation import quat_to_matrix
from hhpe.replay import SourceError, open_source
from hhpe.replay import sampler as S
from hhpe.replay.sources import parse_uri, registered_schemes


def test_registry_knows_every_source_uri():
    assert {"replay", "replay:nyu", "replay:icvl", "replay:msra", "synthetic"} <= set(registered_schemes())
    spec = parse_uri("replay:nyu:/data/nyu?split=train&view=2")
    assert (spec.scheme, spec.path, spec.options) == ("replay:nyu", "/data/nyu", {"split": "train", "view": "2"})
    assert parse_uri("replay:/tmp/rec").scheme == "replay"
    assert parse_uri("synthetic").path is None
    for bad in ("", "nosuch:thing", "synthetic?seed"):
        with pytest.raises(SourceError):
            parse_uri(bad)
    with pytest.raises(SourceError, match="unknown option"):
        open_source("synthetic:nyu?sed=1")
    with pytest.raises(SourceError, match="preset"):
        open_source("synthetic:moon")
    with pytest.raises(SourceError, match="integer"):
        open_source("synthetic?frames=many")


@pytest.mark.subprocess
def test_each_builtin_module_registers_the_schemes_the_table_gives_it():
    """Modules are imported when their scheme is first opened: the table must be right. In a fresh
    interpreter, parsing URIs imports no source module; importing each registers its schemes."""
    import subprocess
    import sys

    code = ("import importlib, sys; from hhpe.replay import sources as s; "
            "s.parse_uri('realsense'); s.parse_uri('replay:nyu:/x'); "
            "assert not [m for m in set(s.BUILTIN_SCHEMES.values()) if m in sys.modules]; "
            "[importlib.import_module(m) for m in set(s.BUILTIN_SCHEMES.values())]; "
            "assert set(s._REGISTRY) == set(s.BUILTIN_SCHEMES), sorted(set(s._REGISTRY) ^ set(s.BUILTIN_SCHEMES))")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.parametrize("mode", ["sequence", "iid"])
def test_synthetic_frames_are_deterministic_and_random_access(mode):
    a = open_source(f"synthetic:nyu?seed=3&frames=40&mode={mode}")
    b = open_source(f"synthetic:nyu?seed=3&frames=40&mode={mode}")
    fa = [a[i] for i in (0, 17, 39)]
    fb = [b[i] for i in (39, 17, 0)][::-1]
    for x, y in zip(fa, fb, strict=True):
        assert np.array_equal(x.depth_mm, y.depth_mm)
        assert np.array_equal(x.joints_mm, y.joints_mm)
    other = open_source(f"synthetic:nyu?seed=4&frames=40&mode={mode}")[17]
    assert not np.array_equal(other.joints_mm, fa[1].joints_mm)
    assert len(a) == 40 and a.fps == 30.0
    assert fa[1].capture_ns == round(17 * 1e9 / 30)
    with pytest.raises(IndexError):
        a[40]
    # The joints without rendering (the bundled clip writes its labels before its frames).
    assert all(np.array_equal(a.joints_mm(i), f.joints_mm) for i, f in zip((0, 17, 39), fa, strict=True))
    wide = open_source(f"synthetic:full?seed=5&frames=9&mode={mode}&domain=wide&hand=left")
    assert np.array_equal(wide.joints_mm(8), wide[8].joints_mm)
    with pytest.raises(IndexError):
        a.joints_mm(40)


@pytest.mark.slow
def test_sequences_are_smooth():
    src = open_source("synthetic:nyu?seed=1&frames=90")
    joints = np.stack([src[i].joints_mm for i in range(90)])
    step = np.linalg.norm(np.diff(joints, axis=0), axis=-1).max(axis=1)  # mm per frame
    assert step.max() < 60.0
    assert np.linalg.norm(joints[89] - joints[0], axis=-1).mean() > 20.0  # it does move


@pytest.mark.parametrize("side", ["right", "left"])
def test_samplers_stay_in_their_regime_and_limits(side):
    rng = np.random.default_rng(0)
    shape = H.DEFAULT_SHAPE.with_side(side)
    pose = S.sample_poses(rng, 2000, NYU_KINECT, regime="nyu", shape=shape)
    assert H.within_limits(pose).all()
    R = quat_to_matrix(pose[:, 0:4])
    palm_normal = -shape.z_sign * R[:, :, 2]   # dorsal axis in the camera frame (z is a right hand's palmar axis)
    fingers = R[:, :, 1]              # wrist → middle root direction
    out_of_plane = np.degrees(np.arccos(np.clip(palm_normal[:, 2], -1, 1)))
    assert out_of_plane.max() <= 45.0 + 1e-6
    in_plane = np.degrees(np.arctan2(fingers[:, 0], -fingers[:, 1]))
    assert np.percentile(np.abs(in_plane), 95) < 75.0
    centre = NYU_KINECT.project(H.forward_kinematics(pose, shape)[:, [0, 2, 3, 4, 5]].mean(axis=1))
    assert np.all((centre[:, 2] > 290) & (centre[:, 2] < 910))
    assert np.all((centre[:, 0] > 0) & (centre[:, 0] < 640) & (centre[:, 1] > 0) & (centre[:, 1] < 480))
    full = S.sample_poses(rng, 2000, NYU_KINECT, regime="full", shape=shape)
    normal_z = quat_to_matrix(full[:, 0:4])[:, 2, 2]
    assert normal_z.min() < -0.9 and normal_z.max() > 0.9  # backs and palms, any way round
    # Gestures come out as named.
    fist = S.gesture_angles("fist").reshape(3, 5, 3)
    assert np.all(np.degrees(fist[1, 1:, 0]) > 90)


def test_hand_scale_option_scales_the_hand():
    src = open_source("synthetic:clean?seed=2&frames=3&mode=iid&hand_scale=0.8,1.2")
    for i in range(3):
        f = src[i]
        s = f.extras["hand_scale"]
        assert 0.8 <= s <= 1.2
        np.testing.assert_allclose(H.bone_lengths(f.joints_mm), H.reference_bone_lengths(H.DEFAULT_SHAPE.scaled(s)),
                                   atol=1e-3)


@pytest.mark.parametrize("preset", ["nyu", "full", "oak", "icvl", "clean"])
def test_every_preset_renders_a_hand(preset):
    src = open_source(f"synthetic:{preset}?frames=2&mode=iid")
    s = src.sample(1)
    hand = (s.labels >= 1) & (s.labels <= 21)
    assert hand.sum() > 300
    assert (s.frame.depth_mm[hand] > 0).mean() > 0.5
    assert s.frame.depth_mm.shape == src.intrinsics.shape


@pytest.mark.slow
def test_emitter_and_hand_options():
    fixed = open_source("synthetic:nyu?mode=iid&frames=12&seed=4")
    other = open_source("synthetic:nyu?mode=iid&frames=12&seed=4&emitter=other")
    both = open_source("synthetic:nyu?mode=iid&frames=12&seed=4&emitter=both")
    side = fixed[0].extras["emitter_side"]
    assert side != 0 and all(fixed[i].extras["emitter_side"] == side for i in range(12))
    assert all(other[i].extras["emitter_side"] == -side for i in range(12))
    assert {both[i].extras["emitter_side"] for i in range(12)} == {side, -side}
    # The same scene and hand either way: only the sensor's shadows differ.
    np.testing.assert_array_equal(other[0].joints_mm, fixed[0].joints_mm)
    assert (other[0].depth_mm != fixed[0].depth_mm).any()
    assert open_source("synthetic:nyu-test?frames=2&emitter=other")[0].extras["emitter_side"] == -side
    for uri in ("synthetic:nyu?hand=both", "synthetic:nyu?emitter=left", "synthetic:nyu-test?hand=x"):
        with pytest.raises(SourceError):
            open_source(uri)


def test_the_wide_articulation_covers_what_hands_do_within_the_limits():
    """Fists, pinches, pointing, thumbs up, spread hands, hyperextension: each appears in the wide
    distribution (measured on the joints of the model hand, not on the table that made them), all
    within the hand model's limits, and the distribution spans more of each joint's range than
    the classic one."""
    rng = np.random.default_rng(0)
    n = 6000
    kinds: list[str] = []
    wide = S.sample_articulation_wide(rng, n, kinds)
    classic = S.sample_articulation(np.random.default_rng(0), n)
    pose = np.zeros((n, H.POSE_DIM))
    pose[:, 0] = 1.0
    pose[:, 7:] = wide
    assert H.within_limits(pose).all()
    assert {k: kinds.count(k) / n for k in set(kinds)} == pytest.approx({"gesture": 0.3, "composed": 0.45,
                                                                         "random": 0.25}, abs=0.03)
    j = H.forward_kinematics(pose, H.DEFAULT_SHAPE)
    a = wide.reshape(n, 3, 5, 3)
    flex = np.degrees(a[..., 0])                               # (n, layer, finger)
    curled = flex[:, 1, 1:] > 75                               # middle joints of index..pinky
    fist = curled.all(axis=1)
    pointing = ~curled[:, 0] & curled[:, 1:].all(axis=1)
    pinch = np.linalg.norm(j[:, H.Joint.THUMB_TIP] - j[:, H.Joint.INDEX_TIP], axis=1) < 25.0
    hyper = (flex[:, 0, 1:] < -10).any(axis=1)                 # a finger bent back at its root
    thumbs_up = fist & (flex[:, 0, 0] < 0) & (flex[:, 1, 0] < 15)
    # Spread: index and little finger directions in the palm more than 50° apart.
    direction = S._LINE_DEG - np.degrees(a[:, 0, 1:, 1])
    spread = direction[:, 0] - direction[:, 3] > 50
    for name, share in (("fist", fist), ("pointing", pointing), ("pinch", pinch), ("hyperextension", hyper),
                        ("thumbs up", thumbs_up), ("spread", spread)):
        assert share.mean() > 0.01, name
    # Wider than the classic distribution: hyperextension and spread that it rarely has.
    c = classic.reshape(n, 3, 5, 3)
    assert (flex[:, 0, 1:] < -20).any(axis=1).mean() > 2.5 * (np.degrees(c[:, 0, 1:, 0]) < -20).any(axis=1).mean()
    c_dir = S._LINE_DEG - np.degrees(c[:, 0, 1:, 1])
    assert spread.mean() > 3 * (c_dir[:, 0] - c_dir[:, 3] > 50).mean()
    assert np.mean(np.std(wide, axis=0)) > np.mean(np.std(classic, axis=0))


def test_the_wide_wrist_bends_further_and_keeps_the_forearm_off_the_camera():
    rng = np.random.default_rng(1)
    wrist = S.sample_wrist(rng, 4000, S.WRIST_WIDE)
    assert np.degrees(wrist[:, 0]).min() < -65 and np.degrees(wrist[:, 0]).max() > 65
    assert np.degrees(wrist[:, 1]).min() < -18 and np.degrees(wrist[:, 1]).max() > 28
    q = S.sample_orientation(rng, 4000, "full")
    for qi, wi in zip(q, wrist, strict=True):
        d, length = S.arm_for_view(qi, wi, "left", -0.1)
        if length == 1.0:
            assert (quat_to_matrix(qi) @ d)[2] >= -0.1 - 1e-9
