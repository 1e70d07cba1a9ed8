"""Bad frames through the estimators: each gives a well-formed Estimate (``no_hand`` where that is
the truth), and what is not a depth image is a typed error naming what was given."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hhpe.models.camera import Intrinsics
from hhpe.pipeline.estimator import create_estimator
from hhpe.pipeline.segment import DepthFrameError, check_depth
from hhpe.replay.errors import HhpeError
from hhpe.replay.sources import open_source

VARIANTS = ("hybr_hier_sa", "hier_sa")
STATUSES = ("ok", "degraded", "no_hand", "no_pose")


@pytest.fixture(scope="module")
def clip():
    return open_source("replay:nyu")


@pytest.fixture(scope="module", params=VARIANTS)
def est(request):
    return create_estimator(request.param)


def _well_formed(e) -> None:
    assert e.status in STATUSES
    assert e.joints_mm.shape == (21, 3) and e.joints_mm.dtype == np.float32
    if e.status in ("ok", "degraded"):
        assert np.all(np.isfinite(e.joints_mm))
    else:
        assert np.all(np.isnan(e.joints_mm))
    assert "total" in e.latency_ms
    assert all(np.isfinite(v) and v >= 0 for v in e.latency_ms.values())


def _palm_uv(frame) -> tuple[int, int]:
    uvd = frame.intrinsics.project(frame.joints_mm[[0, 2, 3, 4, 5]].mean(axis=0))
    return int(uvd[0]), int(uvd[1])


# 65036: a -500 wrapped into uint16; 800 and 1200: a wall filling the view (over 0.3 m², no hand).
@pytest.mark.parametrize("value", [0, 65535, 2000, 149, 2**16 - 500, 800, 1200])
def test_uniform_frames_have_no_hand(est, clip, value):
    k = clip[0].intrinsics
    e = est(np.full(k.shape, value, dtype=np.uint16), k)
    _well_formed(e)
    assert e.status == "no_hand"


def test_a_scene_beyond_the_working_range_or_a_speck_has_no_hand(est, clip):
    f = clip[0]
    far = np.where(f.depth_mm > 0, f.depth_mm.astype(np.int64) + 1600, 0).clip(0, 65535).astype(np.uint16)
    e = est(far, f.intrinsics)
    _well_formed(e)
    assert e.status == "no_hand"
    speck = np.zeros_like(f.depth_mm)
    speck[200:204, 300:304] = 500          # one subsampled pixel: far below the blob's minimum size
    assert est(speck, f.intrinsics).status == "no_hand"


def test_the_real_frame_gives_a_pose(est, clip):
    f = clip[0]
    e = est(f.depth_mm, f.intrinsics)
    _well_formed(e)
    assert e.status in ("ok", "degraded")


def test_two_hands_give_the_nearer_one(est, clip):
    a = clip[0]
    ua, _ = _palm_uv(a)
    W = a.intrinsics.width
    b = next(clip[i] for i in range(1, 60) if abs((W - 1 - _palm_uv(clip[i])[0]) - ua) > 250)
    # The second hand: frame b mirrored (its hand on the other side), 150 mm further away.
    other = cv2.flip(b.depth_mm, 1).astype(np.int64)
    other = np.where(other > 0, other + 150, 0).clip(0, 65535)
    both = np.where((a.depth_mm > 0) & ((other == 0) | (a.depth_mm <= other)), a.depth_mm, other).astype(np.uint16)
    est.reset()
    alone = est(a.depth_mm, a.intrinsics)
    est.reset()
    e = est(both, a.intrinsics)
    _well_formed(e)
    assert e.status in ("ok", "degraded")
    assert np.linalg.norm(e.centre_mm - alone.centre_mm) < 30.0     # the nearer hand, not a mix of the two


@pytest.mark.parametrize("where", ["left", "top", "corner"])
def test_a_hand_at_the_image_border_is_well_formed(est, clip, where):
    f = clip[3]
    u, v = _palm_uv(f)
    d = np.zeros_like(f.depth_mm)
    du = u if where in ("left", "corner") else 0           # move the palm onto the edge: half the hand out of view
    dv = v if where in ("top", "corner") else 0
    d[: d.shape[0] - dv, : d.shape[1] - du] = f.depth_mm[dv:, du:]
    est.reset()
    _well_formed(est(d, f.intrinsics))


def test_spikes_and_holes_on_a_real_frame_are_well_formed(est, clip):
    f = clip[5]
    rng = np.random.default_rng(0)
    d = f.depth_mm.copy()
    mask = rng.random(d.shape)
    d[mask < 0.05] = 65535       # spikes: absurd depth
    d[mask > 0.9] = 0            # holes
    d[(mask > 0.5) & (mask < 0.52)] = 1   # closer than the working range
    _well_formed(est(d, f.intrinsics))


_SMALL = Intrinsics(fx=147.0, fy=147.0, cx=79.5, cy=59.5, width=160, height=120)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1),
       kind=st.sampled_from(["uniform", "in_range", "sparse", "constant", "gradient", "blobs"]))
def test_random_frames_are_well_formed(est, seed, kind):
    rng = np.random.default_rng(seed)
    shape = _SMALL.shape
    if kind == "uniform":
        d = rng.integers(0, 65536, shape)
    elif kind == "in_range":
        d = rng.integers(150, 1500, shape)
    elif kind == "sparse":
        d = np.where(rng.random(shape) < 0.02, rng.integers(150, 1500, shape), 0)
    elif kind == "constant":
        d = np.full(shape, rng.integers(0, 65536))
    elif kind == "gradient":
        d = np.add.outer(np.arange(shape[0]) * rng.integers(0, 20), np.arange(shape[1]) * rng.integers(0, 20)) + 150
    else:
        d = np.zeros(shape, dtype=np.int64)
        for _ in range(rng.integers(1, 6)):
            v0, u0 = rng.integers(0, shape[0]), rng.integers(0, shape[1])
            d[v0: v0 + rng.integers(1, 60), u0: u0 + rng.integers(1, 60)] = rng.integers(150, 1600)
    _well_formed(est(np.asarray(d).clip(0, 65535).astype(np.uint16), _SMALL))


@pytest.mark.parametrize(("make", "words"), [
    (lambda d: d.astype(np.float32), "float32"),
    (lambda d: np.where(d > 0, d, np.nan).astype(np.float32), "float32"),     # NaN for missing depth
    (lambda d: np.where(d > 0, d, np.inf).astype(np.float64), "float64"),     # inf
    (lambda d: -d.astype(np.int16), "int16"),                                 # negative depth
    (lambda d: (d // 256).astype(np.uint8), "uint8"),
    (lambda d: d.astype(">u2"), ">u2"),                                       # big-endian
    (lambda d: np.dstack([d, d, d]), r"\(480, 640, 3\)"),
    (lambda d: d.ravel(), r"\(307200,\)"),
    (lambda d: d[:100, :120], r"\(100, 120\)"),                               # not the intrinsics' size
    (lambda d: d.T, r"\(640, 480\)"),
    (lambda d: np.zeros((0, 0), np.uint16), r"\(0, 0\)"),
    (lambda d: d.tolist(), "list"),
    (lambda d: None, "NoneType"),
])
def test_what_is_not_a_depth_image_is_a_typed_error_naming_it(est, clip, make, words):
    f = clip[0]
    with pytest.raises(DepthFrameError, match=words) as e:
        est(make(f.depth_mm), f.intrinsics)
    assert isinstance(e.value, HhpeError)


def test_views_of_a_uint16_image_are_accepted(clip):
    f = clip[0]
    check_depth(np.asfortranarray(f.depth_mm), f.intrinsics)
    check_depth(np.repeat(f.depth_mm, 2, axis=1)[:, ::2], f.intrinsics)
