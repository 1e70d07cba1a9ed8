"""hhpe-record: any source to hhpe's recording format (and a depthai .mcap), errors in one line,
a clean stop on SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_oak import DEV, FakeDevices, _frame

from hhpe.device import oak
from hhpe.device.mcap import check_mcap, open_mcap, read_sidecar
from hhpe.pipeline.cli.record import mcap_path_for, record_main
from hhpe.replay.recording import RecordingSource
from hhpe.replay.synthetic import open_synthetic

TIMEOUT_S = 120.0


def test_record_synthetic_with_mcap(tmp_path, capsys):
    out = tmp_path / "rec"
    assert record_main(["--source", "synthetic:oak?frames=50", "--out", str(out), "--frames", "4", "--mcap"]) == 0
    assert "recorded 4 frames" in capsys.readouterr().out
    want = open_synthetic("oak", frames=50)
    rec = RecordingSource(out)
    assert len(rec) == 4 and rec.fps == 30.0 and rec.device == {"source": "synthetic:oak?frames=50"}
    mcap = mcap_path_for(out)
    assert mcap == tmp_path / "rec.mcap"
    check_mcap(mcap)
    assert read_sidecar(mcap)["frames"] == 4
    replayed = list(open_mcap(mcap))
    for i, (a, b) in enumerate(zip(rec, replayed, strict=True)):
        w = want.read(i)
        np.testing.assert_array_equal(a.depth_mm, w.depth_mm)
        np.testing.assert_array_equal(b.depth_mm, w.depth_mm)
        np.testing.assert_array_equal(a.joints_mm, w.joints_mm)
        assert a.capture_ns == w.capture_ns and b.capture_ns == w.capture_ns // 1000 * 1000
        assert a.intrinsics == b.intrinsics == w.intrinsics


def test_record_a_recording_without_mcap(tmp_path):
    first = tmp_path / "a"
    assert record_main(["--source", "synthetic:clean?frames=2", "--out", str(first), "--quiet"]) == 0
    assert not mcap_path_for(first).exists()
    second = tmp_path / "b"
    assert record_main(["--source", f"replay:{first}", "--out", str(second), "--quiet"]) == 0
    for a, b in zip(RecordingSource(first), RecordingSource(second), strict=True):
        np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
        assert a.capture_ns == b.capture_ns


def test_record_from_an_oak(tmp_path, monkeypatch, capsys):
    # Only finding and opening the device are faked (see test_oak): the session, its depthai
    # queue and the frame conversion are real. The unplug after frame 2 is survived.
    fake = FakeDevices([[DEV]], [[_frame(i) for i in range(3)], [_frame(i) for i in range(3, 6)]])
    monkeypatch.setattr(oak, "find_devices", fake.find)

    def open_device(device_id, config, record_mcap):
        session = fake.open(device_id, config, record_mcap)
        if fake.opens == 1:
            # Deliver the first batch, then unplug once it has been read.
            q = session.queue
            original = session.get

            def get(timeout_s: float):
                msg = original(timeout_s)
                if getattr(get, "n", 0) == 2:
                    q.close()
                get.n = getattr(get, "n", 0) + 1
                return msg

            session.get = get
        return session

    monkeypatch.setattr(oak, "open_device", open_device)
    out = tmp_path / "oak"
    assert record_main(["--source", "oak?backoff=0&attempts=3", "--out", str(out), "--frames", "5"]) == 0
    rec = RecordingSource(out)
    assert len(rec) == 5
    assert [int(f.depth_mm[0, 1]) for f in rec] == [int(_frame(i).depth_mm[0, 1]) for i in range(5)]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["device"]["kind"] == "oak" and meta["device"]["device_id"] == DEV.device_id
    assert fake.mcap_paths == [mcap_path_for(out), tmp_path / "oak.1.mcap"]
    assert "lost" in capsys.readouterr().err


def test_errors_are_one_line_exit_2(tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("x")
    cases = [
        ["--source", "synthetic:oak?frames=2", "--out", str(busy)],
        ["--source", "nonsense:x", "--out", str(tmp_path / "n")],
        ["--source", "synthetic:oak?frames=2", "--out", str(tmp_path / "f"), "--frames", "0"],
        # the SDK's own file comes only from a live RealSense
        ["--source", "synthetic:oak?frames=2", "--out", str(tmp_path / "k"), "--keep-sdk-recording"],
        ["--source", "replay:bag:x.db3", "--out", str(tmp_path / "k"), "--keep-sdk-recording"],
    ]
    if not oak.find_devices():
        cases.append(["--source", "oak", "--out", str(tmp_path / "o")])
    for argv in cases:
        assert record_main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("hhpe-record: error: ") and "\n" not in err, err
    assert not (tmp_path / "n").exists() and not (tmp_path / "o").exists() and not (tmp_path / "k").exists()
    for argv in cases[3:5]:
        assert record_main(argv) == 2
        assert "--keep-sdk-recording needs a live RealSense source" in capsys.readouterr().err


def test_existing_mcap_is_not_overwritten(tmp_path, capsys):
    mcap_path_for(tmp_path / "r").write_bytes(b"old")
    assert record_main(["--source", "synthetic:oak?frames=2", "--out", str(tmp_path / "r"), "--mcap"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert mcap_path_for(tmp_path / "r").read_bytes() == b"old"


@pytest.mark.subprocess
def test_sigterm_stops_cleanly(tmp_path):
    """SIGTERM mid-recording: exit 130, and both files are complete (the .mcap has its footer)."""
    out = tmp_path / "long"
    code = "import sys; from hhpe.pipeline.cli.record import record_main; sys.exit(record_main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, "--source", "synthetic:clean?frames=100000", "--out",
                             str(out), "--mcap", "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        frames = out / "frames.jsonl"
        deadline = time.monotonic() + TIMEOUT_S
        while not (frames.exists() and frames.read_text().count("\n") >= 2):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "hhpe-record wrote nothing"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    assert "(interrupted)" in stdout
    n = len(RecordingSource(out))
    assert n >= 2
    check_mcap(mcap_path_for(out))
    assert len(list(open_mcap(mcap_path_for(out)))) == read_sidecar(mcap_path_for(out))["frames"] == n


@pytest.mark.parametrize("argv", [[], ["--source", "oak"], ["--out", "x"]])
def test_usage_errors(argv):
    with pytest.raises(SystemExit) as e:
        record_main(argv)
    assert e.value.code == 2


@pytest.mark.subprocess
def test_the_oak_scheme_needs_no_depthai_import():
    code = ("import sys, hhpe.device.oak, hhpe.device.mcap, hhpe.pipeline.cli.record, hhpe.pipeline.client; "
            "print('depthai' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=TIMEOUT_S)
    assert out.stdout.strip() == "False", out.stderr


def test_mcap_path_for():
    assert mcap_path_for(Path("/data/rec1")) == Path("/data/rec1.mcap")
    assert mcap_path_for(Path("rec1/")) == Path("rec1.mcap")
