"""Right is a right hand: chirality from first principles, on the model, the renderer's labels
and a rendered depth image; the same mirrored for a left hand.

The right-hand rule: put the thumb along x and the index finger along y; the middle finger,
bent towards the palm, points along z = x × y. So for a right hand, (thumb-side axis) ×
(distal axis) points out of the palm, and out of the back for a left hand.
"""

from __future__ import annotations

import numpy as np
import pytest

from hhpe.models import hand as H
from hhpe.models.camera import NYU_KINECT
from hhpe.models.rotation import quat_random, quat_to_matrix
from hhpe.replay import render as R
from hhpe.replay.sampler import FRONTAL_LEFT_Q, FRONTAL_Q, gesture_angles
from hhpe.replay.sources import open_source

SIDES = (("right", 1.0), ("left", -1.0))


def _identity_pose(angles: np.ndarray | None = None) -> np.ndarray:
    pose = np.zeros(H.POSE_DIM)
    pose[0] = 1.0
    if angles is not None:
        pose[7:] = angles
    return pose


@pytest.mark.parametrize("side,sign", SIDES)
def test_the_model_has_the_chirality_of_its_side(side, sign):
    shape = H.DEFAULT_SHAPE.with_side(side)
    palm = shape.palm
    thumb_side = palm[H.Joint.INDEX_MCP] - palm[H.Joint.PINKY_MCP]       # radial: towards the thumb
    distal = palm[H.Joint.MIDDLE_MCP] - palm[H.Joint.WRIST]
    normal = np.cross(thumb_side, distal)                                  # out of the palm for a right hand
    assert thumb_side[0] > 0 and distal[1] > 0
    n = normal / np.linalg.norm(normal)
    flat = H.forward_kinematics(_identity_pose(), shape)
    fist = H.forward_kinematics(_identity_pose(gesture_angles("fist")), shape)
    # The fingers flex towards the palm: the side the right-hand rule gives a right hand, the
    # other for a left one. Each finger's root joint flexed by 45° moves its tip mostly along it,
    for f in range(1, 5):
        angles = np.zeros((3, 5, 3))
        angles[0, f, 0] = np.deg2rad(45)
        bent = H.forward_kinematics(_identity_pose(angles.reshape(45)), shape)
        move = bent[15 + f + 1] - flat[15 + f + 1]
        assert sign * (move @ n) > 0.6 * np.linalg.norm(move), f
    # and a fist's fingertips end up in front of the palm.
    assert np.all(sign * ((fist[17:21] - fist[H.Joint.WRIST]) @ n) > 10)
    # The thumb's root stands out on the palm side.
    assert sign * ((palm[H.Joint.THUMB_CMC] - palm[H.Joint.WRIST]) @ normal) > 0
    # The chirality measure (tip − PIP bend; a tight fist's distal phalanges point back, so a claw).
    for gesture in ("claw", "relaxed", "pinch"):
        assert H.chirality(H.forward_kinematics(_identity_pose(gesture_angles(gesture)), shape)) == sign


@pytest.mark.parametrize("side,sign", SIDES)
def test_chirality_survives_any_rotation_and_flips_in_a_mirror(side, sign):
    shape = H.DEFAULT_SHAPE.with_side(side)
    rng = np.random.default_rng(0)
    pose = np.tile(_identity_pose(gesture_angles("claw")), (50, 1))
    pose[:, 0:4] = quat_random(rng, 50)
    pose[:, 4:7] = rng.uniform([-200, -200, 300], [200, 200, 900], (50, 3))
    joints = H.forward_kinematics(pose, shape)
    assert np.all(H.chirality(joints) == sign)
    assert np.all(H.chirality(H.mirror_x(joints)) == -sign)
    # mirror_pose gives the other hand's pose of the mirror image, exactly.
    other = shape.with_side("left" if side == "right" else "right")
    np.testing.assert_allclose(H.forward_kinematics(H.mirror_pose(pose), other), H.mirror_x(joints), atol=1e-9)
    np.testing.assert_allclose(H.mirror_pose(H.mirror_pose(pose))[:, 4:], pose[:, 4:], atol=1e-12)
    # Its rotation is the camera's mirror after the hand frame's: diag(-1, 1, 1) R diag(1, 1, -1).
    mirrored = quat_to_matrix(H.mirror_pose(pose)[:, 0:4])
    np.testing.assert_allclose(mirrored, np.diag([-1.0, 1, 1]) @ quat_to_matrix(pose[:, 0:4]) @ np.diag([1.0, 1, -1]),
                               atol=1e-12)
    assert np.all(H.mirror_pose(pose)[:, 0] >= 0)   # canonical


@pytest.mark.slow
@pytest.mark.parametrize("side,sign", SIDES)
def test_the_renderers_labels_have_the_chirality_of_their_hand(side, sign):
    src = open_source(f"synthetic:nyu?seed=7&frames=120&mode=iid&hand={side}")
    c = H.chirality(np.stack([src[i].joints_mm for i in range(len(src))]))
    c = c[np.isfinite(c)]
    assert c.size > 30 and sign * c.mean() > 0.4
    assert src[0].extras["hand"] == side


def test_right_and_left_sets_are_mirror_images():
    right = open_source("synthetic:nyu-test?frames=6")
    left = open_source("synthetic:nyu-test?frames=6&hand=left")
    for i in range(6):
        np.testing.assert_allclose(right[i].joints_mm, H.mirror_x(left[i].joints_mm), atol=1e-3)


def _thumb_and_pinky_u(side: str, q: np.ndarray) -> tuple[float, float]:
    """Mean image column of the thumb's and of the little finger's pixels, open hand, fingers up."""
    shape = H.DEFAULT_SHAPE.with_side(side)
    pose = np.concatenate([q, [0.0, 60.0, 500.0], gesture_angles("open")])
    out = R.Renderer(NYU_KINECT, R.IDEAL).render(pose, shape=shape)
    u = np.arange(NYU_KINECT.width)[None, :].repeat(NYU_KINECT.height, 0)
    thumb = np.isin(out.labels, [1, 6, 11, 16])      # the bones ending at the thumb's joints
    pinky = np.isin(out.labels, [5, 10, 15, 20])
    assert thumb.sum() > 100 and pinky.sum() > 100
    # The fingers point up in the image (y down): the middle tip above the wrist.
    uv = NYU_KINECT.project(out.joints_mm)
    assert uv[H.Joint.MIDDLE_TIP, 1] < uv[H.Joint.WRIST, 1] - 50
    return float(u[thumb].mean()), float(u[pinky].mean())


@pytest.mark.parametrize("side,sign", SIDES)
def test_a_rendered_hand_showing_its_back_has_its_thumb_on_the_correct_side(side, sign):
    # Back to the camera, fingers up: the palm's normal (z of a right hand, -z of a left) points
    # away from the camera. A right hand seen so has its thumb on the image's left.
    q = FRONTAL_LEFT_Q if side == "right" else FRONTAL_Q
    shape = H.DEFAULT_SHAPE.with_side(side)
    pose = np.concatenate([q, [0.0, 60.0, 500.0], gesture_angles("fist")])
    joints = H.forward_kinematics(pose, shape)
    palm_normal = np.cross(joints[H.Joint.INDEX_MCP] - joints[H.Joint.PINKY_MCP],
                           joints[H.Joint.MIDDLE_MCP] - joints[H.Joint.WRIST]) * sign
    assert palm_normal[2] > 0                      # the palm faces away: the camera sees the back
    thumb_u, pinky_u = _thumb_and_pinky_u(side, q)
    assert sign * (pinky_u - thumb_u) > 40         # right: thumb left of the little finger


@pytest.mark.parametrize("side,sign", SIDES)
def test_a_rendered_hand_showing_its_palm_has_its_thumb_on_the_other_side(side, sign):
    q = FRONTAL_Q if side == "right" else FRONTAL_LEFT_Q
    thumb_u, pinky_u = _thumb_and_pinky_u(side, q)
    assert sign * (thumb_u - pinky_u) > 40
