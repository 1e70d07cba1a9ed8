"""The renderer: labels consistent with the depth, sensor physics, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from hhpe.models import hand as H
from hhpe.models.camera import NYU_KINECT, OAK_D_640x400
from hhpe.replay import render as R
from hhpe.replay.sampler import sample_poses


def joint_radius(shape: H.HandShape) -> np.ndarray:
    r = np.empty(21)
    r[0] = R.FOREARM_RADIUS_MM[0] * shape.scale
    r[1:] = shape.radii.reshape(-1)
    # Layer-0 joints sit inside the palm volume: its half thickness there.
    r[1:6] = np.maximum(r[1:6], R.PALM_PRIMS_HAND_MM[:, [3, 7]].max() * shape.scale)
    return r


# Views from any direction hide more joints behind other parts than NYU-like views.
@pytest.mark.parametrize(("regime", "visible"), [("nyu", 0.85), ("full", 0.65)])
def test_rendered_frames_are_consistent_with_their_labels(regime, visible):
    rng = np.random.default_rng(11)
    renderer = R.Renderer(NYU_KINECT, R.IDEAL)
    shape = H.DEFAULT_SHAPE
    radius = joint_radius(shape)
    near = total = 0
    for pose in sample_poses(rng, 40, NYU_KINECT, regime=regime, z_range=(300, 900)):
        out = renderer.render(pose, shape=shape)
        # The hand and its forearm (which covers the wrist from some views).
        hand = (out.labels >= R.HAND_LABELS[0]) & (out.labels <= R.FOREARM)
        uvd = NYU_KINECT.project(out.joints_mm)
        for k, (u, v, z) in enumerate(uvd):
            iu, iv = round(u), round(v)
            if not (0 <= iu < 640 and 0 <= iv < 480):
                continue
            win = (slice(max(iv - 2, 0), iv + 3), slice(max(iu - 2, 0), iu + 3))
            # Onto or next to hand pixels...
            assert hand[win].any(), f"joint {H.JOINT_NAMES[k]} at ({u:.1f}, {v:.1f}) is off the hand"
            d = out.depth_mm[win][hand[win]].astype(float)
            # ...never in front of the surface (every joint is inside or on the hand)...
            assert d.min() <= z + 3.0, f"surface behind joint {H.JOINT_NAMES[k]}"
            # ...and, unless another part hides it, within the finger's thickness (diameter).
            total += 1
            near += np.any(np.abs(d - z) <= 2 * radius[k] + 3.0)
    assert total > 600
    assert near / total > visible


def test_open_hand_facing_the_camera_shows_every_joint_at_its_depth():
    from hhpe.replay.sampler import FRONTAL_Q, gesture_angles

    renderer = R.Renderer(NYU_KINECT, R.IDEAL)
    radius = joint_radius(H.DEFAULT_SHAPE)
    for z in (350.0, 600.0, 880.0):
        pose = np.concatenate([FRONTAL_Q, [0.0, 60.0, z], gesture_angles("open")])
        out = renderer.render(pose)
        for k, (u, v, zj) in enumerate(NYU_KINECT.project(out.joints_mm)):
            iu, iv = round(u), round(v)
            win = (slice(iv - 1, iv + 2), slice(iu - 1, iu + 2))
            d = out.depth_mm[win].astype(float)
            d = d[d > 0]
            assert d.size, H.JOINT_NAMES[k]
            assert np.min(np.abs(d - zj)) <= radius[k] + 2.0, (H.JOINT_NAMES[k], z, d, zj)


def test_ideal_depth_of_a_known_sphere():
    K = NYU_KINECT
    renderer = R.Renderer(K, R.IDEAL)
    pose = np.zeros(52)
    pose[0] = 1.0
    pose[4:7] = [0, 0, 5000]  # the hand far behind, outside the z-buffer's range of interest
    scene = R.Scene(prims=np.array([[0.0, 0, 600, 50, 0, 0, 600, 50]]), prim_labels=np.array([R.CLUTTER], np.uint8))
    out = renderer.render(pose, scene=scene)
    assert out.depth_mm[240, 320] == 550
    assert out.labels[240, 320] == R.CLUTTER
    # Silhouette radius: f * r / sqrt(z^2 - r^2) ≈ 49.2 px.
    row = out.labels[240] == R.CLUTTER
    assert abs(row.sum() - 2 * 49.2) <= 2


def wall_frames(sensor, z, n=4, K=NYU_KINECT):
    renderer = R.Renderer(K, sensor)
    pose = np.zeros(52)
    pose[0] = 1.0
    pose[4:7] = [0, 0, -1000]  # behind the camera: not drawn
    scene = R.Scene(planes=np.array([[0.0, 0, 1, z, 0.0]]), plane_labels=np.array([R.WALL], np.uint8))
    return np.stack([renderer.render(pose, scene=scene, seed=s).depth_mm for s in range(n)])


def test_structured_light_noise_and_steps_grow_with_z_squared():
    near, far = wall_frames(R.KINECT, 700.0), wall_frames(R.KINECT, 1400.0)
    near_ok, far_ok = near[near > 0].astype(float), far[far > 0].astype(float)
    assert abs(np.median(near_ok) - 700) < 3 and abs(np.median(far_ok) - 1400) < 6
    ratio = far_ok.std() / near_ok.std()
    assert 2.5 < ratio < 6.0, ratio
    # Disparity quantisation (1/8 px): depth values come in steps of z² / (f·B·8).
    steps = np.diff(np.unique(far_ok))
    expected = 1400.0**2 / (NYU_KINECT.fx * 75.0 * 8)
    assert np.median(steps) == pytest.approx(expected, rel=0.25)
    # A few dropouts, deterministic per seed.
    assert 0 < (near == 0).mean() < 0.01
    assert np.array_equal(near, wall_frames(R.KINECT, 700.0))


@pytest.mark.parametrize(("sensor", "K", "side"), [(R.KINECT, NYU_KINECT, "left"),
                                                   (R.OAK_STEREO, OAK_D_640x400, "right")])
def test_occlusion_shadow_falls_on_the_emitter_far_side(sensor, K, side):
    renderer = R.Renderer(K, sensor)
    pose = np.zeros(52)
    pose[0] = 1.0
    pose[4:7] = [0, 0, -1000]
    scene = R.Scene(prims=np.array([[0.0, 0, 600, 60, 0, 0, 600, 60]]), prim_labels=np.array([R.CLUTTER], np.uint8),
                    planes=np.array([[0.0, 0, 1, 1500, 0.0]]), plane_labels=np.array([R.WALL], np.uint8))
    out = renderer.render(pose, scene=scene, seed=1)
    v = round(K.cy)
    ball = np.flatnonzero(out.labels[v] == R.CLUTTER)
    left = out.depth_mm[v, ball[0] - 25: ball[0] - 3]
    right = out.depth_mm[v, ball[-1] + 3: ball[-1] + 25]
    # Shadow width: f·B·(1/600 - 1/1500) ≈ 33 px (NYU) / 25 px (OAK).
    shadowed, lit = (left, right) if side == "left" else (right, left)
    assert (shadowed == 0).mean() > 0.9
    assert (lit > 0).mean() > 0.9


def test_render_is_deterministic_by_seed_and_keeps_bone_lengths():
    rng = np.random.default_rng(5)
    pose = sample_poses(rng, 1, NYU_KINECT, regime="nyu")[0]
    renderer = R.Renderer(NYU_KINECT, R.KINECT)
    a = renderer.render(pose, seed=3)
    b = R.Renderer(NYU_KINECT, R.KINECT).render(pose, seed=3)
    c = renderer.render(pose, seed=4)
    assert np.array_equal(a.depth_mm, b.depth_mm) and np.array_equal(a.labels, b.labels)
    assert not np.array_equal(a.depth_mm, c.depth_mm)
    assert a.depth_mm.dtype == np.uint16 and a.depth_mm.shape == (480, 640)
    np.testing.assert_allclose(H.bone_lengths(a.joints_mm), H.reference_bone_lengths(), atol=1e-3)
    # The returned arrays are the caller's: rendering again does not change them.
    saved = a.depth_mm.copy()
    renderer.render(pose, seed=9)
    assert np.array_equal(a.depth_mm, saved)


def test_scene_cache_gives_the_same_frame():
    from hhpe.replay.sampler import DEFAULT_SCENE, sample_scene

    rng = np.random.default_rng(8)
    pose = sample_poses(rng, 1, NYU_KINECT, regime="nyu")[0]
    scene = sample_scene(rng, pose[4:7], np.array([0.0, 1.0, 0.0]), NYU_KINECT, DEFAULT_SCENE)
    # Ideal depth: the cached background is exactly the background.
    r1, r2 = R.Renderer(NYU_KINECT, R.IDEAL), R.Renderer(NYU_KINECT, R.IDEAL)
    first = r1.render(pose, scene=scene, cache_scene=True)
    again = r1.render(pose, scene=scene, cache_scene=True)
    plain = r2.render(pose, scene=scene)
    assert np.array_equal(first.depth_mm, plain.depth_mm) and np.array_equal(again.depth_mm, plain.depth_mm)
    assert np.array_equal(first.labels, plain.labels)
    # With sensor noise: deterministic by seed whatever was rendered before, the same
    # statistics as an uncached frame, fresh noise on the hand.
    k1, k2 = R.Renderer(NYU_KINECT, R.KINECT), R.Renderer(NYU_KINECT, R.KINECT)
    k1.render(pose, scene=scene, cache_scene=True, seed=5)
    a = k1.render(pose, scene=scene, cache_scene=True, seed=1)
    b = k2.render(pose, scene=scene, cache_scene=True, seed=1)
    c = k2.render(pose, scene=scene, cache_scene=True, seed=2)
    u = R.Renderer(NYU_KINECT, R.KINECT).render(pose, scene=scene, seed=1)
    assert np.array_equal(a.depth_mm, b.depth_mm)
    hand = (a.labels >= 1) & (a.labels <= R.HAND_LABELS[1])
    assert not np.array_equal(a.depth_mm[hand], c.depth_mm[hand])
    valid_a, valid_u = a.depth_mm > 0, u.depth_mm > 0
    assert abs(valid_a.mean() - valid_u.mean()) < 0.01
    both = valid_a & valid_u
    diff = a.depth_mm[both].astype(float) - u.depth_mm[both]
    assert abs(np.median(diff)) <= 1.0 and np.mean(np.abs(diff) > 100) < 0.01
