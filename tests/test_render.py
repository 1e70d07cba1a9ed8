"""The renderer: labels consistent with the depth, sensor physics, determinism."""

from __future__ import annotations

from dataclasses import replace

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


# -- the sensor families' effects (hhpe.replay.domain, docs/renderer.md) ------------------------

def ball_scene(z_ball=600.0, r=60.0, z_wall=900.0):
    return R.Scene(prims=np.array([[0.0, 0, z_ball, r, 0, 0, z_ball, r]]), prim_labels=np.array([R.CLUTTER], np.uint8),
                   planes=np.array([[0.0, 0, 1, z_wall, 0.0]]), plane_labels=np.array([R.WALL], np.uint8))


def no_hand_pose():
    pose = np.zeros(52)
    pose[0] = 1.0
    pose[4:7] = [0, 0, -1000]   # behind the camera: not drawn
    return pose


def ball_radius_px(K, z, r):
    return K.fx * r / np.sqrt(z * z - r * r)


def render_ball(sensor, seed=1, **kw):
    return R.Renderer(NYU_KINECT, sensor).render(no_hand_pose(), scene=ball_scene(**kw), seed=seed)


@pytest.mark.parametrize("grow", [-2, -1, 1, 2])
def test_silhouettes_grow_or_shrink_by_the_pixels_asked(grow):
    """A ball's silhouette on the ideal sensor has the radius its geometry gives; grown by k px
    the near depths reach k px further out (onto the wall), shrunk by k px k px less far."""
    K = NYU_KINECT
    plain = render_ball(R.IDEAL)
    grown = render_ball(replace(R.IDEAL, grow_px=grow))
    v = round(K.cy)
    near = lambda out: np.flatnonzero((out.depth_mm[v] > 0) & (out.depth_mm[v] < 700))  # noqa: E731
    a, b = near(plain), near(grown)
    assert abs((a[-1] - a[0] + 1) / 2 - ball_radius_px(K, 600.0, 60.0)) <= 1.0
    # Both sides of the silhouette move by exactly |grow| pixels.
    assert a[0] - b[0] == grow and b[-1] - a[-1] == grow
    if grow > 0:   # the grown pixels carry the ball's depth, not a made-up one
        assert np.all(np.abs(grown.depth_mm[v, b[0]:a[0]].astype(float) - plain.depth_mm[v, a[0]]) <= 1)
    else:          # eroded pixels have no depth
        assert np.all(grown.depth_mm[v, a[0]:b[0]] == 0)


def test_coded_light_drops_a_band_beyond_the_shadow_and_pushes_edges_back():
    """Coded light (SR300-like): on the far side of a silhouette, a band of dropouts up to
    band_px wide on both sides of the ball, the projector's shadow on its side as well; within
    halo_px of the edge the depths are pushed back; nothing beyond max_mm."""
    K = NYU_KINECT
    base = replace(R.IDEAL, band_px=6.0, p_band=1.0)
    out = render_ball(base)
    v = round(K.cy)
    ball = np.flatnonzero(out.labels[v] == R.CLUTTER)
    left, right = out.depth_mm[v, ball[0] - 8: ball[0]], out.depth_mm[v, ball[-1] + 1: ball[-1] + 9]
    # Each band pixel is dropped when its distance is under a width drawn in [3, 6]: the first 3
    # always, none beyond 6.
    assert np.all(left[-3:] == 0) and np.all(right[:3] == 0)
    assert np.all(left[:2] > 0) and np.all(right[-2:] > 0)
    # The ball itself keeps its depth.
    assert np.all(out.depth_mm[v, ball[1]: ball[-1]] > 0)
    halo = render_ball(replace(R.IDEAL, halo_px=3, halo_mm=9.0))
    plain = render_ball(R.IDEAL)
    d = halo.depth_mm[v].astype(float) - plain.depth_mm[v]
    centre = round(K.cx)
    assert d[centre] == 0                                       # far from the edge: untouched
    assert d[ball[0]] == pytest.approx(9.0, abs=1) and d[ball[-1]] == pytest.approx(9.0, abs=1)
    # Falling off linearly with the distance to the other side: 1 px → 9, 2 → 6, 3 → 3, 4 → 0.
    assert d[ball[0] + 1] == pytest.approx(6.0, abs=1) and d[ball[0] + 2] == pytest.approx(3.0, abs=1)
    assert d[ball[0] + 3] == 0
    assert d[ball[0] - 1] == pytest.approx(9.0, abs=1)          # the wall's side too
    far = render_ball(replace(R.IDEAL, max_mm=800.0, band_px=1.0, p_band=0.0))
    assert np.all(far.depth_mm[far.labels == R.WALL] == 0) and np.all(far.depth_mm[v, ball[2]:ball[-2]] > 0)


def test_time_of_flight_noise_grows_with_z_not_z_squared_and_casts_no_shadow():
    tof = replace(R.IDEAL, tof_sigma_mm=1.0, tof_sigma_per_m=3.0)
    near, far = wall_frames(tof, 700.0), wall_frames(tof, 1400.0)
    s_near, s_far = near[near > 0].std(), far[far > 0].std()
    # sigma = 1 + 3 z/m: 3.1 mm at 0.7 m, 5.2 mm at 1.4 m (ratio 1.68; structured light's is about 4).
    assert s_near == pytest.approx(3.1, rel=0.1) and s_far == pytest.approx(5.2, rel=0.1)
    assert abs(np.median(near[near > 0]) - 700) <= 1
    out = render_ball(replace(tof, fly_px=2, p_fly=1.0))
    v = round(NYU_KINECT.cy)
    ball = np.flatnonzero(out.labels[v] == R.CLUTTER)
    row = out.depth_mm[v].astype(float)
    # No shadow on either side; the two pixels beyond each edge are flying pixels between the
    # ball's depth and the wall's.
    for side in (row[ball[0] - 2: ball[0]], row[ball[-1] + 1: ball[-1] + 3]):
        assert np.all((side > 600) & (side < 890))
    assert np.all(row[ball[0] - 12: ball[0] - 3] > 880) and np.all(row[ball[-1] + 4: ball[-1] + 12] > 880)


def test_multipath_pushes_concave_corners_back_and_leaves_the_rest():
    """A ball 50 mm in front of a wall: the wall around it receives light by way of the ball and
    reads farther, the more the nearer; the wall far from it, a slanted wall and the convex ball
    read true."""
    mp = replace(R.IDEAL, multipath_mm=10.0, multipath_px=4)
    out = render_ball(mp, z_wall=650.0)
    plain = render_ball(R.IDEAL, z_wall=650.0)
    d = out.depth_mm.astype(float) - plain.depth_mm
    v = round(NYU_KINECT.cy)
    ball = np.flatnonzero(plain.labels[v] == R.CLUTTER)
    left = d[v, ball[0] - 4: ball[0]]
    assert np.all(left >= 1) and np.all(left <= 10) and np.all(np.diff(left) >= 0)
    assert np.all(d[v, ball[0] - 40: ball[0] - 6] == 0) and np.all(d[plain.labels == R.CLUTTER] == 0)
    # A wall at 45° (n = (1, 0, 1)/√2 through z = 800 on the axis).
    slanted = R.Scene(planes=np.array([[0.7071, 0, 0.7071, 0.7071 * 800, 0.0]]),
                      plane_labels=np.array([R.WALL], np.uint8))
    a = R.Renderer(NYU_KINECT, mp).render(no_hand_pose(), scene=slanted).depth_mm.astype(float)
    b = R.Renderer(NYU_KINECT, R.IDEAL).render(no_hand_pose(), scene=slanted).depth_mm.astype(float)
    assert np.abs(a - b)[10:-10, 10:-10].max() <= 1


def test_grazing_surfaces_lose_depth_and_frontal_ones_keep_it():
    """On a sphere the surface turns from the view towards its limb: holes where the cosine is
    under oblique_cos, none where the surface faces the camera."""
    K = NYU_KINECT
    out = render_ball(replace(R.IDEAL, oblique_cos=0.5, p_oblique=1.0), r=120.0)
    uu, vv = np.meshgrid(np.arange(K.width), np.arange(K.height))
    rho = np.hypot(uu - K.cx, vv - K.cy) / ball_radius_px(K, 600.0, 120.0)   # 0 centre .. 1 limb
    ball = out.labels == R.CLUTTER
    # For a sphere seen head-on the surface's cosine to the optical axis is about sqrt(1 - rho²).
    frontal, grazing = ball & (rho < 0.8), ball & (rho > 0.95) & (rho < 0.99)
    assert np.all(out.depth_mm[frontal] > 0)
    assert (out.depth_mm[grazing] == 0).mean() > 0.4


def test_texture_holes_take_the_share_asked_in_blotches():
    out = wall_frames(replace(R.IDEAL, texture_holes=0.25, texture_cell_px=12.0), 800.0, n=2)
    lost = out == 0
    assert lost.mean(axis=(1, 2)) == pytest.approx([0.25, 0.25], abs=0.01)
    assert not np.array_equal(lost[0], lost[1])
    # Blotches, not salt: a lost pixel's right neighbour is lost too most of the time.
    assert (lost[0, :, 1:] & lost[0, :, :-1]).sum() / lost[0].sum() > 0.85


def test_blur_smooths_a_surface_but_not_across_an_edge():
    noisy = replace(R.IDEAL, tof_sigma_mm=3.0)
    a, b = render_ball(noisy), render_ball(replace(noisy, blur_px=1.5, blur_mm=20.0))
    wall = (a.labels == R.WALL) & (a.depth_mm > 0) & (b.depth_mm > 0)
    assert b.depth_mm[wall].std() < 0.5 * a.depth_mm[wall].std()
    v = round(NYU_KINECT.cy)
    ball = np.flatnonzero(a.labels[v] == R.CLUTTER)
    # The wall next to the ball is not pulled towards it (the edge is 300 mm, the range 20 mm).
    assert np.all(b.depth_mm[v, ball[0] - 3: ball[0]] > 880)


def test_a_sensor_given_per_frame_is_the_same_as_a_renderer_of_it():
    pose = sample_poses(np.random.default_rng(2), 1, NYU_KINECT, regime="nyu")[0]
    from hhpe.replay.domain import CODED_LIGHT

    per_frame = R.Renderer(NYU_KINECT, R.KINECT).render(pose, scene=ball_scene(z_wall=1400.0), seed=5,
                                                        sensor=CODED_LIGHT.base)
    own = R.Renderer(NYU_KINECT, CODED_LIGHT.base).render(pose, scene=ball_scene(z_wall=1400.0), seed=5)
    assert np.array_equal(per_frame.depth_mm, own.depth_mm)


# -- drawn hands: the surface agrees with the labels (geometry) -------------------------------

def test_a_drawn_hands_surface_ends_where_its_labels_say():
    """For hands drawn from the wide and the shifted domains (scales 0.66-1.42, bones, palm and
    radii varied), an open hand facing the camera: each finger's rendered surface, back-projected
    from the ideal depth, reaches along the finger from its labelled root exactly as far as the
    sum of the drawn bone lengths (the tip is the end of the finger); and the finger is as wide
    in the image as its drawn radius says. The wrist → middle fingertip length of the labels is
    the drawn hand's."""
    from hhpe.replay import domain as D
    from hhpe.replay.sampler import FRONTAL_Q, gesture_angles

    K = NYU_KINECT
    renderer = R.Renderer(K, R.IDEAL)
    pose = np.concatenate([FRONTAL_Q, [0.0, 60.0, 450.0], gesture_angles("open")])
    uu, vv = np.meshgrid(np.arange(K.width), np.arange(K.height))
    rng = np.random.default_rng(3)
    draws = [D.sample_hand(rng, dist, "right") for dist in (D.WIDE.shape, D.SHIFT.shape) for _ in range(3)]
    assert min(d.shape.scale for d in draws) < 0.8 and max(d.shape.scale for d in draws) > 1.2
    for draw in draws:
        shape = draw.shape
        out = renderer.render(pose, shape=shape, arm=draw.arm)
        z = out.depth_mm.astype(float)
        pts = np.stack([(uu - K.cx) * z / K.fx, (vv - K.cy) * z / K.fy, z], axis=-1)
        j = out.joints_mm.astype(float)
        for c in range(1, 5):                       # index..pinky: straight, in the image plane
            root, tip = j[1 + c], j[16 + c]          # MCP (layer 0) and tip (layer 3)
            axis = (tip - root) / np.linalg.norm(tip - root)
            length = shape.bones[:, c].sum()
            assert np.linalg.norm(tip - root) == pytest.approx(length, abs=1e-3)
            surface = pts[(out.labels == 16 + c) & (out.depth_mm > 0)]
            reach = (surface - root) @ axis
            px_mm = 450.0 / K.fx
            assert length - 2.0 * px_mm - 0.6 <= reach.max() <= length + 0.6, (c, shape.scale, reach.max(), length)
            # Width of the distal bone past the joint's sphere (its area in the image over its
            # length, in pixels): two radii of its cone there (the cone runs from the joint to one
            # tip radius short of the tip), seen at the finger's depth.
            a2, b2 = K.project(np.stack([j[11 + c], tip]))[:, :2]
            seg = b2 - a2
            mask = out.labels == 16 + c
            along = ((np.stack([uu[mask], vv[mask]], axis=-1) - a2) @ seg) / (seg @ seg)
            width_px = np.count_nonzero((along > 0.5) & (along < 0.75)) / (0.25 * np.linalg.norm(seg))
            bone, ra, rb = np.linalg.norm(tip - j[11 + c]), shape.radii[2, c], shape.radii[3, c]
            t = 0.625 * bone / (bone - rb)
            expected_px = 2 * (ra + t * (rb - ra)) * K.fx / tip[2]
            # (A finger centred on a pixel column grows two pixels at a time: ±2 px; a radius 20 %
            # off would be 3-6 px.)
            assert width_px == pytest.approx(expected_px, abs=2.0), (c, width_px, expected_px)
        assert H.bone_lengths(out.joints_mm) == pytest.approx(H.reference_bone_lengths(shape), abs=1e-3)
        wrist_to_tip = np.linalg.norm(j[18] - j[0])
        assert wrist_to_tip == pytest.approx(np.linalg.norm(shape.palm[3]) + shape.bones[:, 2].sum(), abs=2.0)


def test_an_arm_draws_its_flat_forearm_sleeve_and_cuff():
    """A sleeve covers the forearm from where it begins (labelled SLEEVE), its surface nearer the
    camera than the bare arm's by the sleeve's thickness; a flat forearm is wider than thick."""
    from hhpe.replay.sampler import FRONTAL_Q, gesture_angles

    K = NYU_KINECT
    pose = np.concatenate([FRONTAL_Q, [0.0, -40.0, 500.0], gesture_angles("open")])
    renderer = R.Renderer(K, R.IDEAL)
    bare = renderer.render(pose, arm=R.ArmShape(radius_mm=(20.0, 26.0)))
    sleeve = renderer.render(pose, arm=R.ArmShape(radius_mm=(20.0, 26.0), sleeve_from_mm=60.0, sleeve_mm=12.0,
                                                  cuff_mm=6.0))
    flat = renderer.render(pose, arm=R.ArmShape(radius_mm=(20.0, 26.0), width_mm=(10.0, 10.0)))
    # The forearm runs down the image from the wrist (fingers up).
    wrist_uv = K.project(bare.joints_mm[0:1])[0]
    u = round(wrist_uv[0])
    col_bare, col_sleeve = bare.labels[:, u], sleeve.labels[:, u]
    rows = np.flatnonzero(col_sleeve == R.SLEEVE)
    assert rows.size and not np.any(col_bare == R.SLEEVE)
    # It begins 60 mm down the arm (5 mm of the arm's start inside the carpus aside).
    start_mm = (rows.min() - wrist_uv[1]) * 500.0 / K.fy
    assert 35.0 < start_mm < 70.0
    px = K.fy / 500.0
    # The cuff, 20 + 12 + 6 mm round at its rounded edge, stands 6 mm further out than the sleeve
    # past it: measured from the sleeve's centre over the cuff's straight part and beyond it.
    cuff = rows[(rows > rows.min() + 40 * px) & (rows < rows.min() + 62 * px)]
    below = rows[rows > rows.min() + 80 * px]
    d_cuff = np.median(bare.depth_mm[cuff, u].astype(float) - sleeve.depth_mm[cuff, u])
    d_sleeve = np.median(bare.depth_mm[below, u].astype(float) - sleeve.depth_mm[below, u])
    assert d_sleeve == pytest.approx(12.0, abs=2.0) and d_cuff == pytest.approx(18.0, abs=2.0)
    # Flat forearm: 2 × (20 + 10) mm wide (across the image here), as thick as the round one.
    row = round(wrist_uv[1] + 80 * K.fy / 500.0)
    w_flat = np.ptp(np.flatnonzero(flat.labels[row] == R.FOREARM)) * 500.0 / K.fx
    w_bare = np.ptp(np.flatnonzero(bare.labels[row] == R.FOREARM)) * 500.0 / K.fx
    assert w_flat - w_bare == pytest.approx(20.0, abs=4.0)
