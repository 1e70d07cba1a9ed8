"""The built-in default: replay:nyu with no dataset plays the bundled clip through the NYU reader."""

from __future__ import annotations

import fcntl
import os
import threading
import time

import numpy as np
import pytest

from hhpe.models import hand as H
from hhpe.pipeline.bench import bench_cold_halves, first_pose_s
from hhpe.replay import bundled as B
from hhpe.replay import open_source
from hhpe.replay.bundled import (
    CLIP_FRAMES,
    CLIP_KEYFRAME_EVERY,
    CLIP_SEED,
    FollowedClip,
    clip_rendered,
    nyu_clip_root,
    rendering_elsewhere,
    start_rendering,
)
from hhpe.replay.errors import DatasetNotFoundError
from hhpe.replay.nyu import write_nyu_split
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


def _fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HHPE_CACHE_DIR", str(tmp_path / "cache"))
    return open_synthetic("nyu", seed=CLIP_SEED, frames=CLIP_FRAMES, keyframe_every=CLIP_KEYFRAME_EVERY)


def _same_frame(f, t):
    assert np.array_equal(f.depth_mm, t.depth_mm)
    np.testing.assert_allclose(f.joints_mm, t.joints_mm, atol=1e-3)


@pytest.mark.subprocess
@pytest.mark.slow
def test_a_first_run_plays_the_clip_while_a_child_renders_it(tmp_path, monkeypatch):
    """... and the child's hook (the stream's: kernels compiled after the first frames) failing
    is written to the child's log, the clip rendered all the same."""
    truth = _fresh_cache(tmp_path, monkeypatch)
    child = start_rendering(after_urgent="hhpe.replay.bundled:no_such_hook")
    assert child is not None and rendering_elsewhere()   # the lock is the child's from its start
    try:
        src = open_source("replay:nyu")   # at once: it follows the rendering
        assert isinstance(src, FollowedClip) and len(src) == CLIP_FRAMES
        _same_frame(src[0], truth[0])
        # The first frame came long before the last: 240 frames take the renderer seconds.
        assert not clip_rendered()
        assert start_rendering() is None   # one renderer at a time
        for i in (1, 2, 100, CLIP_FRAMES - 1):
            _same_frame(src[i], truth[i])
    finally:
        assert child.wait(timeout=300) == 0
    assert clip_rendered() and not rendering_elsewhere()
    assert sorted(p.name for p in nyu_clip_root().iterdir()) == ["hhpe-clip.json", "test"]
    assert not [p for p in (nyu_clip_root() / "test").iterdir() if p.name.startswith(".")]  # no partial file
    assert "hhpe.replay.bundled:no_such_hook failed (AttributeError" in B.render_log().read_text()


def test_a_renderer_hook_must_be_a_function_of_hhpe(tmp_path, monkeypatch):
    _fresh_cache(tmp_path, monkeypatch)
    for bad in ("os:system", "hhpe.pipeline.warmup", "compile_ahead"):
        with pytest.raises(ValueError, match=r"not an 'hhpe\.module:function' name"):
            start_rendering(after_urgent=bad)
    assert not rendering_elsewhere()   # nothing started


@pytest.mark.slow
def test_a_renderer_that_stops_mid_clip_is_named_and_the_next_open_renders_the_clip(tmp_path, monkeypatch):
    truth = _fresh_cache(tmp_path, monkeypatch)
    fd = B._open_lock()
    fcntl.flock(fd, fcntl.LOCK_EX)   # a renderer that wrote the labels and two frames, then was killed
    joints = np.stack([truth.joints_mm(i) for i in range(CLIP_FRAMES)])
    with pytest.raises(ValueError, match="2 depth frames"):
        write_nyu_split(B._clip_dir(), "test", (truth[i].depth_mm for i in range(2)), joints)
    src = open_source("replay:nyu")
    assert isinstance(src, FollowedClip)
    _same_frame(src[1], truth[1])
    os.close(fd)
    with pytest.raises(DatasetNotFoundError, match=r"depth_1_0000151\.png: .*renderer stopped"):
        src[150]
    again = open_source("replay:nyu")   # no renderer, no complete clip: this process renders it
    assert clip_rendered() and not isinstance(again, FollowedClip)
    _same_frame(again[150], truth[150])
    _same_frame(src[150], truth[150])   # the follower reads it now too: the same bytes


def test_closing_a_follower_ends_its_wait_naming_the_frame(tmp_path, monkeypatch):
    truth = _fresh_cache(tmp_path, monkeypatch)
    fd = B._open_lock()
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        joints = np.stack([truth.joints_mm(i) for i in range(CLIP_FRAMES)])
        with pytest.raises(ValueError, match="1 depth frames"):
            write_nyu_split(B._clip_dir(), "test", (truth[i].depth_mm for i in range(1)), joints)
        src = open_source("replay:nyu")
        got: list[BaseException] = []

        def read():
            try:
                src.read(5)
            except DatasetNotFoundError as e:
                got.append(e)

        t = threading.Thread(target=read)
        t.start()
        time.sleep(0.2)
        assert t.is_alive()   # waiting for frame 5, which a live renderer has yet to write
        src.close()
        t.join(5)
        assert not t.is_alive() and "depth_1_0000006.png" in str(got[0]) and "closed" in str(got[0])
    finally:
        os.close(fd)


@pytest.mark.subprocess
@pytest.mark.slow
def test_a_stream_that_ends_before_its_clip_is_rendered_leaves_the_clip_whole(tmp_path, monkeypatch):
    monkeypatch.setenv("HHPE_CACHE_DIR", str(tmp_path / "cache"))
    first = first_pose_s("hier_sa", source="replay:nyu", frames=2, numba_cache=None)   # exit code 0, or it raises
    told = [line for line in first.stderr.splitlines() if "first run:" in line]
    assert len(told) == 1 and "bundled clip" in told[0], first.stderr
    # Two frames streamed long before 240 were rendered; closing the stream waited for the rest.
    assert clip_rendered() and not rendering_elsewhere()
    assert len(open_source("replay:nyu")) == CLIP_FRAMES


@pytest.mark.subprocess
@pytest.mark.slow
def test_the_first_runs_halves_come_in_order():
    """The renderer writes the clip's labels, then its first frame, then the rest (each later in
    wall and CPU time); the stream alone reaches its first pose."""
    h = bench_cold_halves("hier_sa")
    r = h["renderer"]
    assert list(r) == ["labels", "first_frame", "clip"]
    for a, b in (("labels", "first_frame"), ("first_frame", "clip")):
        assert 0 < r[a]["wall_s"] <= r[b]["wall_s"] and 0 < r[a]["cpu_s"] <= r[b]["cpu_s"]
    assert 0 < h["stream"]["cpu_s"] and 0 < h["stream"]["wall_s"]
