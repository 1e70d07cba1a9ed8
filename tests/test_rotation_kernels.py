"""The numba rotation kernels (hhpe.models.rotation_kernels) against the numpy ones of
hhpe.models.rotation: one convention, the same results, from first principles where they exist."""

from __future__ import annotations

import numpy as np

from hhpe.models.rotation import kabsch, matrix_to_quat, quat_random, quat_to_matrix, rot_x, rot_y, rot_z
from hhpe.models.rotation_kernels import kabsch_nb, matrix_to_quat_nb, quat_to_matrix_nb


def _rotations() -> np.ndarray:
    """Uniform rotations, and those that take each branch of Shepperd's method: a half turn about
    each axis (trace −1, the largest diagonal entry x, y, z) and the identity."""
    rng = np.random.default_rng(11)
    half = [rot_x(np.pi * 0.97), rot_y(np.pi * 0.97), rot_z(np.pi * 0.97), np.eye(3)]
    return np.concatenate([quat_to_matrix(quat_random(rng, 300)), np.stack(half)])


def test_quaternions_agree_and_rotate_vectors_as_the_matrices_do():
    R_all = _rotations()
    q_np = matrix_to_quat(R_all)
    for R, q_ref in zip(R_all, q_np, strict=True):
        q = np.empty(4)
        matrix_to_quat_nb(R, q)
        np.testing.assert_allclose(q, q_ref, atol=1e-12)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        M = np.empty((3, 3))
        quat_to_matrix_nb(*(2.5 * q), M)          # normalised inside, as the numpy one does
        np.testing.assert_allclose(M, R, atol=1e-12)
        np.testing.assert_allclose(M, quat_to_matrix(2.5 * q), atol=1e-15)
    M = np.empty((3, 3))
    quat_to_matrix_nb(0.0, 0.0, 0.0, 0.0, M)      # no rotation at all: the identity
    np.testing.assert_array_equal(M, np.eye(3))


def test_kabsch_agrees_and_recovers_rigid_transforms():
    rng = np.random.default_rng(12)
    R_all = _rotations()
    t_all = rng.normal(0, 300, (len(R_all), 3))
    R2, t2 = np.empty((3, 3)), np.empty(3)
    for R, t in zip(R_all, t_all, strict=True):
        model = rng.normal(0, 50, (6, 3))
        observed = model @ R.T + t
        kabsch_nb(model, observed, R2, t2)                         # exact points: the exact transform
        np.testing.assert_allclose(R2, R, atol=1e-9)
        np.testing.assert_allclose(t2, t, atol=1e-7)
        noisy = observed + rng.normal(0, 5.0, observed.shape)       # 5 mm noise: the same least squares
        kabsch_nb(model, noisy, R2, t2)
        R_ref, t_ref = kabsch(model, noisy)
        np.testing.assert_allclose(R2, R_ref, atol=1e-9)
        np.testing.assert_allclose(t2, t_ref, atol=1e-7)
    model = rng.normal(0, 50, (6, 3))
    kabsch_nb(model, model * [-1, 1, 1], R2, t2)                   # a mirror image: still a proper rotation
    assert np.isclose(np.linalg.det(R2), 1.0)
    np.testing.assert_allclose(R2, kabsch(model, model * [-1, 1, 1])[0], atol=1e-9)


def test_rodrigues_is_the_axis_angle_rotation():
    """exp([ω]×) turns by |ω| about ω/|ω|: the quaternion of that axis and angle gives the same
    matrix; a rotation vector of zero is the identity."""
    from hhpe.models.rotation import quat_from_axis_angle
    from hhpe.models.rotation_kernels import rodrigues_nb

    rng = np.random.default_rng(12)
    M = np.empty((3, 3))
    for w in np.concatenate([rng.normal(0, 1.2, (50, 3)), [[0.0, 0.0, 0.0], [1e-13, 0.0, 0.0]]]):
        rodrigues_nb(w[0], w[1], w[2], M)
        angle = np.linalg.norm(w)
        axis = w / angle if angle > 0 else np.array([1.0, 0.0, 0.0])
        np.testing.assert_allclose(M, quat_to_matrix(quat_from_axis_angle(axis, angle)), atol=1e-12)
