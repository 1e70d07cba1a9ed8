"""The hand model: topology, forward/inverse kinematics, limits, Kabsch, numba FK."""

from __future__ import annotations

import numpy as np
import pytest

from hhpe.models import hand as H
from hhpe.models.hand_kernels import forward_kinematics_nb
from hhpe.models.rotation import (
    kabsch,
    matrix_to_quat,
    quat_from_axis_angle,
    quat_mul,
    quat_random,
    quat_to_matrix,
)


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    pose = np.zeros((n, H.POSE_DIM))
    pose[:, 0:4] = quat_random(rng, n)
    pose[:, 4:7] = rng.uniform([-200, -200, 300], [200, 200, 900], (n, 3))
    pose[:, 7:] = rng.uniform(H.POSE_LIMITS[7:, 0], H.POSE_LIMITS[7:, 1], (n, 45))
    return pose


def test_topology_follows_the_paper_index_rule():
    assert H.N_JOINTS == 21 and len(H.BONES) == 20
    assert H.joint_index(0, 0) == H.Joint.WRIST == 0
    for layer in range(4):
        for j in range(1, 6):
            k = H.joint_index(layer, j)
            assert k == 5 * layer + j
            assert H.JOINT_LAYER[k] == layer and H.JOINT_FINGER[k] == j
            assert H.JOINT_PARENT[k] == (0 if layer == 0 else k - 5)
    assert H.LAYER_JOINTS[0] == (0, 1, 2, 3, 4, 5)
    assert H.LAYER_JOINTS[3] == tuple(H.Joint(k) for k in range(16, 21))
    assert H.Joint.THUMB_CMC == 1 and H.Joint.PINKY_TIP == 20
    assert H.JOINT_NAMES[H.Joint.MIDDLE_MCP] == "middle_mcp"
    with pytest.raises(ValueError):
        H.joint_index(2, 0)


@pytest.mark.parametrize("shape", [
    H.DEFAULT_SHAPE,
    H.DEFAULT_SHAPE.scaled(0.8),
    H.HandShape(scale=1.15, bone_scale=np.random.default_rng(3).uniform(0.85, 1.15, (3, 5))),
    H.DEFAULT_SHAPE.with_side("left"),
    H.HandShape(scale=0.9, side="left", bone_scale=np.random.default_rng(4).uniform(0.85, 1.15, (3, 5))),
])
def test_fk_ik_round_trip_and_bone_lengths(shape):
    rng = np.random.default_rng(0)
    pose = random_poses(rng, 400)
    joints = H.forward_kinematics(pose, shape)
    # Bone lengths are exactly those of the shape, whatever the pose.
    np.testing.assert_allclose(H.bone_lengths(joints), np.broadcast_to(H.reference_bone_lengths(shape),
                                                                       (400, 20)), atol=1e-9)
    pose2 = H.inverse_kinematics(joints, shape)
    joints2 = H.forward_kinematics(pose2, shape)
    assert np.abs(joints2 - joints).max() < 1e-4  # mm
    # Twist is 0 within the limits, so the angles themselves come back, within the limits.
    np.testing.assert_allclose(pose2[:, 7:], pose[:, 7:], atol=1e-8)
    assert H.within_limits(pose2).all()


def test_ik_is_a_projection_for_joints_that_are_not_a_hand():
    rng = np.random.default_rng(1)
    joints = H.forward_kinematics(random_poses(rng, 50)) + rng.normal(0, 5, (50, 21, 3))
    pose = H.clamp_pose(H.inverse_kinematics(joints))
    assert H.within_limits(pose).all()
    fixed = H.forward_kinematics(pose)
    np.testing.assert_allclose(H.bone_lengths(fixed), np.broadcast_to(H.reference_bone_lengths(), (50, 20)),
                               atol=1e-9)
    # The palm is the least-squares rigid fit: it moves the noisy palm joints by about the noise.
    assert np.abs(fixed[:, :6] - joints[:, :6]).mean() < 6.0


def test_numba_fk_matches_numpy():
    rng = np.random.default_rng(2)
    pose = random_poses(rng, 64)
    pose[:, 7:] += rng.normal(0, 0.3, (64, 45))  # outside the limits and with twist: same maths
    for shape in (H.DEFAULT_SHAPE, H.DEFAULT_SHAPE.scaled(1.2), H.DEFAULT_SHAPE.with_side("left")):
        np.testing.assert_allclose(forward_kinematics_nb(pose, shape), H.forward_kinematics(pose, shape),
                                   atol=1e-9)
    np.testing.assert_allclose(forward_kinematics_nb(pose[0]), H.forward_kinematics(pose[0]), atol=1e-9)


def test_zero_angles_extend_each_finger_along_its_palm_line():
    pose = np.zeros(H.POSE_DIM)
    pose[0] = 1.0
    j = H.forward_kinematics(pose)
    for f in range(1, 6):
        line = j[f] - j[0]
        for layer in range(1, 4):
            bone = j[5 * layer + f] - j[5 * (layer - 1) + f]
            assert np.allclose(np.cross(line, bone), 0, atol=1e-9) and bone @ line > 0
    # Flexion curls towards the palm: +z in a right hand's frame, -z in a left hand's.
    pose[7 + 15 + 3 * 2] = np.deg2rad(60)  # middle finger, layer 2 (PIP → DIP)
    for side, sign in (("right", 1.0), ("left", -1.0)):
        shape = H.DEFAULT_SHAPE.with_side(side)
        j2 = H.forward_kinematics(pose, shape)
        assert sign * j2[H.Joint.MIDDLE_DIP, 2] > 10


def test_limits_and_clamp():
    lo, hi = H.POSE_LIMITS[7:, 0], H.POSE_LIMITS[7:, 1]
    assert np.all(lo <= hi) and np.all(np.isfinite(H.POSE_LIMITS[7:]))
    twist = H.POSE_LIMITS[7:].reshape(3, 5, 3, 2)[:, :, 2]
    assert np.all(twist == 0)
    pose = np.zeros(H.POSE_DIM)
    pose[0:4] = [2.0, 0, 0, 0]
    pose[7:] = 10.0
    assert not H.within_limits(pose)
    c = H.clamp_pose(pose)
    assert H.within_limits(c) and np.allclose(c[7:], hi)
    assert np.allclose(c[0:4], [1, 0, 0, 0])


def test_hand_shape_validation():
    with pytest.raises(ValueError, match="palm_mm"):
        H.HandShape(palm_mm=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="scale"):
        H.HandShape(scale=float("nan"))
    with pytest.raises(ValueError, match="positive"):
        H.HandShape(bone_scale=-np.ones((3, 5)))
    with pytest.raises(ValueError, match="side"):
        H.HandShape(side="ambidextrous")


def test_kabsch_recovers_random_rigid_transforms():
    rng = np.random.default_rng(4)
    R = quat_to_matrix(quat_random(rng, 200))
    t = rng.normal(0, 300, (200, 3))
    model = rng.normal(0, 50, (200, 6, 3))
    observed = np.einsum("nij,npj->npi", R, model) + t[:, None]
    R2, t2 = kabsch(model, observed)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-7)
    assert np.allclose(np.linalg.det(R2), 1.0)
    # A reflected point set still gives a proper rotation.
    R3, _ = kabsch(model[0], model[0] * [-1, 1, 1])
    assert np.isclose(np.linalg.det(R3), 1.0)


def test_palm_fit_recovers_a_palm_pose():
    rng = np.random.default_rng(5)
    pose = random_poses(rng, 30)
    phi0 = H.fit_palm(H.forward_kinematics(pose))
    q = pose[:, 0:4] * np.sign(pose[:, :1])
    np.testing.assert_allclose(phi0[:, 0:4], q, atol=1e-9)
    np.testing.assert_allclose(phi0[:, 4:7], pose[:, 4:7], atol=1e-7)


def test_quaternions():
    rng = np.random.default_rng(6)
    q = quat_random(rng, 100)
    np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-12)
    a = quat_from_axis_angle(np.array([0.0, 0, 1]), np.array(np.pi / 2))
    np.testing.assert_allclose(quat_to_matrix(a) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(quat_mul(q[0], q[1])), quat_to_matrix(q[0]) @ quat_to_matrix(q[1]),
                               atol=1e-12)


def test_mirror_x():
    p = np.array([[1.0, 2.0, 3.0]])
    assert np.array_equal(H.mirror_x(p), [[-1.0, 2.0, 3.0]])
    assert np.array_equal(H.mirror_x(H.mirror_x(p)), p)
    # A new array, of the dtype asked for (the estimator's float32 joints), the input untouched.
    q = H.mirror_x(p, np.float32)
    assert q.dtype == np.float32 and np.array_equal(q, [[-1.0, 2.0, 3.0]]) and p[0, 0] == 1.0
