"""Preloaded replays (``hhpe-stream --preload``) and the hand-over time of ``--fast`` frames.

Real recordings on disk (hhpe's own format, PNG depth), a real stream over real ZeroMQ sockets.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from test_stream import _accounted, _config, _ipc, _write_recording

from hhpe.models.camera import Intrinsics
from hhpe.pipeline.stream import Arrival, LatestFrameSlot, Stream, StreamError, run_stream
from hhpe.replay.errors import DatasetFormatError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.sources import IndexedSource, PreloadedSource, Source, open_source


@pytest.fixture(scope="module")
def clip() -> list[Frame]:
    src = open_source("replay:nyu")
    return [src[i] for i in range(6)]


@pytest.fixture
def endpoint():
    ep, d = _ipc()
    yield ep
    shutil.rmtree(d)


class _Counting(IndexedSource):
    """A source that counts its reads and whether it was closed."""

    def __init__(self, inner: IndexedSource) -> None:
        self.inner, self.reads, self.closed = inner, 0, False
        self.name, self.fps = inner.name, inner.fps

    def __len__(self) -> int:
        return len(self.inner)

    def read(self, index: int) -> Frame:
        self.reads += 1
        return self.inner.read(index)

    def close(self) -> None:
        self.closed = True
        self.inner.close()


def test_preloaded_frames_are_the_sources_and_unreadable_ones_stay_errors(tmp_path, clip):
    rec = tmp_path / "rec"
    uri = _write_recording(rec, clip, fps=30.0)
    (rec / "depth" / "000003.png").write_bytes(b"\x89PNG not really")
    src = _Counting(open_source(uri))
    pre = PreloadedSource(src)
    assert src.closed and src.reads == 6 and len(pre) == 6 and pre.fps == 30.0
    assert pre.nbytes == 5 * clip[0].depth_mm.nbytes
    shutil.rmtree(rec)                         # served from memory from now on
    for i in (0, 1, 2, 4, 5):
        f = pre[i]
        np.testing.assert_array_equal(f.depth_mm, clip[i].depth_mm)
        np.testing.assert_allclose(f.joints_mm, clip[i].joints_mm, atol=1e-3)
        assert f.index == i and not f.depth_mm.flags.writeable
    for _ in range(2):                         # the same typed error on every loop
        with pytest.raises(DatasetFormatError, match=r"000003\.png"):
            pre.read(3)


def test_preloading_more_than_allowed_is_refused_before_reading_everything(clip, tmp_path):
    src = _Counting(open_source(_write_recording(tmp_path / "r", clip, fps=30.0)))
    with pytest.raises(SourceError, match=r"needs about .* MB, more than .* allowed.*without preloading"):
        PreloadedSource(src, max_bytes=clip[0].depth_mm.nbytes * 3)
    assert src.reads == 1 and src.closed


def test_a_preloaded_stream_publishes_and_counts_as_the_file_does(tmp_path, clip, endpoint):
    rec = tmp_path / "rec"
    uri = _write_recording(rec, clip, fps=30.0)
    (rec / "depth" / "000002.png").write_bytes(b"\x89PNG not really")
    notices: list[str] = []
    s = run_stream(Stream(_config(uri, endpoint, fast=True, loop=True, frames=12, preload=True),
                          notify=notices.append))
    _accounted(s)
    assert s["frames_in"] == 12 and s["dropped"]["unreadable"] == 2 and s["published"] == 10
    assert any(n.startswith("preloaded 6 frames") for n in notices)


class _Live(Source):
    name = "live-test"
    fps = 30.0

    def __iter__(self) -> Iterator[Frame]:
        yield from ()


def test_preloading_a_live_source_is_a_clear_error(endpoint, registered):
    registered.source("live-test", lambda spec: _Live())
    with pytest.raises(StreamError, match=r"live-test.*cannot be preloaded"):
        Stream(_config("live-test", endpoint, preload=True))


def test_a_fast_frame_is_handed_over_when_the_estimator_takes_it(clip):
    """--fast: the producer reads ahead and the frame waits, ready; its latency starts when the
    estimator takes it, not when it was read."""
    stop = threading.Event()
    slot = LatestFrameSlot(lossless=True)
    read_at = time.perf_counter()
    assert slot.put(Arrival(clip[0], read_at, 0.0), stop) is None
    waiting = threading.Thread(target=slot.put, args=(Arrival(clip[1], read_at, 0.0), stop))
    waiting.start()                                     # the slot is full: this put waits
    time.sleep(0.05)
    assert waiting.is_alive()
    taken_at = time.perf_counter()
    first = slot.take(0.0)
    waiting.join(10)
    assert not waiting.is_alive()
    assert first.frame is clip[0] and first.handed_over_s >= taken_at > read_at
    second = slot.take(10.0)
    assert second.frame is clip[1] and second.handed_over_s > first.handed_over_s


class _Tiny(IndexedSource):
    """1000 blank 8×8 frames: a long replay that costs nothing to hold."""

    name, fps = "tiny-test", 30.0
    K = Intrinsics(fx=10.0, fy=10.0, cx=3.5, cy=3.5, width=8, height=8)

    def __len__(self) -> int:
        return 1000

    def read(self, index: int) -> Frame:
        return Frame(depth_mm=np.zeros((8, 8), np.uint16), intrinsics=self.K, capture_ns=index * 33_333_333,
                     source=self.name, index=index)


def test_a_long_preload_reports_its_progress_and_streams(endpoint, registered):
    registered.source("tiny-test", lambda spec: _Tiny())
    notices: list[str] = []
    s = run_stream(Stream(_config("tiny-test", endpoint, fast=True, frames=3, preload=True), notify=notices.append))
    steps = [n for n in notices if n.startswith("preloading tiny-test:")]
    assert len(steps) == 10 and steps[-1] == "preloading tiny-test: 1000 of 1000 frames"
    assert any(n.startswith("preloaded 1000 frames") for n in notices)
    _accounted(s)
    assert s["frames_in"] == 3 and s["statuses"]["no_hand"] == 3
