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
