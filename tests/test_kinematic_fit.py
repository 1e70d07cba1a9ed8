"""The whole-hand kinematic fit (hhpe.models.kinematic_fit), from first principles: it finds the
pose of exact joints, it is a projection onto the hand's pose space (so it removes noise the
model cannot make), it keeps every bone length and angle limit. (The PSO's chain following a fitted pose:
tests/test_pso.py.)"""

import numpy as np
import pytest

from hhpe.models.hand import (
    DEFAULT_SHAPE,
    LAYER_ROWS,
    POSE_LIMITS,
    bone_lengths,
    clamp_pose,
    forward_kinematics,
    inverse_kinematics,
    reference_bone_lengths,
    within_limits,
)
from hhpe.models.kinematic_fit import PoseFitter


def _random_pose(rng, shape_side="right"):
    p = np.zeros(52)
    q = rng.normal(size=4)
    p[:4] = q / np.linalg.norm(q) * np.sign(q[0])
    p[4:7] = [rng.uniform(-80, 80), rng.uniform(-80, 80), rng.uniform(300, 700)]
    p[7:] = rng.uniform(POSE_LIMITS[7:, 0], POSE_LIMITS[7:, 1])
    return p


@pytest.mark.parametrize("side", ["right", "left"])
def test_exact_joints_are_fitted_exactly_from_a_nearby_start(side):
    shape = DEFAULT_SHAPE.with_side(side)
    fitter = PoseFitter(shape, iters=12)
    rng = np.random.default_rng(1)
    for _ in range(20):
        p = _random_pose(rng)
        truth = forward_kinematics(p, shape)
        start = p.copy()
        start[7:] = np.clip(p[7:] + rng.normal(0, 0.08, size=45), POSE_LIMITS[7:, 0], POSE_LIMITS[7:, 1])
        _, joints, rms = fitter.fit(truth, start)
        assert rms < 0.5
        assert np.abs(joints - truth).max() < 2.0


def test_the_fit_removes_noise_the_hand_model_cannot_make():
    """Joints with isotropic noise: a fit to the hand's pose space (26 free parameters for 63
    coordinates) lands nearer the true joints than the noisy ones, and nearer than placing each
    joint on its parent (inverse kinematics), which carries a parent's error into its children."""
    shape = DEFAULT_SHAPE.with_side("right")
    fitter = PoseFitter(shape)
    rng = np.random.default_rng(2)
    noisy, chained, fitted = [], [], []
    for _ in range(60):
        truth = forward_kinematics(_random_pose(rng), shape)
        target = truth + rng.normal(0, 8.0, size=truth.shape)
        start = clamp_pose(inverse_kinematics(target, shape))
        _, joints, _ = fitter.fit(target, start)
        noisy.append(np.linalg.norm(target - truth, axis=1).mean())
        chained.append(np.linalg.norm(forward_kinematics(start, shape) - truth, axis=1).mean())
        fitted.append(np.linalg.norm(joints - truth, axis=1).mean())
    assert np.mean(fitted) < 0.8 * np.mean(noisy)
    assert np.mean(fitted) < 0.8 * np.mean(chained)


def test_bones_stay_exact_and_angles_within_limits_even_for_a_target_no_hand_can_make():
    shape = DEFAULT_SHAPE.with_side("right").scaled(1.17)
    fitter = PoseFitter(shape)
    rng = np.random.default_rng(3)
    for _ in range(10):
        target = rng.normal(0, 60, size=(21, 3)) + [0, 0, 500]
        start = clamp_pose(inverse_kinematics(target, shape))
        pose, joints, _ = fitter.fit(target, start)
        assert within_limits(pose)
        np.testing.assert_allclose(bone_lengths(joints), reference_bone_lengths(shape), atol=0.01)


def test_joints_of_weight_zero_do_not_pull_and_the_others_are_fitted():
    """Layers 0..1 weighted: whatever layers 2-3's targets are, layers 0..1 come out the same,
    nearer their targets than they started."""
    shape = DEFAULT_SHAPE.with_side("right")
    fitter = PoseFitter(shape)
    rng = np.random.default_rng(4)
    truth = forward_kinematics(_random_pose(rng), shape)
    start = clamp_pose(inverse_kinematics(truth + rng.normal(0, 6, size=truth.shape), shape))
    w = np.zeros(21)
    w[:LAYER_ROWS[1].stop] = 1.0
    n = LAYER_ROWS[1].stop
    other = truth.copy()
    other[n:] += rng.normal(0, 80, size=other[n:].shape)
    _, joints_a, _ = fitter.fit(truth, start, w)
    joints_a = joints_a.copy()
    _, joints_b, _ = fitter.fit(other, start, w)
    np.testing.assert_allclose(joints_a[:n], joints_b[:n], atol=1e-9)
    before = np.linalg.norm(forward_kinematics(start, shape)[:n] - truth[:n], axis=1).mean()
    assert np.linalg.norm(joints_a[:n] - truth[:n], axis=1).mean() < 0.5 * before


def test_bad_targets_and_settings_are_refused():
    fitter = PoseFitter()
    with pytest.raises(ValueError, match="finite"):
        fitter.fit(np.full((21, 3), np.nan), np.r_[1.0, np.zeros(51)])
    with pytest.raises(ValueError, match="iters"):
        PoseFitter(iters=0)
    with pytest.raises(ValueError, match="weights"):
        PoseFitter(weights=np.zeros(21))
