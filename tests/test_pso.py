"""The partial PSO (Sec. 6) and Hybr_Hier_SA: valid hands from any CNN output, on rendered frames."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hhpe.models.hand import (
    DEFAULT_SHAPE,
    LAYER_JOINTS,
    bone_lengths,
    forward_kinematics,
    reference_bone_lengths,
    within_limits,
)
from hhpe.models.rotation import quat_to_matrix
from hhpe.pipeline.estimator import HybrHierSA, UnknownVariantError, VariantOptionError, create_estimator
from hhpe.pipeline.pso import NoValidPose, PartialPSO, PSOConfig
from hhpe.pipeline.segment import HandLocator
from hhpe.replay.sources import open_source

LAYERS = [list(j) for j in LAYER_JOINTS]


@pytest.fixture(scope="module")
def clean_samples():
    """Clean rendered frames (ideal sensor) with their crops and true joints."""
    src = open_source("synthetic:clean?seed=5&mode=iid&frames=40")
    loc = HandLocator()
    out = []
    for i in range(len(src)):
        s = src.sample(i)
        crop = loc(s.frame.depth_mm, s.frame.intrinsics)
        if crop is not None:
            out.append((s, crop, forward_kinematics(s.pose, s.shape)))
    assert len(out) >= 30
    return out


def assert_valid_hand(pso: PartialPSO, shape=DEFAULT_SHAPE) -> None:
    assert np.all(np.isfinite(pso.joints))
    assert within_limits(pso.pose), "an angle outside its limits, or a non-unit quaternion"
    np.testing.assert_allclose(bone_lengths(pso.joints), reference_bone_lengths(shape), atol=1e-6)
    np.testing.assert_allclose(forward_kinematics(pso.pose, shape), pso.joints, atol=1e-6)


def run_all(pso: PartialPSO, joints: np.ndarray, generations: int | None = None) -> None:
    for layer in range(4):
        pso.layer(layer, joints[LAYERS[layer]], generations=generations)


@pytest.mark.slow
def test_kabsch_and_palm_model_recover_a_rendered_palm_pose(clean_samples):
    pso = PartialPSO()
    rng = np.random.default_rng(0)
    angles = []
    for s, crop, truth in clean_samples[:15]:
        pso.observe(crop)
        pso.set_shape(s.shape)
        pso.layer(0, truth[:6], generations=0)          # exact joints: exact pose
        np.testing.assert_allclose(pso.pose[4:7], s.pose[4:7], atol=1e-6)
        np.testing.assert_allclose(quat_to_matrix(pso.pose[0:4]), quat_to_matrix(s.pose[0:4]), atol=1e-6)
        pso.layer(0, truth[:6] + rng.normal(0, 3.0, (6, 3)), generations=0)   # 3 mm noise
        R = quat_to_matrix(pso.pose[0:4]).T @ quat_to_matrix(s.pose[0:4])
        angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        # 3 mm on six points about 90 mm apart: a few degrees, the worst of 15 draws under 10.
        assert angle < 10.0 and np.linalg.norm(pso.pose[4:7] - s.pose[4:7]) < 8.0
        angles.append(angle)
    assert np.mean(angles) < 5.0


#: The paper's energy alone (P · Q): our terms off.
PAPER = PSOConfig(data=False, surface=False, collision=False, temporal=False)


def test_pso_started_at_the_true_pose_stays_there(clean_samples):
    pso = PartialPSO(PAPER)
    moved = []
    for s, crop, truth in clean_samples:
        pso.set_shape(s.shape)
        pso.observe(crop)
        run_all(pso, truth)
        assert_valid_hand(pso, s.shape)
        moved.append(np.linalg.norm(pso.joints - truth, axis=1))
    moved = np.array(moved)
    assert moved.mean() < 0.5, moved.mean()
    assert np.percentile(moved, 99) < 5.0, np.percentile(moved, 99)


@pytest.mark.slow
def test_energy_prefers_the_true_pose_to_perturbed_ones(clean_samples):
    pso = PartialPSO()
    rng = np.random.default_rng(1)
    wins = {layer: [] for layer in range(4)}
    for s, crop, truth in clean_samples:
        pso.set_shape(s.shape)
        pso.observe(crop)
        pso.layer(0, truth[:6], generations=0)
        e_true = pso.energy_of(0, np.zeros(6))
        for _ in range(4):
            d = np.concatenate([rng.normal(0, 0.25, 3), rng.normal(0, 15.0, 3)])
            wins[0].append(e_true > pso.energy_of(0, d))
        for layer in (1, 2, 3):
            angles = s.pose[7 + 15 * (layer - 1): 7 + 15 * layer].reshape(5, 3)[:, :2].reshape(10)
            e_true = pso.energy_of(layer, angles)        # P = 1: Q alone judges
            for _ in range(4):
                wins[layer].append(e_true > pso.energy_of(layer, angles + rng.normal(0, 0.5, 10)))
            pso.layer(layer, truth[LAYERS[layer]], generations=0)
    for layer, w in wins.items():
        assert np.mean(w) >= 0.85, (layer, np.mean(w))


def test_pso_is_deterministic_for_a_seed(clean_samples):
    differs = 0
    for k, (_, crop, truth) in enumerate(clean_samples[:4]):
        noisy = truth + np.random.default_rng(2 + k).normal(0, 10.0, truth.shape)
        results = []
        for seed in (7, 7, 8):
            pso = PartialPSO(PSOConfig(seed=seed))
            pso.observe(crop)
            run_all(pso, noisy)
            results.append(pso.joints.copy())
        np.testing.assert_array_equal(results[0], results[1])
        # Another seed searches elsewhere (a frame where the start stays the best can agree).
        differs += not np.array_equal(results[0], results[2])
    assert differs >= 2


def test_pso_improves_the_energy_of_its_start(clean_samples):
    """The swarm keeps particle 0 (the CNN's φl), so its optimum is never worse than it."""
    pso = PartialPSO()
    rng = np.random.default_rng(3)
    for _, crop, truth in clean_samples[:10]:
        noisy = truth + rng.normal(0, 12.0, truth.shape)
        pso.observe(crop)
        for layer in range(4):
            def start_chain(layer=layer, noisy=noisy):
                for m in range(layer):
                    pso.layer(m, noisy[LAYERS[m]], generations=0)

            start_chain()
            pso.layer(layer, noisy[LAYERS[layer]], generations=0)
            start = pso.energy[layer]
            start_chain()
            pso.layer(layer, noisy[LAYERS[layer]])
            assert pso.energy[layer] >= start - 1e-12


# -- bad CNN output: a valid hand, or a typed "no valid pose" ------------------------------------

finite = st.floats(-3000, 3000, allow_nan=False, allow_infinity=False)
joint_value = st.one_of(finite, st.just(np.nan), st.just(np.inf), st.just(-np.inf), st.just(1e12))


@pytest.mark.slow
@settings(max_examples=150, deadline=None)
@given(st.lists(joint_value, min_size=63, max_size=63), st.integers(0, 3))
def test_any_cnn_output_gives_a_valid_hand_or_no_valid_pose(clean_samples, values, which):
    _, crop, truth = clean_samples[which]
    pso = PartialPSO()
    pso.observe(crop)
    junk = np.array(values).reshape(21, 3)
    # Half the time, keep a plausible palm so the finger layers see the junk.
    if np.isfinite(junk[0, 0]) and junk[0, 0] > 0:
        junk[:6] = truth[:6] + np.random.default_rng(0).normal(0, 5, (6, 3))
    try:
        pso.layer(0, junk[:6])
    except NoValidPose:
        return
    for layer in (1, 2, 3):
        pso.layer(layer, junk[LAYERS[layer]])
    assert_valid_hand(pso)


@pytest.mark.parametrize("case", ["nan", "collapsed", "far", "outlier", "mirrored", "zeros_fingers"])
def test_adversarial_cnn_outputs(clean_samples, case):
    _, crop, truth = clean_samples[1]
    pso = PartialPSO()
    pso.observe(crop)
    j = truth.copy()
    if case == "nan":
        j[3] = np.nan
    elif case == "collapsed":
        j[:] = truth[0]
    elif case == "far":
        j += [0.0, 0.0, 5000.0]
    elif case == "outlier":
        j[2] += [400.0, -300.0, 900.0]
        j[12] += [1e6, 1e6, -1e6]
    elif case == "mirrored":
        j[:, 0] = 2 * truth[0, 0] - j[:, 0]
    elif case == "zeros_fingers":
        j[6:] = 0.0
    if case in ("nan", "collapsed", "far"):
        with pytest.raises(NoValidPose):
            pso.layer(0, j[:6])
        return
    run_all(pso, j)
    assert_valid_hand(pso)


# -- the estimator ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def nyu_frames():
    src = open_source("synthetic:nyu-test?frames=12")
    return [src[i] for i in range(len(src))]


def test_hybr_estimates_are_real_hands(nyu_frames):
    est = create_estimator("hybr_hier_sa")
    ok = 0
    for f in nyu_frames:
        e = est(f.depth_mm, f.intrinsics)
        if e.status != "ok":
            assert e.status in ("no_hand", "no_pose")
            continue
        ok += 1
        assert e.pose is not None and within_limits(e.pose)
        np.testing.assert_allclose(bone_lengths(e.joints_mm.astype(np.float64)), reference_bone_lengths(), atol=1e-3)
        assert len(e.pso_energy) == 4 and all(0.0 < x <= 1.0 for x in e.pso_energy)
        assert {"pso.layer0", "pso.layer3", "pso", "layer3.onnx"} <= set(e.latency_ms)
        err = np.linalg.norm(e.joints_mm - f.joints_mm, axis=1).mean()
        assert err < 60.0
    assert ok >= 10


class NaNPalm(HybrHierSA):
    """A CNN whose palm output is NaN (the narrowest seam: the network's output)."""

    def _layer0(self, x, lat):
        s0, theta = super()._layer0(x, lat)
        return np.full_like(s0, np.nan), theta


def test_unusable_cnn_palm_is_status_no_pose_not_an_exception(nyu_frames):
    e = NaNPalm()(nyu_frames[0].depth_mm, nyu_frames[0].intrinsics)
    assert e.status == "no_pose" and "finite" in e.reason
    assert np.all(np.isnan(e.joints_mm)) and e.pose is None


class JunkFingers(HybrHierSA):
    """A CNN whose layer-2 output is NaN and layer-3 output absurd (the networks' outputs)."""

    def _run(self, name, x, context=None):
        out = super()._run(name, x, context)
        if name == "hier_sa.l2":
            out[0][...] = np.nan
        elif name == "hier_sa.l3":
            out[0][...] = 1e9
        return out


def test_junk_finger_outputs_still_give_a_real_hand(nyu_frames):
    est = JunkFingers()
    for f in nyu_frames[:4]:
        e = est(f.depth_mm, f.intrinsics)
        assert e.status in ("ok", "no_hand")
        if e.status == "ok":
            assert within_limits(e.pose) and np.all(np.isfinite(e.joints_mm))
            np.testing.assert_allclose(bone_lengths(e.joints_mm.astype(np.float64)), reference_bone_lengths(),
                                       atol=1e-3)


def test_deadline_degrades_to_a_valid_hand(nyu_frames):
    est = create_estimator("hybr_hier_sa")
    f = nyu_frames[0]
    e = est(f.depth_mm, f.intrinsics, deadline=time.perf_counter() - 1.0)   # already missed
    assert e.status == "degraded"
    assert "pso_generations:0=0" in e.degraded and "layers_neutral:1-3" in e.degraded
    np.testing.assert_allclose(bone_lengths(e.joints_mm.astype(np.float64)), reference_bone_lengths(), atol=1e-3)
    assert within_limits(e.pose)
    good = est(f.depth_mm, f.intrinsics)
    assert good.status == "ok" and not good.degraded
    e = est(nyu_frames[1].depth_mm, nyu_frames[1].intrinsics, deadline=time.perf_counter() - 1.0)
    assert "layers_from_last_pose:1-3" in e.degraded
    # The held layers are the last good frame's angles.
    np.testing.assert_allclose(e.pose[7:], good.pose[7:])


def test_hier_sa_deadline_keeps_the_last_bone_vectors(nyu_frames):
    est = create_estimator("hier_sa")
    f0, f1 = nyu_frames[0], nyu_frames[1]
    first = est(f0.depth_mm, f0.intrinsics, deadline=time.perf_counter() - 1.0)
    assert first.status == "ok"     # nothing to fall back on: it runs every layer
    e = est(f1.depth_mm, f1.intrinsics, deadline=time.perf_counter() - 1.0)
    assert e.status == "degraded" and e.degraded == ("layers_from_last_pose:1-3",)
    j = e.joints_mm.astype(np.float64)
    ref = first.joints_mm.astype(np.float64)
    np.testing.assert_allclose(j[6:] - j[1:16], ref[6:] - ref[1:16], atol=1e-3)


@pytest.mark.slow
def test_auto_hand_scale_follows_the_hand():
    frames = open_source("synthetic:nyu?seed=77&frames=30&hand_scale=0.8")
    est = create_estimator("hybr_hier_sa?hand_scale=auto")
    assert est.name == "hybr_hier_sa?hand_scale=auto"
    scales = []
    for i in range(len(frames)):
        f = frames[i]
        scales.append(est(f.depth_mm, f.intrinsics).hand_scale)
    assert scales[0] == 1.0 and 0.75 < scales[-1] < 0.9   # fitted over 30 frames, then held
    est.reset()
    assert est.hand_scale == 1.0


@pytest.mark.parametrize("spec", ["hybr_hier_sa?hand_scale=9", "hybr_hier_sa?bogus=1", "hier_sa?hand_scale=auto",
                                  "hybr_hier_sa?generations=0"])
def test_bad_variant_specs_are_typed_errors(spec):
    with pytest.raises(VariantOptionError):
        create_estimator(spec)
    with pytest.raises(UnknownVariantError, match="unknown variant 'nope'"):
        create_estimator("nope")


def _palm_error(pso: PartialPSO, truth: np.ndarray) -> float:
    return float(np.linalg.norm(pso.joints[:6] - truth[:6], axis=1).mean())


def test_the_data_term_pulls_a_displaced_palm_onto_the_observed_depth(clean_samples):
    """A clean rendering pins the palm where its surface is: started 12 mm off (the CNN's
    palm joints all shifted), the data term brings it back nearer than the paper's energy,
    which sees joints only."""
    rng = np.random.default_rng(11)
    with_data, without = [], []
    for s, crop, truth in clean_samples:
        shift = rng.normal(size=3)
        shift *= 12.0 / np.linalg.norm(shift)
        for config, out in ((PSOConfig(), with_data), (PAPER, without)):
            pso = PartialPSO(config)
            pso.set_shape(s.shape)
            pso.observe(crop)
            pso.layer(0, truth[:6] + shift)
            out.append(_palm_error(pso, truth))
    with_data, without = np.array(with_data), np.array(without)
    assert with_data.mean() < 0.8 * without.mean(), (with_data.mean(), without.mean())
    assert np.mean(with_data < without) >= 0.7


def test_the_temporal_prior_draws_towards_the_previous_pose(clean_samples):
    """Given the previous frame's pose (here the true one) the swarm lands nearer to it than
    from noisy CNN joints alone; forgotten (None), the result is the prior-free one again."""
    rng = np.random.default_rng(12)
    errs = {"prev": [], "none": [], "forgot": []}
    config = PSOConfig(temporal_sigma=0.5)   # a strong prior, to see it work
    for s, crop, truth in clean_samples[:15]:
        noisy = truth + rng.normal(0, 8.0, truth.shape)
        fresh, used = PartialPSO(config), PartialPSO(config)
        for key, pso, prev in (("none", fresh, None), ("prev", used, s.pose), ("forgot", used, None)):
            pso.set_shape(s.shape)
            pso.set_previous(prev)      # "forgot": the same swarm, its previous pose dropped
            pso.observe(crop)
            run_all(pso, noisy)
            errs[key].append(np.linalg.norm(pso.joints - truth, axis=1).mean())
    assert np.mean(errs["prev"]) < 0.8 * np.mean(errs["none"]), {k: np.mean(v) for k, v in errs.items()}
    np.testing.assert_allclose(errs["forgot"], errs["none"])


def test_collision_term_penalises_fingers_through_each_other(clean_samples):
    """Index and middle abducted towards each other by their full range cross (their roots are
    ~20 mm apart, their proximal bones ~45 mm long): with the collision term that costs energy;
    the same fingers spread apart cost nothing."""
    _, crop, truth = clean_samples[0]
    on, off = PartialPSO(PSOConfig(collision=True)), PartialPSO(PSOConfig(collision=False))
    lo, hi = on._bounds[1, 0], on._bounds[1, 1]
    crossed, spread = np.zeros(10), np.zeros(10)
    # abduction: positive turns towards the little finger (index 1 → middle 2 → ...)
    crossed[2 * 1 + 1], crossed[2 * 2 + 1] = hi[2 * 1 + 1], lo[2 * 2 + 1]
    spread[2 * 1 + 1], spread[2 * 2 + 1] = lo[2 * 1 + 1], hi[2 * 2 + 1]
    for pso in (on, off):
        pso.observe(crop)
        pso.layer(0, truth[:6], generations=0)
    assert on.energy_of(1, crossed) < 0.5 * off.energy_of(1, crossed)
    assert on.energy_of(1, spread) == pytest.approx(off.energy_of(1, spread))


def test_the_chain_follows_a_synced_pose_and_the_next_layer_builds_on_it(clean_samples):
    """After ``sync(pose, 1)`` (a whole-hand fit's pose) the PSO's joints of layers 0..1 are the
    pose's, and a layer 2 held at the pose's own angles gives the pose's layer-2 joints."""
    from hhpe.models.hand import LAYER_ROWS, clamp_pose, inverse_kinematics

    _, crop, truth = clean_samples[0]
    pso = PartialPSO()
    pso.observe(crop)
    pose = clamp_pose(inverse_kinematics(truth, pso.shape))
    expected = forward_kinematics(pose, pso.shape)
    pso.sync(pose, 1)
    np.testing.assert_allclose(pso.joints[:LAYER_ROWS[1].stop], expected[:LAYER_ROWS[1].stop], atol=1e-9)
    pso.hold(2, pose[22:37].reshape(5, 3)[:, :2].reshape(10))
    np.testing.assert_allclose(pso.joints[LAYER_ROWS[2]], expected[LAYER_ROWS[2]], atol=1e-9)


def test_hybr_crops_option_is_parsed_and_a_bad_value_named():
    est = create_estimator("hybr_hier_sa?crops=hand&fit=0")
    assert est.crops_on_cnn is False and est.fitter is None
    assert create_estimator("hybr_hier_sa").crops_mid and create_estimator("hybr_hier_sa?crops=cnn").crops_on_cnn
    with pytest.raises(VariantOptionError, match="crops"):
        create_estimator("hybr_hier_sa?crops=palm")


def test_forget_hand_forgets_the_learnt_hand_scale():
    """hand_scale=auto learns the model's scale over frames; forgetting the hand (another person's
    next) starts it again at the model hand."""
    est = create_estimator("hybr_hier_sa?hand_scale=auto")
    est._observe_scale(1.2 * est.shape.palm + [0.0, 0.0, 400.0])
    assert est._scales and abs(est._scales[0] - 1.2) < 1e-6
    est._scales[:] = [1.2] * (est._scale_frames - 1)
    est._observe_scale(1.2 * est.shape.palm + [0.0, 0.0, 400.0])
    assert abs(est.hand_scale - 1.2) < 1e-6 and abs(est.pso.shape.scale - 1.2) < 1e-6
    est.forget_hand()
    assert est.hand_scale == 1.0 and not est._scales and abs(est.pso.shape.scale - 1.0) < 1e-9


def _round_cone_surface(a: np.ndarray, ra: float, b: np.ndarray, rb: float, step_mm: float = 0.5) -> np.ndarray:
    """Points on the surface of a round cone (circles of radius ra → rb across the axis a → b,
    capped by the half spheres at its ends), about ``step_mm`` apart."""
    v = b - a
    length = float(np.linalg.norm(v))
    u = v / length
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    r_max = max(ra, rb)
    t = np.linspace(0.0, 1.0, max(int(length / step_mm), 2))
    th = np.linspace(0.0, 2 * np.pi, max(int(2 * np.pi * r_max / step_mm), 8), endpoint=False)
    T, TH = np.meshgrid(t, th, indexing="ij")
    r = ra + (rb - ra) * T
    side = (a + T[..., None] * v + r[..., None] * (np.cos(TH)[..., None] * e1 + np.sin(TH)[..., None] * e2))
    caps = []
    for centre, radius, outward in ((a, ra, -u), (b, rb, u)):
        n = max(int(4 * np.pi * radius ** 2 / step_mm ** 2), 50)
        d = np.random.default_rng(0).normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d[d @ outward < 0] -= 2 * np.outer(d[d @ outward < 0] @ outward, outward)   # the outer half
        caps.append(centre + radius * d)
    return np.concatenate([side.reshape(-1, 3), *caps])


@pytest.mark.slow
def test_the_palm_distance_grid_is_the_distance_to_the_rendered_palm():
    """The data term's palm grid, from first principles: at hand-frame points near the palm, the
    grid (a byte a voxel) gives the distance to the surface of the renderer's palm volume (its
    round cones' union, sampled densely here): outside the palm to within the half diagonal of a
    2 mm voxel (the distance is 1-Lipschitz) and the byte's rounding; inside it, the deepest
    cone's depth, at most that much above the distance to the union's surface (where cones
    overlap it is less). A palm mirrored or shifted would not be."""
    from numba import njit

    from hhpe.pipeline.pso import _palm_distance, palm_distance_grid
    from hhpe.replay.render import palm_primitives

    lookup = njit(lambda p, grid, meta: np.array([_palm_distance(q[0], q[1], q[2], grid, meta) for q in p]))
    tau = 10.0
    for shape in (DEFAULT_SHAPE, DEFAULT_SHAPE.with_side("left").scaled(1.2)):
        grid, meta = palm_distance_grid(shape, tau)
        assert grid.dtype == np.uint8 and grid.nbytes < 256 * 1024   # half the L2 cache of a core
        prims = palm_primitives(shape.side, shape.palm_scale) * shape.scale
        a, ra, b, rb = prims[:, 0:3], prims[:, 3], prims[:, 4:7], prims[:, 7]

        def inside(p, a=a, ra=ra, b=b, rb=rb):
            v = b - a
            t = np.clip(np.einsum("pki,ki->pk", p[:, None] - a, v) / np.einsum("ki,ki->k", v, v), 0, 1)
            d = np.linalg.norm(p[:, None] - (a + t[..., None] * v), axis=-1) - (ra + (rb - ra) * t)
            return (d < -1e-6).any(1)

        surface = np.concatenate([_round_cone_surface(a[k], ra[k], b[k], rb[k]) for k in range(len(a))])
        surface = surface[~inside(surface)]        # the union's surface only
        rng = np.random.default_rng(3)
        lo, hi = surface.min(0) - tau, surface.max(0) + tau
        p = rng.uniform(lo, hi, (300, 3))
        exact = np.array([np.linalg.norm(surface - q, axis=1).min() for q in p])
        near = exact < tau - 2.0                  # where the grid is not clipped at τ
        assert near.sum() > 60
        got, exact, inner = lookup(p[near], grid, meta), exact[near], inside(p[near])
        bound = np.sqrt(3.0) + 0.2
        assert np.abs(got - exact)[~inner].max() < bound
        assert (got - exact)[inner].max() < bound
        assert np.abs(got - exact).mean() < 0.6


def test_the_data_term_is_the_sum_of_squared_palm_distances(clean_samples):
    """The palm's data term in the energy (vectorised, float32) is w · Σ_k d_k² over the frame's
    data points, d_k the grid's distance of point k in the particle's hand frame (numpy here)."""
    from hhpe.models.rotation import quat_from_axis_angle
    from hhpe.pipeline.pso import _T_NPTS

    s, crop, truth = clean_samples[0]
    with_data, without = PartialPSO(PSOConfig(temporal=False)), PartialPSO(PSOConfig(temporal=False, data=False))
    for pso in (with_data, without):
        pso.set_shape(s.shape)
        pso.observe(crop)
        pso.layer(0, truth[:6], generations=0)
    c = with_data.config
    fit = with_data._fit
    n = int(fit.terms[_T_NPTS])
    pts, grid, meta = fit.pts[:n], fit.grid, fit.gmeta
    assert n == c.data_points
    rng = np.random.default_rng(4)
    for _ in range(10):
        x = np.concatenate([rng.normal(0, 0.1, 3), rng.normal(0, 8.0, 3)])
        angle = np.linalg.norm(x[:3])
        R = with_data.R0 @ quat_to_matrix(quat_from_axis_angle(x[:3] / angle, np.array(angle)))
        local = (pts - (with_data.t0 + x[3:])) @ R
        idx = np.clip(np.floor((local - meta[:3]) * meta[3] + 0.5).astype(int), 0, np.array(grid.shape) - 1)
        d = grid[idx[:, 0], idx[:, 1], idx[:, 2]] * meta[4]
        expected = c.data_weight / (2 * c.data_sigma_mm ** 2) / n * np.sum(d ** 2)
        got = np.log(without.energy_of(0, x)) - np.log(with_data.energy_of(0, x))
        np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-3)


def test_the_swarms_uniforms_are_lowbias32_in_32_bit_arithmetic():
    """The swarm's counter-based uniforms (32-bit arithmetic, so they vectorise) are the lowbias32
    hash of the counter (Python's integers here), and spread over [0, 1)."""
    from hhpe.pipeline.pso import _hash_uniform

    def lowbias32(x: int) -> float:
        x &= 0xFFFFFFFF
        x ^= x >> 16
        x = (x * 0x7FEB352D) & 0xFFFFFFFF
        x ^= x >> 15
        x = (x * 0x846CA68B) & 0xFFFFFFFF
        x ^= x >> 16
        return x / 2.0 ** 32

    counters = np.random.default_rng(5).integers(0, 2 ** 32, 2000)
    got = np.array([_hash_uniform(np.uint32(c)) for c in counters])
    np.testing.assert_array_equal(got, [lowbias32(int(c)) for c in counters])
    assert got.min() >= 0.0 and got.max() < 1.0 and abs(got.mean() - 0.5) < 0.02
