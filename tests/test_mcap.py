"""depthai .mcap recordings without hardware: host-only RecordMessage → ReplayMessage round trips.

The files are written here, from synthetic frames, through the same host pipeline hhpe-record
uses; replay goes through depthai's ReplayMessage. Values, order and timestamps must match
exactly (timestamps to the microsecond: depthai's Python API resolution).
"""

from __future__ import annotations

import json
import struct
import threading
from pathlib import Path

import numpy as np
import pytest

from hhpe.device.mcap import (
    McapExistsError,
    McapSource,
    McapWriter,
    check_mcap,
    mcap_from_spec,
    mcap_message_count,
    open_mcap,
    read_sidecar,
    sidecar_path,
    write_sidecar,
)
from hhpe.device.oak import import_depthai, ns_timedelta
from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.sources import SourceSpec
from hhpe.replay.synthetic import open_synthetic

N_FRAMES = 10


@pytest.fixture(scope="module")
def synthetic_frames() -> list[Frame]:
    src = open_synthetic("oak", frames=N_FRAMES)
    return [src.read(i) for i in range(N_FRAMES)]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, synthetic_frames) -> Path:
    path = tmp_path_factory.mktemp("mcap") / "clip.mcap"
    with McapWriter(path, fps=30.0, device={"kind": "synthetic", "preset": "oak"}, hand="right") as w:
        for f in synthetic_frames:
            w.write(f)
    assert w.count == N_FRAMES
    return path


@pytest.mark.slow
def test_round_trip_values_order_timing(recorded, synthetic_frames):
    check_mcap(recorded)
    assert mcap_message_count(recorded) == N_FRAMES
    src = open_mcap(recorded)
    assert src.message_count == N_FRAMES and src.notice is None
    assert src.fps == 30.0 and src.device == {"kind": "synthetic", "preset": "oak"} and src.hand == "right"
    assert src.expected_frames == N_FRAMES
    frames = list(src)
    assert len(frames) == N_FRAMES
    for i, (got, want) in enumerate(zip(frames, synthetic_frames, strict=True)):
        assert got.index == i and got.extras["sequence_num"] == want.index
        np.testing.assert_array_equal(got.depth_mm, want.depth_mm)
        assert got.depth_mm.dtype == np.uint16
        assert got.intrinsics == want.intrinsics          # from the frame's own transformation
        assert got.capture_ns == want.capture_ns // 1000 * 1000
        assert got.extras["device_timestamp_ns"] == got.capture_ns
        assert got.source == "replay:mcap" and got.joints_mm is None
    # Iterating again replays the file again.
    again = list(src)
    assert [f.capture_ns for f in again] == [f.capture_ns for f in frames]


def test_paced_replay_delivers_the_same_frames(recorded, synthetic_frames):
    src = open_mcap(recorded, paced=True)
    got = []
    for f in src:
        got.append(f)
        if len(got) == 3:
            break
    for g, w in zip(got, synthetic_frames, strict=False):
        np.testing.assert_array_equal(g.depth_mm, w.depth_mm)
        assert g.capture_ns == w.capture_ns // 1000 * 1000


def test_sidecar_intrinsics_when_frames_carry_none(tmp_path):
    dai = import_depthai()
    k = Intrinsics(fx=100.0, fy=101.0, cx=15.5, cy=9.5, width=32, height=20)
    path = tmp_path / "bare.mcap"
    with McapWriter(path) as w:
        for i in range(3):
            msg = dai.ImgFrame()
            msg.setCvFrame(np.full((20, 32), 500 + i, np.uint16), dai.ImgFrame.Type.RAW16)
            msg.setSequenceNum(i)
            msg.setTimestamp(ns_timedelta(1_000_000 * i))
            w.write_message(msg)   # no transformation: no intrinsics in the file
    assert read_sidecar(path)["intrinsics"] is None
    with pytest.raises(SourceError, match="no intrinsics"):
        list(open_mcap(path))
    write_sidecar(path, intrinsics=k, fps=None, device=None, frames=3)
    frames = list(open_mcap(path))
    assert [f.intrinsics for f in frames] == [k] * 3
    assert [int(f.depth_mm[0, 0]) for f in frames] == [500, 501, 502]
    assert [f.capture_ns for f in frames] == [0, 1_000_000, 2_000_000]


def test_non_depth_messages_are_refused(tmp_path):
    dai = import_depthai()
    path = tmp_path / "rgb.mcap"
    with McapWriter(path) as w:
        msg = dai.ImgFrame()
        msg.setCvFrame(np.zeros((8, 8), np.uint8), dai.ImgFrame.Type.GRAY8)
        w.write_message(msg)
    with pytest.raises(SourceError, match="not RAW16"):
        list(open_mcap(path))


def test_close_from_another_thread_ends_the_replay(recorded):
    src = open_mcap(recorded, paced=True)
    it = iter(src)
    next(it)
    done = threading.Event()

    def drain() -> None:
        for _ in it:
            pass
        done.set()

    t = threading.Thread(target=drain)
    t.start()
    src.close()
    t.join(timeout=60)
    assert done.is_set()


def test_broken_files(tmp_path, recorded):
    with pytest.raises(DatasetNotFoundError):
        open_mcap(tmp_path / "missing.mcap")
    (tmp_path / "text.mcap").write_text("not an mcap")
    with pytest.raises(DatasetFormatError, match="not an MCAP"):
        open_mcap(tmp_path / "text.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded.read_bytes()[: recorded.stat().st_size // 2])
    with pytest.raises(DatasetFormatError, match="incomplete"):
        open_mcap(cut)
    bad_sidecar = tmp_path / "side.mcap"
    bad_sidecar.write_bytes(recorded.read_bytes())
    sidecar_path(bad_sidecar).write_text(json.dumps({"format": "something else"}))
    with pytest.raises(DatasetFormatError, match="hhpe-mcap-sidecar"):
        open_mcap(bad_sidecar)
    sidecar_path(bad_sidecar).write_text(json.dumps({"format": "hhpe-mcap-sidecar", "version": 1, "fps": -1}))
    with pytest.raises(DatasetFormatError, match="fps"):
        open_mcap(bad_sidecar)
    sidecar_path(bad_sidecar).write_text(json.dumps({"format": "hhpe-mcap-sidecar", "version": 2, "hand": "both"}))
    with pytest.raises(DatasetFormatError, match="hand"):
        open_mcap(bad_sidecar)
    # A version-1 sidecar (before the hand was recorded) still reads, its hand unknown.
    sidecar_path(bad_sidecar).write_text(json.dumps({"format": "hhpe-mcap-sidecar", "version": 1, "fps": 30}))
    assert open_mcap(bad_sidecar).hand == "unknown"


def test_writer_refuses_to_overwrite(recorded, tmp_path, synthetic_frames):
    with pytest.raises(McapExistsError):
        McapWriter(recorded)
    with pytest.raises(SourceError, match="does not exist"):
        McapWriter(tmp_path / "no" / "such.mcap")
    w = McapWriter(tmp_path / "closed.mcap")
    w.close()
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.write(synthetic_frames[0])


@pytest.mark.slow
def test_short_files_keep_their_last_frames(tmp_path, synthetic_frames):
    # ReplayMessage with setLoop(False) closes its queue right after the last message, dropping
    # what the reader has not taken yet; this failed for about 1 in 7 files before the fix.
    for trial in range(12):
        n = 1 + trial % 3
        path = tmp_path / f"short{trial}.mcap"
        with McapWriter(path) as w:
            for f in synthetic_frames[:n]:
                w.write(f)
        got = list(open_mcap(path))
        assert [f.extras["sequence_num"] for f in got] == list(range(n))


def test_a_file_without_statistics_falls_back(tmp_path, recorded, synthetic_frames):
    data = bytearray(recorded.read_bytes())
    # Rename the Statistics record (opcode 0x0b) in the summary to an opcode readers skip.
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    pos = summary_start
    while data[pos] != 0x0B:
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    data[pos] = 0x80
    path = tmp_path / "nostats.mcap"
    path.write_bytes(bytes(data))
    assert mcap_message_count(path) is None
    src = open_mcap(path)
    assert src.notice and "statistics" in src.notice
    got = list(src)
    assert 1 <= len(got) <= N_FRAMES       # setLoop(False) may lose the last frames
    for g, w in zip(got, synthetic_frames, strict=False):
        np.testing.assert_array_equal(g.depth_mm, w.depth_mm)


def test_a_recording_without_sidecar_still_replays(tmp_path, recorded, synthetic_frames):
    copy = tmp_path / "nosidecar.mcap"
    copy.write_bytes(recorded.read_bytes())
    src = open_mcap(copy)
    assert src.fps is None and src.device == {}
    first = next(iter(src))
    assert first.intrinsics == synthetic_frames[0].intrinsics
    src.close()


def test_mcap_from_spec(recorded):
    spec = SourceSpec(uri=f"replay:{recorded}?paced=1", scheme="replay", path=str(recorded), options={"paced": "1"})
    src = mcap_from_spec(spec)
    assert isinstance(src, McapSource) and src.paced
    assert not mcap_from_spec(SourceSpec(uri=f"replay:{recorded}", scheme="replay", path=str(recorded))).paced
    with pytest.raises(SourceError, match="paced"):
        mcap_from_spec(SourceSpec(uri="x", scheme="replay", path=str(recorded), options={"paced": "maybe"}))
    with pytest.raises(SourceError, match="unknown option"):
        mcap_from_spec(SourceSpec(uri="x", scheme="replay", path=str(recorded), options={"loop": "1"}))
