"""Renderer domains (hhpe.replay.domain): the classic output unchanged, what the wide and shifted
domains draw, and how training asks for them."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from hhpe.models import data as MD
from hhpe.models import hand as H
from hhpe.models.train import TRAIN_SEEDS, VAL_SEEDS, data_specs
from hhpe.replay import SourceError, open_source
from hhpe.replay import domain as D
from hhpe.replay import render as R
from hhpe.replay.bundled import CLIP_FRAMES, CLIP_KEYFRAME_EVERY, CLIP_PRESET, CLIP_SEED
from hhpe.replay.synthetic import PRESETS, TEST_SETS, SyntheticSource

# sha256 (first 24 hex digits) of depth, part labels and joints of frames rendered before the
# domains existed (commit 8fb504d, this machine's x86-64 CPU): the shipped models' published
# numbers were measured on these sources.
CLASSIC_FRAMES = {
    "synthetic:nyu-test#0": "e182766d7462da3ccb35083f",
    "synthetic:nyu-test#1": "00235705f896c30a434b8102",
    "synthetic:nyu-test#1999": "8398b9f85c4f6cb7d7fd6022",
    "synthetic:full-test#0": "6a0e02fd0c748e8c0bc06145",
    "synthetic:full-test#1999": "bf4405e65fabd590139eec2d",
    "synthetic:nyu-test?hand=left&emitter=other#3": "daf73a9771076c3ada0218e3",
    "train:nyu#0": "973e7186af45c9a364ee4e55",
    "train:nyu#29999": "5ea4aee9bba15c71702ee6ea",
    "train:full/left/other#5": "f582f9a8d8c23bc62214c24d",
    "val:nyu#0": "a3c2986b809782b91baca338",
    "clip#0": "43ff4556bfa49cfe7cc82500",
    "clip#100": "3d58e19b0c1fde2b007edaf0",
    "clip#239": "f59755b09c632423e7b7bca6",
    "synthetic:oak#5": "5e880a1a452a531b15721935",
    "synthetic:icvl?mode=iid#2": "0d50c39b63afa877ca3ebdd6",
    "synthetic:clean?mode=iid&hand_scale=0.8,1.2#2": "4d92efacceec04d577dd37f8",
}


def _digest(sample) -> str:
    d = hashlib.sha256()
    for a in (sample.frame.depth_mm, sample.labels, sample.frame.joints_mm):
        d.update(np.ascontiguousarray(a).tobytes())
    return d.hexdigest()[:24]


def _classic_sources() -> dict:
    train, val = data_specs(60000, 2000)
    nyu = next(s for s in train if s.preset == "nyu" and s.start == 28000)   # frames 28000..29999
    full_left = replace(next(s for s in train if s.preset == "full"), hand="left", emitter="other")
    return {
        "synthetic:nyu-test": open_source("synthetic:nyu-test"),
        "synthetic:full-test": open_source("synthetic:full-test"),
        "synthetic:nyu-test?hand=left&emitter=other": open_source("synthetic:nyu-test?hand=left&emitter=other"),
        "train:nyu": MD.chunk_source(nyu),
        "train:full/left/other": MD.chunk_source(full_left),
        "val:nyu": MD.chunk_source(next(s for s in val if s.preset == "nyu")),
        "clip": SyntheticSource(PRESETS[CLIP_PRESET], seed=CLIP_SEED, frames=CLIP_FRAMES,
                                keyframe_every=CLIP_KEYFRAME_EVERY),
        "synthetic:oak": open_source("synthetic:oak"),
        "synthetic:icvl?mode=iid": open_source("synthetic:icvl?mode=iid"),
        "synthetic:clean?mode=iid&hand_scale=0.8,1.2": open_source("synthetic:clean?mode=iid&hand_scale=0.8,1.2"),
    }


def test_classic_sources_render_bit_for_bit_as_before_the_domains():
    """The presets, the test sets, the training and validation chunks and the bundled clip:
    depth, labels and joints identical, and no new extras, unless a domain is asked for."""
    sources = _classic_sources()
    got = {}
    for key in CLASSIC_FRAMES:
        name, _, i = key.rpartition("#")
        s = sources[name].sample(int(i))
        got[key] = _digest(s)
        assert set(s.frame.extras) == {"hand_scale", "hand", "emitter_side"}, key
    assert got == CLASSIC_FRAMES
    # domain=classic is the default, spelt out.
    a = open_source("synthetic:nyu?mode=iid&seed=3&domain=classic").sample(4)
    b = open_source("synthetic:nyu?mode=iid&seed=3").sample(4)
    assert _digest(a) == _digest(b)


# -- shapes ----------------------------------------------------------------------------------

@pytest.mark.slow
def test_drawn_hands_stay_in_their_ranges_and_the_labels_carry_them():
    """Each drawn parameter lies in its documented range, varies, and is in the frame's extras:
    a HandShape rebuilt from the extras gives the labels' joints from the frame's pose."""
    rng = np.random.default_rng(0)
    dist = D.WIDE.shape
    draws = [D.sample_hand(rng, dist, "right") for _ in range(400)]
    scale = np.array([d.shape.scale for d in draws])
    bones = np.stack([d.shape.bone_scale for d in draws])
    palm = np.stack([d.shape.palm_scale for d in draws])
    radii = np.stack([d.shape.radius_mm / H.DEFAULT_RADIUS_MM for d in draws])
    assert 0.75 <= scale.min() < 0.8 and 1.25 < scale.max() <= 1.30
    assert 0.88 <= bones.min() < 0.9 and 1.1 < bones.max() <= 1.12
    assert 0.88 <= palm[:, :2].min() and palm[:, :2].max() <= 1.12 and np.ptp(palm[:, :2]) > 0.2
    assert 0.85 <= palm[:, 2].min() and palm[:, 2].max() <= 1.20
    assert 0.8 <= radii.min() < 0.82 and 1.18 < radii.max() <= 1.2
    # One radius factor per finger, the same along it.
    assert np.allclose(radii, radii[:, :1, :])
    sleeves = [d.arm.sleeve_from_mm is not None for d in draws]
    cut = np.array([d.forearm_cut for d in draws])
    assert 0.25 < np.mean(sleeves) < 0.45 and 0.18 < np.mean(cut < 1) < 0.32
    assert all(d.arm.radius_mm[1] >= d.arm.radius_mm[0] for d in draws)     # thicker towards the elbow
    src = open_source("synthetic:nyu?domain=wide&mode=iid&seed=11&frames=6")
    for i in range(6):
        s = src.sample(i)
        e = json.loads(json.dumps(s.frame.extras))                          # JSON-serialisable
        sh = e["shape"]
        rebuilt = H.HandShape(scale=sh["scale"], bone_scale=np.array(sh["bone_scale"]),
                              palm_scale=np.array(sh["palm_scale"]), side=e["hand"],
                              radius_mm=H.DEFAULT_RADIUS_MM * np.array(sh["radius_scale"]))
        np.testing.assert_allclose(H.forward_kinematics(s.pose, rebuilt), s.frame.joints_mm, atol=0.01)
        assert e["hand_scale"] == sh["scale"] and e["domain"] == "wide"
        assert set(e) >= {"sensor", "articulation", "wrist_rad", "forearm_length", "palm_depth_mm", "scene"}
        assert R.SensorModel(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in e["sensor"].items()
                                if k != "family"}, name=e["sensor"]["family"]) == s.sensor


@pytest.mark.slow
def test_the_shifted_set_draws_from_the_tails_and_a_sensor_training_never_sees():
    rng = np.random.default_rng(1)
    scales = np.array([D.sample_hand(rng, D.SHIFT.shape, "right").shape.scale for _ in range(300)])
    assert np.all((scales < 0.8) | (scales > 1.25)) and scales.min() < 0.7 and scales.max() > 1.38
    wide = {f.name for f, _ in D.WIDE.sensors}
    shift = {f.name for f, _ in D.SHIFT.sensors}
    assert wide == {"structured-light", "coded-light", "active-stereo", "time-of-flight"}
    assert shift - wide == {"passive-stereo"}
    for f in wide:   # every range at least as wide, the same centre
        for (name, lo, hi), (name2, lo2, hi2) in zip(D.WIDE.family(f).ranges, D.SHIFT.family(f).ranges, strict=True):
            assert name == name2 and lo2 <= lo and hi2 >= hi
    lo, hi = D.SHIFT.distance_mm
    assert lo < D.WIDE.distance_mm[0] and hi > D.WIDE.distance_mm[1]
    # Its seed is none of training's, validation's or the other test sets'.
    seeds = [TEST_SETS[t][1] for t in TEST_SETS]
    assert len(set(seeds)) == len(seeds) and not set(seeds) & (set(TRAIN_SEEDS.values()) | set(VAL_SEEDS.values()))
    src = open_source("synthetic:shift-test?frames=40")
    families = [src.sample(i).frame.extras["sensor"]["family"] for i in range(40)]
    assert "passive-stereo" in families and len(set(families)) >= 4
    assert {src.sample(i).frame.extras["emitter_side"] for i in range(12)} >= {1, -1}
    only = open_source("synthetic:shift-test?frames=5&sensor=time-of-flight")
    assert {only.sample(i).frame.extras["sensor"]["family"] for i in range(5)} == {"time-of-flight"}


def test_sensor_draws_stay_in_range_and_emitters_follow_the_option():
    rng = np.random.default_rng(2)
    for family in D.SENSOR_FAMILIES.values():
        for _ in range(30):
            s = D.draw_sensor(rng, family, "fixed")
            assert s.name == family.name and s.shadow_side == family.base.shadow_side
            for name, lo, hi in family.ranges:
                assert lo - 0.5 <= getattr(s, name) <= hi + 0.5, (family.name, name)
        assert D.draw_sensor(rng, family, "other").shadow_side == -family.base.shadow_side
    sides = {D.draw_sensor(rng, D.CODED_LIGHT, "both").shadow_side for _ in range(20)}
    assert sides == {1, -1}


# -- scenes -------------------------------------------------------------------------------------

def test_distractors_stand_at_the_hands_depth_beside_it_and_occluders_in_front():
    from hhpe.models.camera import NYU_KINECT
    from hhpe.replay import sampler as S

    rng = np.random.default_rng(4)
    palm = np.array([30.0, -20.0, 600.0])
    config = replace(D.WIDE_SCENE, p_distractor=1.0, p_occluder=1.0)
    for _ in range(50):
        scene = S.sample_scene(rng, palm + [0, 60, 0], np.array([0.0, 0.8, 0.6]), NYU_KINECT, config, palm_mm=palm)
        d = scene.prims[scene.prim_labels == R.DISTRACTOR]
        o = scene.prims[scene.prim_labels == R.OCCLUDER]
        assert len(d) == 2 and len(o) == 1
        assert np.all(np.abs(d[:, 2] - palm[2]) <= 120) and np.all(np.hypot(*(d[:, :2] - palm[:2]).T) >= 160)
        assert np.all(o[0, [2, 6]] < palm[2]) and np.linalg.norm(0.5 * (o[0, :3] + o[0, 4:7])[:2] - palm[:2]) < 120


# -- the data option for training ---------------------------------------------------------------

@pytest.mark.slow
def test_training_data_asks_for_a_domain_by_name(tmp_path):
    classic, _ = data_specs(4000, 10)
    wide, val = data_specs(4000, 10, domain="wide")
    # Classic chunks keep their names (and so their folders on disk); wide ones are others.
    assert classic[0].name == "nyu-s100-0000000-2000-right-both"
    assert wide[0].name == classic[0].name + "-wide" and all(s.domain == "wide" for s in wide + val)
    chunk = MD.render_chunk(replace(val[0], count=3), tmp_path)
    done = json.loads((chunk / "done.json").read_text())
    assert done["domain"] == "wide"
    joints = np.load(chunk / "joints_mm.npy")
    src = open_source(f"synthetic:{val[0].preset}?seed={val[0].seed}&mode=iid&domain=wide&emitter=both")
    np.testing.assert_array_equal(joints[2], src[2].joints_mm)


def test_training_data_shares_frames_among_domains():
    classic, _ = data_specs(8000, 400)
    mixed, mval = data_specs(8000, 400, domain="classic,wide")
    # Half the frames of each domain, the classic half the classic chunks a classic run renders first.
    assert sum(s.count for s in mixed) == 8000 and sum(s.count for s in mval) == 400
    assert {s.domain for s in mixed} == {s.domain for s in mval} == {"classic", "wide"}
    assert sum(s.count for s in mixed if s.domain == "wide") == 4000
    assert {s.name for s in mixed if s.domain == "classic"} <= {s.name for s in classic}
    for bad in ("classic,classic", "wide,narrow", ""):
        with pytest.raises(ValueError, match="domain"):
            data_specs(8000, 400, domain=bad)


def test_domain_options_are_checked():
    for uri, what in (("synthetic:nyu?domain=narrow", "domain"), ("synthetic:nyu?sensor=coded-light", "needs a domain"),
                      ("synthetic:nyu?domain=wide&sensor=passive-stereo", "no sensor family"),
                      ("synthetic:nyu?domain=wide&hand_scale=1.2", "hand_scale"),
                      ("synthetic:nyu-test?sensor=coded-light", "unknown option")):
        with pytest.raises(SourceError, match=what):
            open_source(uri)


@pytest.mark.slow
def test_a_domain_sequence_keeps_its_hand_and_sensor_and_moves_smoothly():
    src = open_source("synthetic:nyu?domain=wide&seed=6&frames=40&keyframe_every=20")
    frames = [src.sample(i) for i in range(40)]
    assert len({json.dumps(f.frame.extras["shape"]) for f in frames}) == 1
    assert len({json.dumps(f.frame.extras["sensor"]) for f in frames}) == 1
    j = np.stack([f.frame.joints_mm for f in frames])
    assert np.linalg.norm(np.diff(j, axis=0), axis=-1).max() < 60.0
    assert all(H.within_limits(f.pose) for f in frames)
