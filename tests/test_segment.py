"""Hand localisation and the metric crop, on rendered frames."""

from __future__ import annotations

import numpy as np

from hhpe.models.camera import NYU_KINECT
from hhpe.pipeline.segment import HandLocator, camera_to_crop, crop_to_camera
from hhpe.replay.sources import open_source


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
