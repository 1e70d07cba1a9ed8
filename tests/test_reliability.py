"""The stream under faults, driven as a real ``hhpe-stream`` process: replay files removed while it
plays, subscribers that come and go, and bad frames in the replay. Each run must end cleanly
(exit code 0) with exact accounting: frames in = published + dropped.

Overload, a stalled subscriber, an unreachable Rerun viewer, an unreadable frame and a camera
that disappears are covered in tests/test_stream.py. No timing assertions: every wait is bounded.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np
import pytest
from processes import finish

from hhpe.pipeline.client import subscribe
from hhpe.replay.frame import Frame
from hhpe.replay.recording import RecordingWriter
from hhpe.replay.sources import open_source

TIMEOUT_S = 120.0
_STREAM = "from hhpe.pipeline.cli.stream import stream_main; raise SystemExit(stream_main())"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _record(path: Path, depths: list[np.ndarray], *, fps: float, like: Frame) -> Path:
    with RecordingWriter(path, intrinsics=like.intrinsics, fps=fps, device={"name": "reliability"}) as w:
        for i, d in enumerate(depths):
            w.write(Frame(depth_mm=d, intrinsics=like.intrinsics, capture_ns=int(i * 1e9 / fps), source="test",
                          index=i))
    return path


@pytest.fixture(scope="module")
def clip_frames():
    src = open_source("replay:nyu")
    return [src[i] for i in range(4)]


def _stream(source: str, endpoint: str, summary: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _STREAM, "--source", source, "--variant", "hier_sa",
                             "--rerun", "off", "--zmq-bind", endpoint, "--summary-json", str(summary),
                             "--status-every", "0", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    return finish(proc, TIMEOUT_S)


def _accounted(s: dict) -> None:
    assert s["frames_in"] == s["published"] + sum(s["dropped"].values()), s
    assert sum(s["statuses"].values()) == s["published"]


@pytest.mark.subprocess
@pytest.mark.parametrize("remove", ["some_pngs", "the_directory"])
def test_replay_files_removed_mid_stream_are_dropped_and_counted(tmp_path, clip_frames, remove):
    n = 60
    rec = _record(tmp_path / "rec", [clip_frames[i % len(clip_frames)].depth_mm for i in range(n)], fps=60.0,
                  like=clip_frames[0])
    endpoint = f"tcp://127.0.0.1:{_port()}"
    summary = tmp_path / "summary.json"
    with subscribe(endpoint, timeout_s=TIMEOUT_S) as sub:
        proc = _stream(f"replay:{rec}", endpoint, summary, "--wait-subscriber", "60")
        try:
            first = next(sub)                      # it is streaming: now pull files from under it
            if remove == "some_pngs":
                for i in range(20, n):
                    (rec / "depth" / f"{i:06d}.png").unlink()
            else:
                shutil.rmtree(rec)
        finally:
            code, _, err = _finish(proc)
    assert code == 0, err
    s = json.loads(summary.read_text())
    _accounted(s)
    assert s["frames_in"] == n and s["end"] == "end_of_source"
    assert first.frame_index < 20
    assert s["dropped"]["unreadable"] >= 1 and s["published"] >= 1
    assert "dropped unreadable frame" in err


@pytest.mark.subprocess
def test_subscribers_that_come_and_go_see_ordered_messages_and_the_stream_goes_on(tmp_path, clip_frames):
    endpoint = f"tcp://127.0.0.1:{_port()}"
    summary = tmp_path / "summary.json"
    proc = _stream("replay:nyu", endpoint, summary, "--fast", "--loop", "--frames", "200", "--wait-subscriber", "60")
    sessions = []
    try:
        for k in range(5):
            with subscribe(endpoint, timeout_s=TIMEOUT_S if k == 0 else 5.0) as sub:
                seqs = [m.seq for _, m in zip(range(5 + 3 * k), sub, strict=False)]
            if not seqs:
                break                              # the stream ended while we were away
            sessions.append(seqs)
    finally:
        code, _, err = _finish(proc)
    assert code == 0, err
    s = json.loads(summary.read_text())
    _accounted(s)
    assert s["frames_in"] == 200 and sum(s["dropped"].values()) == 0 and s["published"] == 200
    assert len(sessions) >= 2
    for seqs in sessions:
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)   # in order, none twice
    assert all(a[-1] < b[0] for a, b in pairwise(sessions))   # each later session: later messages


@pytest.mark.subprocess
def test_bad_frames_in_a_replay_are_published_and_the_stream_goes_on(tmp_path, clip_frames):
    real = clip_frames[0].depth_mm
    W = real.shape[1]
    border = np.zeros_like(real)
    border[:, : W // 2] = real[:, W // 2:]              # the hand's scene shifted half out of view
    wall = np.full_like(real, 800)
    spikes = real.copy()
    spikes[np.random.default_rng(0).random(real.shape) < 0.1] = 65535
    two = np.minimum(np.where(real > 0, real, 65535), np.where(cv2.flip(real, 1) > 0, cv2.flip(real, 1) + 150, 65535))
    two[two == 65535] = 0
    frames = {"real": real, "zeros": np.zeros_like(real), "far": np.full_like(real, 65535), "border": border,
              "wall": wall, "spikes": spikes, "two_hands": two.astype(np.uint16), "real_again": real}
    rec = _record(tmp_path / "bad", list(frames.values()), fps=30.0, like=clip_frames[0])
    endpoint = f"tcp://127.0.0.1:{_port()}"
    summary = tmp_path / "summary.json"
    with subscribe(endpoint, timeout_s=TIMEOUT_S) as sub:
        proc = _stream(f"replay:{rec}", endpoint, summary, "--fast", "--wait-subscriber", "60")
        try:
            got = {m.frame_index: m for _, m in zip(range(len(frames)), sub, strict=False)}
        finally:
            code, _, err = _finish(proc)
    assert code == 0, err
    s = json.loads(summary.read_text())
    _accounted(s)
    assert s["published"] == len(frames) and sorted(got) == list(range(len(frames)))
    names = list(frames)
    for i, m in got.items():
        assert m.joints.shape == (21, 3)
        assert m.status in ("ok", "degraded", "no_hand", "no_pose"), names[i]
        assert np.all(np.isfinite(m.joints)) == (m.status in ("ok", "degraded")), names[i]
    assert got[names.index("zeros")].status == "no_hand" and got[names.index("far")].status == "no_hand"
    assert got[names.index("real_again")].status in ("ok", "degraded")
