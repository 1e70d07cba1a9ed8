"""The built-in default: replay:nyu with no dataset plays the bundled clip through the NYU reader."""

from __future__ import annotations

import numpy as np

from hhpe.models import hand as H
from hhpe.replay import open_source
from hhpe.replay.bundled import CLIP_FRAMES, CLIP_KEYFRAME_EVERY, CLIP_SEED, nyu_clip_root
from hhpe.replay.synthetic import open_synthetic


def test_bundled_clip_plays_through_the_nyu_reader_with_its_labels():
    src = open_source("replay:nyu")
    assert src.notice and "bundled synthetic clip" in src.notice
    assert len(src) == CLIP_FRAMES >= 200
    root = nyu_clip_root()
    # NYU's exact layout: view-1 PNGs numbered from 1 and joint_data.mat in test/.
    assert (root / "test" / "joint_data.mat").is_file()
    assert (root / "test" / "depth_1_0000001.png").is_file()
    assert (root / "test" / f"depth_1_{CLIP_FRAMES:07d}.png").is_file()
    truth = open_synthetic("nyu", seed=CLIP_SEED, frames=CLIP_FRAMES, keyframe_every=CLIP_KEYFRAME_EVERY)
    for i in (0, 1, 100, CLIP_FRAMES - 1):
        f, t = src[i], truth[i]
        assert np.array_equal(f.depth_mm, t.depth_mm)           # the G/B packing round-trips
        np.testing.assert_allclose(f.joints_mm, t.joints_mm, atol=1e-3)  # through y-up xyz and back
        assert f.native_joints_mm.shape == (36, 3) and f.native_layout == "nyu36"
        assert f.capture_ns == i * 33_333_333  # NYU's nominal 30 fps
    # It moves and articulates.
    j = np.stack([src[i].joints_mm for i in range(0, CLIP_FRAMES, 10)])
    assert np.ptp(j[:, 0], axis=0).max() > 50
    angles = H.inverse_kinematics(j)[:, 7:]
    assert np.ptp(angles, axis=0).max() > 0.5
    # A second open reuses the cache.
    assert nyu_clip_root() == root
