"""Hand localisation and the metric crop, on rendered frames."""

from __future__ import annotations

import numpy as np
import pytest

from hhpe.models.camera import NYU_KINECT
from hhpe.pipeline.segment import HandLocator, LocateConfig, camera_to_crop, crop_to_camera
from hhpe.replay.sources import open_source


@pytest.mark.slow
def test_locator_finds_the_hand_and_the_crop_holds_it():
    src = open_source("synthetic:nyu?seed=31&frames=60&mode=iid")
    loc = HandLocator()
    inside = found = 0
    for i in range(60):
        f = src[i]
        crop = loc(f.depth_mm, f.intrinsics)
        if crop is None:
            continue
        found += 1
        palm = f.joints_mm[[0, 2, 3, 4, 5]].mean(axis=0)
        assert np.linalg.norm(crop.centre_mm - palm) < 150, i
        j = crop.to_crop(f.joints_mm)
        inside += np.all(np.abs(j) <= 1.0)
        assert crop.image.shape == (64, 64) and crop.image.min() >= -1 and crop.image.max() <= 1
        # The hand is in the crop: pixels nearer than the background.
        assert (crop.image < 0.9).mean() > 0.05
    assert found >= 55 and inside / found > 0.8


def test_no_hand_frames():
    loc = HandLocator()
    assert loc(np.zeros((480, 640), np.uint16), NYU_KINECT) is None
    wall = np.full((480, 640), 2500, np.uint16)  # beyond the working range
    assert loc(wall, NYU_KINECT) is None
    speckle = np.zeros((480, 640), np.uint16)
    speckle[::97, ::89] = 600  # isolated flying pixels are not a hand
    assert loc(speckle, NYU_KINECT) is None


def test_a_speck_in_front_of_the_hand_does_not_hide_it():
    # Flying pixels nearer than the hand (a few grid pixels, too few to be a hand) used to make
    # their depth bin "the nearest surface" and the frame a "no hand"; the hand behind them is found.
    src = open_source("synthetic:nyu?seed=31&frames=8&mode=iid")
    loc = HandLocator()
    for i in range(8):
        f = src[i]
        centre = loc.locate(f.depth_mm, f.intrinsics)
        if centre is None:
            continue
        near = int(f.depth_mm[f.depth_mm > 0].min())
        depth = f.depth_mm.copy()
        u = 8 if centre[0] > 0 else 620   # a corner away from the hand
        depth[8:20, u:u + 12] = near - 60    # 3x3 grid pixels, in front of everything
        moved = loc.locate(depth, f.intrinsics)
        assert moved is not None, i
        np.testing.assert_allclose(moved, centre, atol=1e-6)
        # The speck alone (the hand removed) is still no hand.
        alone = np.zeros_like(depth)
        alone[8:20, u:u + 12] = near - 60
        assert loc.locate(alone, f.intrinsics) is None


def test_crop_coordinates_round_trip():
    rng = np.random.default_rng(3)
    centre = np.array([30.0, -20.0, 600.0])
    p = centre + rng.normal(0, 80, (21, 3))
    q = camera_to_crop(p, centre, 300.0, NYU_KINECT)
    np.testing.assert_allclose(crop_to_camera(q, centre, 300.0, NYU_KINECT), p, atol=1e-9)
    np.testing.assert_allclose(camera_to_crop(centre[None], centre, 300.0, NYU_KINECT), 0, atol=1e-12)


def _two_hands(z_left: int, z_right: int | None) -> np.ndarray:
    """Two hand-sized slabs (about 90 × 120 mm at 600 mm) on no background; None: the left one only."""
    depth = np.zeros((480, 640), np.uint16)
    depth[180:300, 100:190] = z_left
    if z_right is not None:
        depth[180:300, 450:540] = z_right
    return depth


def _side(centre) -> str:
    return "left" if NYU_KINECT.project(centre)[0] < 320 else "right"


def test_tracking_keeps_the_hand_when_another_blob_scores_about_as_well():
    loc = HandLocator()
    assert _side(loc.locate(_two_hands(600, 590), NYU_KINECT)) == "right"    # the nearer, all else equal
    loc.reset()
    assert _side(loc.locate(_two_hands(600, None), NYU_KINECT)) == "left"
    assert _side(loc.locate(_two_hands(600, 590), NYU_KINECT)) == "left"     # tracked
    assert loc.last_info["tracked"] == 1.0
    # Clearly better elsewhere (200 mm nearer): the full search wins even when tracking.
    assert _side(loc.locate(_two_hands(600, 400), NYU_KINECT)) == "right"
    loc.reset()
    loc.locate(_two_hands(600, None), NYU_KINECT)
    loc.reset()                                                                 # forgets the hand
    assert _side(loc.locate(_two_hands(600, 590), NYU_KINECT)) == "right"
    # A frame with no hand forgets it too.
    loc.locate(_two_hands(600, None), NYU_KINECT)
    assert loc.locate(np.zeros((480, 640), np.uint16), NYU_KINECT) is None
    assert _side(loc.locate(_two_hands(600, 590), NYU_KINECT)) == "right"
    off = HandLocator(LocateConfig(track=False))
    off.locate(_two_hands(600, None), NYU_KINECT)
    assert _side(off.locate(_two_hands(600, 590), NYU_KINECT)) == "right"


def test_a_blob_that_goes_on_loses_to_one_that_ends_freely():
    # A surface receding from the camera (an arm coming at it from the image corner, a body cut by
    # the band) is nearer than the hand but does not end in depth edges.
    depth = _two_hands(600, None)
    ramp = np.linspace(560, 900, 300).astype(np.uint16)      # 340 mm deep over 300 px: cut by the band
    depth[180:480, 400:640] = ramp[:, None]
    loc = HandLocator()
    assert _side(loc.locate(depth, NYU_KINECT)) == "left"
    assert loc.last_info["free"] > 0.9


def test_tracked_stream_is_localised_near_the_palm():
    src = open_source("synthetic:nyu?seed=5&frames=200")
    loc = HandLocator()
    for i in range(0, 200, 4):
        f = src[i]
        centre = loc.locate(f.depth_mm, f.intrinsics)
        assert centre is not None, i
        palm = f.joints_mm[[0, 2, 3, 4, 5]].mean(axis=0)
        assert np.linalg.norm(centre - palm) < 150, i


def test_a_ball_beside_the_hand_loses_to_the_hand():
    # An open hand (a palm with five fingers, ~1 mm a pixel at 600 mm) and, beside it and 20 mm
    # nearer, a ball of about twice its area: both end freely, both are big enough to be a hand, and
    # nearness favours the ball. The ball is convex (outline²/area of a disc, ~20); the hand's
    # fingers and the gaps between them make its outline far longer for its area.
    depth = np.zeros((480, 640), np.uint16)
    palm = (slice(250, 340), slice(120, 200))          # 90 x 80 px
    depth[palm] = 600
    for k in range(4):                                  # four fingers, 14 px wide, 4 px apart
        depth[180:250, 122 + 19 * k: 136 + 19 * k] = 600
    depth[280:300, 200:250] = 600                       # the thumb, sideways
    v, u = np.mgrid[:480, :640]
    depth[(v - 290) ** 2 + (u - 450) ** 2 <= 70 ** 2] = 580
    loc = HandLocator(LocateConfig(track=False))
    centre = loc.locate(depth, NYU_KINECT)
    uv = NYU_KINECT.project(centre[None])[0]
    assert 110 <= uv[0] <= 250 and 170 <= uv[1] <= 345, uv
    # Without the convexity factor the ball wins: the test sees the factor at work.
    flat = HandLocator(LocateConfig(track=False, convex_factor=1.0))
    uv = NYU_KINECT.project(flat.locate(depth, NYU_KINECT)[None])[0]
    assert np.hypot(uv[0] - 450, uv[1] - 290) < 40, uv


def _open_hand(depth: np.ndarray, z: int, *, u0: int, v0: int) -> None:
    """Paint an upright open hand at depth ``z`` (~1 mm a pixel at 600 mm): a 90 x 80 px palm whose
    top-left corner is (u0, v0), four fingers 14 px wide and 70 px long above it, a thumb sideways."""
    depth[v0:v0 + 90, u0:u0 + 80] = z
    for k in range(4):
        depth[v0 - 70:v0, u0 + 2 + 19 * k: u0 + 16 + 19 * k] = z
    depth[v0 + 30:v0 + 50, u0 + 80:u0 + 130] = z


def test_the_centre_is_not_pulled_onto_another_thing_in_the_cube():
    # An open hand and, 60 mm behind it (a depth jump: another blob) and overlapping its cube, a
    # head-sized disc. The hand wins the score, but the refinement used to take every pixel of the
    # cube within 120 mm of the hand's depth, the disc included, and the centre slid onto the disc.
    depth = np.zeros((480, 640), np.uint16)
    v, u = np.mgrid[:480, :640]
    depth[(v - 300) ** 2 + (u - 310) ** 2 <= 75 ** 2] = 660
    _open_hand(depth, 600, u0=120, v0=250)
    hand = depth == 600
    loc = HandLocator(LocateConfig(track=False))
    uv = NYU_KINECT.project(loc.locate(depth, NYU_KINECT)[None])[0]
    hu, hv = u[hand].mean(), v[hand].mean()
    # What the old refinement averaged: everything valid within ±150 mm (~150 px) of the hand.
    near = (depth > 0) & (np.abs(u - hu) < 150) & (np.abs(v - hv) < 150)
    assert u[near].mean() - hu > 50
    assert np.hypot(uv[0] - hu, uv[1] - hv) < 25, (uv, hu, hv)


def test_a_hand_at_the_end_of_a_long_arm_is_found_at_the_end():
    # A forearm lying sideways across the view at the hand's depth, from the image border to an
    # open hand: the near part is mostly arm and its mean lies on the arm, ~170 mm from the palm.
    # Walked from where the blob is cut (the border), the hand is its far end.
    depth = np.zeros((480, 640), np.uint16)
    depth[255:325, 0:400] = 600                          # the forearm, 70 px (~70 mm) wide
    _open_hand(depth, 600, u0=400, v0=240)
    palm_u, palm_v = 440, 285
    loc = HandLocator(LocateConfig(track=False))
    uv = NYU_KINECT.project(loc.locate(depth, NYU_KINECT)[None])[0]
    assert loc.last_info["arm"] == 1.0
    assert np.hypot(uv[0] - palm_u, uv[1] - palm_v) < 60, uv
    # Without the rule, the centre stays on the arm: the test sees the rule at work.
    off = HandLocator(LocateConfig(track=False, arm_reach_mm=1e9))
    uv = NYU_KINECT.project(off.locate(depth, NYU_KINECT)[None])[0]
    assert off.last_info["arm"] == 0.0 and palm_u - uv[0] > 120, uv


def test_a_raised_hand_is_not_taken_for_an_arm():
    # An open hand whose forearm goes away from the camera: the near part is cut where the arm
    # leaves it, but its mean is within a hand's reach of its far end; the rule leaves it.
    depth = np.zeros((480, 640), np.uint16)
    _open_hand(depth, 600, u0=280, v0=200)
    ramp = np.linspace(600, 1000, 190).astype(np.uint16)
    depth[290:480, 290:350] = ramp[:, None]               # the forearm, receding to 1 m
    loc = HandLocator(LocateConfig(track=False))
    uv = NYU_KINECT.project(loc.locate(depth, NYU_KINECT)[None])[0]
    assert loc.last_info["arm"] == 0.0
    assert np.hypot(uv[0] - 320, uv[1] - 245) < 40, uv


def test_holes_in_a_ball_do_not_make_it_a_hand():
    # A stereo sensor leaves holes where a surface has no texture. A ball riddled with them has a
    # long outline around the holes; filled, its outline is a disc's (outline²/area ~20), and the
    # open hand beside it, 20 mm farther, still wins.
    depth = np.zeros((480, 640), np.uint16)
    v, u = np.mgrid[:480, :640]
    ball = (v - 290) ** 2 + (u - 450) ** 2 <= 70 ** 2
    depth[ball] = 580
    depth[ball & (v % 16 < 8) & (u % 16 < 8)] = 0          # 8 x 8 px holes, every 16 px
    _open_hand(depth, 600, u0=120, v0=250)
    loc = HandLocator(LocateConfig(track=False))
    uv = NYU_KINECT.project(loc.locate(depth, NYU_KINECT)[None])[0]
    assert 110 <= uv[0] <= 260 and 170 <= uv[1] <= 345, uv
    # The holes are the ball's own: its outline around them is over four times a disc's,
    # and the localiser took the ball while it counted that outline.
    holes = ball & (depth == 0)
    outline = np.sum(holes[1:] != holes[:-1]) + np.sum(holes[:, 1:] != holes[:, :-1])
    assert outline > 4 * 2 * np.pi * 70
