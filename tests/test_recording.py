"""hhpe's recording format: writer → reader round trip, the documented layout, broken input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from dataset_fixtures import expect_error, small_depth, write_png
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import JOINT_NAMES
from hhpe.replay import DatasetFormatError, DatasetNotFoundError, Frame, HhpeError, open_source
from hhpe.replay.recording import (
    RecordingExistsError,
    RecordingSource,
    RecordingWriter,
    joints_from_json,
    joints_to_json,
)

K = Intrinsics(fx=200.0, fy=201.5, cx=80.0, cy=60.0, width=160, height=120)


def _frames(n: int) -> list[Frame]:
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        joints = rng.uniform(-100, 500, (21, 3)).astype(np.float32)
        joints[3] = np.nan                 # a joint without a counterpart
        joints[7, 1] = np.nan              # a single missing coordinate
        frames.append(Frame(depth_mm=small_depth(K.shape, i), intrinsics=K, capture_ns=1_000 + 33_000_000 * i,
                            source="test", index=i, joints_mm=None if i == 1 else joints))
    return frames


@pytest.fixture
def recording(tmp_path: Path) -> tuple[Path, list[Frame]]:
    frames = _frames(3)
    with RecordingWriter(tmp_path / "rec", intrinsics=K, fps=30.0, device={"name": "test", "serial": 7}) as w:
        for f in frames:
            w.write(f)
    return tmp_path / "rec", frames


def test_round_trip(recording):
    directory, frames = recording
    src = RecordingSource(directory)
    assert len(src) == 3 and src.fps == 30.0 and src.device == {"name": "test", "serial": 7}
    assert src.notice is None
    for written, f in zip(frames, src, strict=True):
        np.testing.assert_array_equal(f.depth_mm, written.depth_mm)
        assert f.intrinsics == K and f.capture_ns == written.capture_ns
        assert f.label == str(directory / "depth" / f"{f.index:06d}.png")
        if written.joints_mm is None:
            assert f.joints_mm is None and f.native_layout is None
        else:
            np.testing.assert_array_equal(f.joints_mm, written.joints_mm)  # NaN where NaN, else exact
            assert f.joints_mm.dtype == np.float32 and f.native_layout == "hhpe21"


def test_files_follow_the_documented_layout(recording):
    directory, frames = recording
    meta_text = (directory / "meta.json").read_text()
    assert meta_text.startswith("{\n  ")  # indented
    meta = json.loads(meta_text)
    assert meta["format"] == "hhpe-recording" and meta["version"] == 2
    assert meta["hand"] == "unknown"
    assert meta["intrinsics"] == {"fx": 200.0, "fy": 201.5, "cx": 80.0, "cy": 60.0,
                                  "width": 160, "height": 120}
    assert meta["fps"] == 30.0 and meta["device"] == {"name": "test", "serial": 7}
    assert meta["joint_order"] == list(JOINT_NAMES) and meta["created"].endswith("+00:00")
    lines = (directory / "frames.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert [r["file"] for r in records] == ["depth/000000.png", "depth/000001.png", "depth/000002.png"]
    assert [r["index"] for r in records] == [0, 1, 2]
    assert records[1]["joints_mm"] is None
    joints = records[0]["joints_mm"]
    assert len(joints) == 21 and joints[3] is None and joints[7][1] is None
    assert joints[0] == frames[0].joints_mm[0].tolist()


def test_reads_a_recording_written_by_hand(tmp_path):
    """The format as documented, without hhpe's writer."""
    depth = small_depth((120, 160), 3)
    write_png(tmp_path / "depth" / "000000.png", depth)
    meta = {"format": "hhpe-recording", "version": 1, "intrinsics": K.to_dict(), "fps": None,
            "device": {}, "joint_order": list(JOINT_NAMES), "created": "2026-01-01T00:00:00+00:00"}
    (tmp_path / "meta.json").write_text(json.dumps(meta, indent=2))
    joints = [[float(k), 2.5, 400.0] for k in range(21)]
    joints[0] = None
    (tmp_path / "frames.jsonl").write_text(json.dumps(
        {"index": 0, "file": "depth/000000.png", "capture_ns": 5, "joints_mm": joints}) + "\n")
    src = open_source(f"replay:{tmp_path}")
    assert isinstance(src, RecordingSource) and src.fps is None
    assert src.hand == "unknown"   # version 1 does not say which hand it shows
    f = src[0]
    np.testing.assert_array_equal(f.depth_mm, depth)
    assert f.capture_ns == 5 and np.isnan(f.joints_mm[0]).all() and f.joints_mm[20, 0] == 20.0


@pytest.mark.parametrize("hand", ["right", "left", "unknown"])
def test_the_recorded_hand_reads_back(tmp_path, hand):
    RecordingWriter(tmp_path / "rec", intrinsics=K, hand=hand).close()
    assert RecordingSource(tmp_path / "rec").hand == hand
    with pytest.raises(ValueError, match="hand"):
        RecordingWriter(tmp_path / "other", intrinsics=K, hand="both")


def test_empty_recording(tmp_path):
    RecordingWriter(tmp_path / "rec", intrinsics=K).close()
    assert len(RecordingSource(tmp_path / "rec")) == 0


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float32, (21, 3), elements=st.floats(-1e4, 1e4, width=32) | st.just(float("nan"))))
def test_joints_json_round_trip(joints):
    value = json.loads(json.dumps(joints_to_json(joints), allow_nan=False))
    np.testing.assert_array_equal(joints_from_json(value), joints)


def test_writer_refuses(tmp_path, recording):
    directory, frames = recording
    with pytest.raises(RecordingExistsError, match="not an empty directory") as info:
        RecordingWriter(directory, intrinsics=K)
    assert isinstance(info.value, FileExistsError) and isinstance(info.value, HhpeError)
    (tmp_path / "file").write_text("x")
    with pytest.raises(RecordingExistsError):
        RecordingWriter(tmp_path / "file", intrinsics=K)
    (tmp_path / "empty").mkdir()
    with RecordingWriter(tmp_path / "empty", intrinsics=K) as w:
        other = Intrinsics(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=160, height=120)
        with pytest.raises(ValueError, match="intrinsics"):
            w.write(Frame(depth_mm=frames[0].depth_mm, intrinsics=other, capture_ns=0, source="t", index=0))
        bad = np.full((21, 3), np.inf, np.float32)
        with pytest.raises(ValueError, match="infinite"):
            w.write(Frame(depth_mm=frames[0].depth_mm, intrinsics=K, capture_ns=0, source="t", index=0,
                          joints_mm=bad))
    with pytest.raises(ValueError, match="closed"):
        w.write(frames[0])


def test_uri(recording):
    directory, _ = recording
    assert len(open_source(f"replay:{directory}")) == 3


# -- broken input --------------------------------------------------------------------------------

def test_missing_files(recording):
    directory, _ = recording
    (directory / "frames.jsonl").unlink()
    with expect_error(DatasetNotFoundError, directory / "frames.jsonl", "not found"):
        RecordingSource(directory)
    (directory / "meta.json").unlink()
    with expect_error(DatasetNotFoundError, directory / "meta.json", "not found"):
        RecordingSource(directory)


@pytest.mark.parametrize("edit, words", [
    (lambda m: "{not json", ("not valid JSON",)),
    (lambda m: json.dumps({**m, "format": "other"}), ("not an hhpe-recording",)),
    (lambda m: json.dumps({**m, "version": 3}), ("version 3",)),
    (lambda m: json.dumps({**m, "hand": "ambidextrous"}), ("hand",)),
    (lambda m: json.dumps({k: v for k, v in m.items() if k != "hand"}), ("hand",)),
    (lambda m: json.dumps({**m, "intrinsics": {"fx": 1}}), ("bad intrinsics",)),
    (lambda m: json.dumps({**m, "fps": -1}), ("fps",)),
    (lambda m: json.dumps({**m, "joint_order": m["joint_order"][::-1]}), ("joint_order",)),
])
def test_bad_meta(recording, edit, words):
    directory, _ = recording
    path = directory / "meta.json"
    path.write_text(edit(json.loads(path.read_text())))
    with expect_error(DatasetFormatError, path, *words):
        RecordingSource(directory)


@pytest.mark.parametrize("edit, words", [
    (lambda r: "{broken", ("line 2", "Expecting")),
    (lambda r: json.dumps({**r, "index": 5}), ("line 2", "index is 5")),
    (lambda r: json.dumps({**r, "capture_ns": 1.5}), ("line 2", "capture_ns")),
    (lambda r: json.dumps({**r, "joints_mm": [[1, 2, 3]]}), ("line 2", "21 joints")),
    (lambda r: json.dumps({**r, "joints_mm": [[1.0, 2.0, 3.0]] * 21}).replace("1.0", "NaN", 1),
     ("line 2", "NaN is not JSON")),
    (lambda r: json.dumps({**r, "file": "../x.png"}), ("line 2", "inside the recording")),
    (lambda r: json.dumps({**r, "file": "depth/000000.png"}), ("line 2", "listed twice")),
    (lambda r: json.dumps({**r, "extra": 1}), ("line 2", "keys")),
    (lambda r: "", ("line 2 is blank",)),
])
def test_bad_frame_lines(recording, edit, words):
    directory, _ = recording
    path = directory / "frames.jsonl"
    lines = path.read_text().splitlines()
    lines[1] = edit(json.loads(lines[1]))
    path.write_text("\n".join(lines) + "\n")
    with expect_error(DatasetFormatError, path, *words):
        RecordingSource(directory)


def test_pngs_must_match_the_frames(recording):
    directory, frames = recording
    write_png(directory / "depth" / "000007.png", frames[0].depth_mm)
    with expect_error(DatasetFormatError, directory / "frames.jsonl", "3 frames", "4 PNGs", "000007.png"):
        RecordingSource(directory)
    (directory / "depth" / "000007.png").unlink()
    (directory / "depth" / "000002.png").unlink()
    with expect_error(DatasetFormatError, directory / "frames.jsonl", "line 3", "does not exist"):
        RecordingSource(directory)


def test_a_recording_cut_short_plays_its_complete_frames(recording):
    directory, frames = recording
    assert RecordingSource(directory).notice is None
    # Killed after writing the next frame's PNG, before its line...
    write_png(directory / "depth" / "000003.png", frames[0].depth_mm)
    src = RecordingSource(directory)
    assert len(src) == 3 and "cut short" in src.notice and "000003.png has no line" in src.notice
    # ...or in the middle of writing its line.
    path = directory / "frames.jsonl"
    line = json.loads(path.read_text().splitlines()[-1])
    line.update(index=3, file="depth/000003.png")
    path.write_text(path.read_text() + json.dumps(line)[:25])
    src = RecordingSource(directory)
    assert len(src) == 3 and "incomplete" in src.notice
    np.testing.assert_array_equal(src[2].depth_mm, frames[2].depth_mm)
