"""The stream: real processes, sockets and files.

End to end, hhpe-stream runs as a subprocess on the labelled bundled clip while hhpe-listen
subscribes in another process; the .rrd it writes is read back. In-process runs (the same
runtime, real ZeroMQ sockets) cover overload, budgets, the hand, smoothing and bad frames.
No timing assertions: waits are bounded by generous timeouts and readiness is signalled.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import typing
from pathlib import Path

import numpy as np
import pytest
from processes import finish
from test_oak import DEV, FakeDevices

from hhpe.device import oak
from hhpe.models.hand import mirror_x
from hhpe.pipeline.client import subscribe
from hhpe.pipeline.estimator import Estimate, HierSA, VariantOptionError
from hhpe.pipeline.measure import PERCENTILE_KEYS
from hhpe.pipeline.mirror import HandMirror
from hhpe.pipeline.smooth import OneEuroParams
from hhpe.pipeline.stream import (
    DEFAULT_VARIANT,
    Arrival,
    Budgets,
    LatestFrameSlot,
    Stream,
    StreamConfig,
    StreamError,
    run_stream,
    stay_awake,
)
from hhpe.pipeline.wire import STATUSES, StatusMessage
from hhpe.pipeline.zmq_sink import ZmqSink
from hhpe.replay.frame import Frame
from hhpe.replay.recording import RecordingWriter
from hhpe.replay.sources import open_source

TIMEOUT_S = 120.0   # generous: only reached when something is broken
STREAM = "import sys; from hhpe.pipeline.cli.stream import stream_main; sys.exit(stream_main(sys.argv[1:]))"
LISTEN = "import sys; from hhpe.pipeline.cli.record import listen_main; sys.exit(listen_main(sys.argv[1:]))"
E2E_FRAMES = 24


def _ipc() -> tuple[str, Path]:
    d = Path(tempfile.mkdtemp(prefix="hhpe-", dir="/tmp"))   # ipc paths: at most 107 characters
    return f"ipc://{d / 's'}", d


@pytest.fixture
def endpoint():
    ep, d = _ipc()
    yield ep
    for p in d.iterdir():
        p.unlink()
    d.rmdir()


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return {**env, "PYTHONUNBUFFERED": "1", "DEPTHAI_LEVEL": "error"}


def _finish(proc: subprocess.Popen, timeout_s: float = TIMEOUT_S) -> tuple[int, str, str]:
    return finish(proc, timeout_s)


def _config(source: str, endpoint: str, **kw) -> StreamConfig:
    return StreamConfig(source=source, variant=kw.pop("variant", "hier_sa"), zmq_bind=endpoint, rerun="off", **kw)


def _accounted(s: dict) -> None:
    assert s["frames_in"] == s["published"] + sum(s["dropped"].values()), s


# -- end to end: hhpe-stream and hhpe-listen in two processes -----------------------------------

@pytest.fixture(scope="module")
def e2e(tmp_path_factory):
    """hhpe-stream on the labelled bundled clip (--fast), hhpe-listen recording what it receives."""
    tmp = tmp_path_factory.mktemp("e2e")
    ep, d = _ipc()
    listener = subprocess.Popen([sys.executable, "-c", LISTEN, "--endpoint", ep, "--count", str(E2E_FRAMES),
                                 "--out", str(tmp / "got.jsonl"), "--timeout", str(TIMEOUT_S), "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    stream = subprocess.Popen([sys.executable, "-c", STREAM, "--source", "replay:nyu", "--variant", "hier_sa",
                               "--frames", str(E2E_FRAMES), "--fast", "--rerun", f"save:{tmp / 'run.rrd'}",
                               "--summary-json", str(tmp / "summary.json"), "--zmq-bind", ep,
                               "--wait-subscriber", str(TIMEOUT_S)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=tmp)
    s_rc, s_out, s_err = _finish(stream)
    l_rc, _, l_err = _finish(listener)
    for p in d.iterdir():
        p.unlink()
    d.rmdir()
    assert s_rc == 0, s_err
    assert l_rc == 0, l_err
    records = [json.loads(line) for line in (tmp / "got.jsonl").read_text().splitlines()]
    return {"records": records, "summary": json.loads((tmp / "summary.json").read_text()), "stdout": s_out,
            "stderr": s_err, "rrd": tmp / "run.rrd"}


@pytest.mark.subprocess
def test_subscriber_receives_every_frame_with_seq_status_shapes_and_errors(e2e):
    records = e2e["records"]
    assert len(records) == E2E_FRAMES
    headers = [r["header"] for r in records]
    assert [h["seq"] for h in headers] == list(range(E2E_FRAMES))           # --fast: nothing dropped
    assert [h["frame_index"] for h in headers] == list(range(E2E_FRAMES))
    assert all(h["source"] == "replay:nyu" and h["variant"] == "hier_sa" for h in headers)
    assert all(h["hand"] == "right" for h in headers)     # NYU's hand, the source says, no --hand
    assert {h["status"] for h in headers} <= set(STATUSES)
    assert sum(h["status"] in ("ok", "degraded") for h in headers) >= E2E_FRAMES // 2
    for r in records:
        h = r["header"]
        assert h["dtype"] == "<f4" and h["shape"] == [21, 3] and h["units"] == "mm"
        assert len(r["joints_mm"]) == 21
        assert {"total", "wait", "estimate", "segment"} <= set(h["latency_ms"])
        if h["status"] in ("ok", "degraded"):
            assert all(len(j) == 3 for j in r["joints_mm"])
            assert 0.0 < h["error_mm"] < 60.0        # Hier_SA: about 11 mm on this clip
        else:
            assert all(j is None for j in r["joints_mm"]) and h.get("error_mm") is None
        assert h["latency_ms"]["total"] >= h["latency_ms"]["estimate"]


@pytest.mark.subprocess
def test_summary_accounts_for_every_frame(e2e):
    s, headers = e2e["summary"], [r["header"] for r in e2e["records"]]
    assert s["frames_in"] == s["published"] == E2E_FRAMES
    _accounted(s)
    assert s["end"] == "frame_limit" and s["variant"] == "hier_sa"
    assert sum(s["statuses"].values()) == s["published"]
    assert s["statuses"]["no_hand"] == sum(h["status"] == "no_hand" for h in headers)
    for stage in ("total", "wait", "estimate", "segment", "publish", "read", "rerun"):
        p = s["latency_ms"][stage]
        assert tuple(p) == PERCENTILE_KEYS, stage
        assert 0 <= p["p50_ms"] <= p["p90_ms"] <= p["p99_ms"] <= p["max_ms"], stage
    assert s["latency_ms"]["total"]["n"] == s["published"]       # one total per message
    assert set(s["budget_misses"]) == set(s["latency_ms"]) and "total" in s["budget_misses"]
    errors = [h["error_mm"] for h in headers if h.get("error_mm") is not None]
    assert s["mean_error_mm"] == pytest.approx(np.mean(errors), abs=0.01)
    assert s["error_frames"] == len(errors)
    assert f"frames in {E2E_FRAMES} = published {E2E_FRAMES}" in e2e["stdout"]
    assert "mean joint error" in e2e["stdout"]


@pytest.mark.subprocess
def test_rrd_holds_what_the_stream_logged(e2e):
    import pyarrow as pa
    import rerun.chunk as rc

    by_entity: dict[str, list] = {}
    for chunk in rc.RrdReader(e2e["rrd"]).stream().to_chunks():
        if not chunk.is_static:
            by_entity.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())

    def frames(entity: str) -> list[int]:
        return sorted(v for b in by_entity[entity] for v in b.column("frame").cast(pa.int64()).to_pylist())

    headers = [r["header"] for r in e2e["records"]]
    with_hand = [h["frame_index"] for h in headers if h["status"] in ("ok", "degraded")]
    with_error = [h["frame_index"] for h in headers if h.get("error_mm") is not None]
    assert frames("/latency/total") == list(range(E2E_FRAMES))
    assert frames("/latency/stages") == list(range(E2E_FRAMES))
    assert frames("/latency/budget") == list(range(E2E_FRAMES))
    budgets = [v for b in by_entity["/latency/budget"] for (v,) in b.column("Scalars:scalars").to_pylist()]
    assert budgets == [pytest.approx(e2e["summary"]["budget_total_ms"], abs=1e-3)] * E2E_FRAMES
    assert frames("/accuracy/error_mm") == with_error
    # The clip is labelled: the truth is drawn beside the estimate on every frame.
    assert frames("/world/hand/truth") == list(range(E2E_FRAMES))
    # Every frame logs the depth image, unless a newer frame was already waiting (never with --fast,
    # where the producer waits for the estimator).
    assert frames("/world/camera/depth") == list(range(E2E_FRAMES))
    assert set(with_hand) <= set(frames("/world/hand/joints"))
    assert set(with_hand) <= set(frames("/world/hand/points"))
    assert e2e["summary"]["rerun"]["frames_logged"] == E2E_FRAMES
    # The logged skeleton is the published one.
    logged = {}
    for b in by_entity["/world/hand/joints"]:
        if "Points3D:positions" in b.schema.names:
            rows = zip(b.column("frame").cast(pa.int64()).to_pylist(), b.column("Points3D:positions").to_pylist(),
                       strict=True)
            logged.update({f: p for f, p in rows if p is not None})
    for k in with_hand:
        np.testing.assert_allclose(np.array(logged[k], dtype=np.float32),
                                   np.array(e2e["records"][k]["joints_mm"], dtype=np.float32), atol=0.01)


# -- the README's first command ----------------------------------------------------------------

@pytest.mark.subprocess
def test_first_command_default_variant_no_display_ends_with_a_summary(tmp_path, endpoint):
    """`hhpe-stream --source replay:nyu` (here cut to 12 frames): paced, the default variant (or the
    notice of its fallback), an .rrd in the working directory without a display, a summary."""
    from hhpe.pipeline.estimator import available_variants

    proc = subprocess.Popen([sys.executable, "-c", STREAM, "--source", "replay:nyu", "--frames", "12",
                             "--zmq-bind", endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=tmp_path)
    rc, out, err = _finish(proc)
    assert rc == 0, err
    variant = DEFAULT_VARIANT if DEFAULT_VARIANT in available_variants() else "hier_sa"
    assert f"replay:nyu with {variant} (right hand): --frames reached" in out
    if variant != DEFAULT_VARIANT:
        assert f"variant {DEFAULT_VARIANT} is not available" in err
    assert "frames in 12 = published" in out and "latency ms" in out
    rrd = list(tmp_path.glob("hhpe-*.rrd"))
    assert len(rrd) == 1 and f"Rerun: writing {rrd[0].name}" in err


# -- shutdown, missing camera --------------------------------------------------------------------

def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rpartition(")")[2].split()[1]) == pid:
                out.append(int(entry))
    return out


@pytest.mark.subprocess
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_mid_stream_exits_cleanly_with_the_summary(tmp_path, endpoint, sig):
    summary = tmp_path / "s.json"
    proc = subprocess.Popen([sys.executable, "-c", STREAM, "--source", "replay:nyu", "--variant", "hier_sa",
                             "--loop", "--rerun", f"save:{tmp_path / 'x.rrd'}", "--summary-json", str(summary),
                             "--zmq-bind", endpoint, "--status-every", "0.2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        with subscribe(endpoint, timeout_s=TIMEOUT_S) as messages:
            got = [next(messages) for _ in range(30)]     # a second: the status line has ticked
        assert [m.seq for m in got] == sorted(m.seq for m in got)
        assert _children(proc.pid) == []          # nothing to orphan
        proc.send_signal(sig)
        rc, out, err = _finish(proc, timeout_s=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 130, err
    assert "Traceback" not in err
    assert "in," in err and "fps" in err and "budget misses" in err       # the status line
    s = json.loads(summary.read_text())
    assert s["end"] == "interrupted" and s["published"] >= 30
    _accounted(s)
    assert "interrupted" in out and "frames in" in out
    import rerun.chunk as rc_

    assert any(c.entity_path == "/latency/total" for c in rc_.RrdReader(tmp_path / "x.rrd").stream().to_chunks())


@pytest.mark.subprocess
def test_missing_camera_is_one_line_and_nonzero(endpoint):
    proc = subprocess.Popen([sys.executable, "-c", STREAM, "--source", "oak", "--rerun", "off", "--zmq-bind",
                             endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    rc, _, err = _finish(proc, timeout_s=60)
    assert rc == 2
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("hhpe-stream: error: oak: no OAK device found"), err


def test_bad_options_are_typed_errors(tmp_path, endpoint, capsys):
    from hhpe.pipeline.cli.stream import stream_main

    assert stream_main(["--source", "replay:/nonexistent", "--rerun", "off", "--zmq-bind", endpoint]) == 2
    assert stream_main(["--frames", "0", "--rerun", "off", "--zmq-bind", endpoint]) == 2
    assert stream_main(["--summary-json", str(tmp_path / "no" / "s.json"), "--zmq-bind", endpoint]) == 2
    assert stream_main(["--zmq-bind", "tcp://0.0.0.0:5599", "--rerun", "off", "--frames", "1"]) == 2
    lines = capsys.readouterr().err.splitlines()
    err = [line for line in lines if line.startswith("hhpe-stream: error: ")]
    assert len(err) == 4 and "Traceback" not in "".join(lines), lines
    assert "/nonexistent" in err[0] and "--frames" in err[1] and "does not exist" in err[2] and "non-loopback" in err[3]


def test_a_camera_that_is_unplugged_reconnects_and_its_status_goes_on_the_stream(monkeypatch, clip, endpoint):
    """An OAK (finding and opening faked as in test_oak; its depthai queues real) unplugged after 3
    frames comes back, then stalls and does not come back: status messages on ZeroMQ, every frame
    accounted for, and the run ends with the typed error, not a hang."""
    fake = FakeDevices([[DEV], [DEV], []], [clip[:3], clip[3:6]])
    monkeypatch.setattr(oak, "find_devices", fake.find)

    def open_device(device_id, config, record_mcap):
        session = fake.open(device_id, config, record_mcap)
        if fake.opens == 1:
            original, calls = session.get, []

            def get(timeout_s: float):
                msg = original(timeout_s)
                calls.append(1)
                if len(calls) == 3:
                    session.queue.close()     # unplugged after its third frame
                return msg

            session.get = get
        return session

    monkeypatch.setattr(oak, "open_device", open_device)
    stream = Stream(_config("oak?backoff=0&attempts=2&timeout=0.2", endpoint, wait_subscriber_s=TIMEOUT_S))
    assert stream.realtime and not stream.paced
    with subscribe(endpoint, timeout_s=TIMEOUT_S, include_status=True) as messages:
        s = run_stream(stream)
        got = []
        for m in messages:
            got.append(m)
            if isinstance(m, StatusMessage) and m.state == "ended":
                break
    assert isinstance(stream.error, oak.DeviceLostError) and s["end"] == "error"
    assert s["frames_in"] == 6
    _accounted(s)
    states = [m.state for m in got if isinstance(m, StatusMessage)]
    assert states[0] == "streaming" and "reconnecting" in states and states[-2:] == ["lost", "ended"]
    assert states.index("reconnecting") < states.index("streaming", 1)      # back after the unplug
    assert sum(not isinstance(m, StatusMessage) for m in got) == s["published"]


# -- overload, budgets, stalled subscribers ------------------------------------------------------

def _write_recording(path: Path, frames: list[Frame], *, fps: float, mirror: bool = False,
                     hand: str = "unknown") -> str:
    """An hhpe recording of ``frames`` captured at ``fps``; with ``mirror``, the mirrored scene."""
    k = HandMirror.intrinsics(frames[0].intrinsics) if mirror else frames[0].intrinsics
    with RecordingWriter(path, intrinsics=k, fps=fps, hand=hand) as w:
        for i, f in enumerate(frames):
            depth = np.ascontiguousarray(f.depth_mm[:, ::-1]) if mirror else f.depth_mm
            joints = None if f.joints_mm is None else (mirror_x(f.joints_mm).astype(np.float32) if mirror
                                                       else f.joints_mm)
            w.write(dataclasses.replace(f, depth_mm=depth, intrinsics=k, joints_mm=joints,
                                        capture_ns=round(i * 1e9 / fps)))
    return f"replay:{path}"


@pytest.fixture(scope="module")
def clip() -> list[Frame]:
    src = open_source("replay:nyu")
    return [src[i] for i in range(12)]


def _crop_around_hand(frames: list[Frame], width: int = 320, height: int = 240) -> list[Frame]:
    """The same frames cut to a window around the hand (intrinsics shifted): the same work for the
    estimator, a quarter of the PNG to decode for the source."""
    k = frames[0].intrinsics
    u, v, _ = np.nanmean(np.concatenate([k.project(f.joints_mm) for f in frames]), axis=0)
    u0, v0 = int(np.clip(u - width / 2, 0, k.width - width)), int(np.clip(v - height / 2, 0, k.height - height))
    kc = dataclasses.replace(k, cx=k.cx - u0, cy=k.cy - v0, width=width, height=height)
    return [dataclasses.replace(f, depth_mm=np.ascontiguousarray(f.depth_mm[v0:v0 + height, u0:u0 + width]),
                                intrinsics=kc) for f in frames]


class _Slowed:
    """The real estimator, then ``extra_s`` of sleep: an estimator slower than the source by a
    margin no machine's speed changes (asked to hurry, the real one alone can keep pace with the
    reads of a replay on a fast machine, and then nothing has to be dropped)."""

    def __init__(self, estimator, extra_s: float):
        self.estimator, self.extra_s = estimator, extra_s

    def __call__(self, depth, k, deadline=None):
        est = self.estimator(depth, k, deadline=deadline)
        time.sleep(self.extra_s)
        return est


def _slowed(stream: Stream, extra_s: float = 0.004) -> Stream:
    stream.estimator = _Slowed(stream.estimator, extra_s)
    return stream


@pytest.mark.slow
def test_overload_drops_frames_instead_of_queueing(tmp_path, clip, endpoint):
    """A replay recorded at 2000 fps, paced: far faster than the estimator. Frames are dropped,
    never queued: the hand-off never holds more than one, and every frame is accounted for."""
    uri = _write_recording(tmp_path / "fast", _crop_around_hand(clip) * 4, fps=2000.0)
    s = run_stream(_slowed(Stream(_config(uri, endpoint))))
    assert s["budget_total_ms"] == pytest.approx(0.5)      # one frame period at 2000 fps
    _accounted(s)
    assert s["frames_in"] == 48
    assert s["dropped"]["superseded"] + s["dropped"]["stale"] > 0 and 0 < s["published"] < s["frames_in"]
    assert s["handoff_max_waiting"] == 1
    # With a budget of 30 fps the estimator is not asked to hurry, and frames still go, not queue.
    s = run_stream(_slowed(Stream(_config(uri, endpoint, budget_ms=1e3 / 30))))
    _accounted(s)
    assert s["dropped"]["superseded"] > 0


def test_over_budget_frames_are_marked_degraded(clip, endpoint):
    stream = Stream(_config("replay:nyu", endpoint, fast=True, frames=8, budget_ms=0.01, wait_subscriber_s=TIMEOUT_S))
    with subscribe(endpoint, timeout_s=TIMEOUT_S) as messages:
        s = run_stream(stream)
        got = [next(messages) for _ in range(8)]
    _accounted(s)
    assert s["published"] == 8 and s["budget_misses"]["total"] == 8
    assert s["degraded"]["over_budget"] == 8
    # Every frame of the clip shows a hand (Hier_SA finds it in each): found, but late.
    assert [m.status for m in got] == ["degraded"] * 8
    assert all("over_budget" in m.header["degraded"] for m in got)
    assert s["statuses"]["degraded"] == 8 and s["statuses"]["ok"] == 0


@pytest.mark.subprocess
def test_a_stalled_subscriber_never_blocks(endpoint):
    stalled = subprocess.Popen([sys.executable, "-c", (
        "import sys, time, zmq; s = zmq.Context().socket(zmq.SUB); s.setsockopt(zmq.RCVHWM, 1); "
        "s.setsockopt(zmq.SUBSCRIBE, b''); s.connect(sys.argv[1]); print('ready', flush=True); time.sleep(600)"),
        endpoint], stdout=subprocess.PIPE, text=True)
    try:
        assert stalled.stdout.readline().strip() == "ready"
        s = run_stream(Stream(_config("replay:nyu", endpoint, fast=True, frames=120, wait_subscriber_s=TIMEOUT_S)))
    finally:
        stalled.kill()
        stalled.communicate()
    assert s["published"] == 120 and s["dropped"]["sink_full"] == 0
    _accounted(s)


# -- frames that cannot be read -------------------------------------------------------------------

def test_unreadable_frame_is_dropped_with_its_reason(tmp_path, clip, endpoint):
    rec = tmp_path / "rec"
    uri = _write_recording(rec, clip[:6], fps=30.0)
    (rec / "depth" / "000003.png").write_bytes(b"\x89PNG not really")
    notices: list[str] = []
    s = run_stream(Stream(_config(uri, endpoint, fast=True), notify=notices.append))
    assert s["frames_in"] == 6 and s["dropped"]["unreadable"] == 1 and s["published"] == 5
    _accounted(s)
    assert any("000003.png" in n for n in notices)


# -- the hand -----------------------------------------------------------------------------------

def test_mirroring_a_rendered_frame_is_the_mirrored_scene(clip):
    """Flipping the image with cx' = W-1-cx is the scene mirrored in x: a mirrored joint projects
    onto the flipped pixel, and mirroring twice gives back the frame exactly."""
    f = clip[0]
    k = f.intrinsics
    kl = HandMirror.intrinsics(k)
    uv = k.project(f.joints_mm)
    uv_left = kl.project(mirror_x(f.joints_mm))
    np.testing.assert_allclose(uv_left[:, 0], k.width - 1 - uv[:, 0], atol=1e-6)
    np.testing.assert_allclose(uv_left[:, 1:], uv[:, 1:], atol=1e-6)
    left = np.ascontiguousarray(f.depth_mm[:, ::-1])
    m = HandMirror()
    back, k2 = m.depth_in(left, kl)
    np.testing.assert_array_equal(back, f.depth_mm)
    assert k2 == k


@pytest.mark.slow
def test_each_hand_is_mirrored_to_the_networks_hand_and_its_joints_back_out(tmp_path, clip, endpoint):
    # The clip shows a right hand; its mirror image is a left hand. Each recording says which.
    left = _write_recording(tmp_path / "left", clip[:8], fps=30.0, mirror=True, hand="left")
    right = _write_recording(tmp_path / "right", clip[:8], fps=30.0, hand="right")
    runs = {}
    for name, uri, hand in (("right", right, None), ("left", left, None), ("left_as_right", left, "right")):
        # A budget nobody misses: no deadline cuts the estimate short, so runs are deterministic.
        stream = Stream(_config(uri, endpoint, fast=True, hand=hand, budget_ms=1e5))
        runs[name] = run_stream(stream)
        _accounted(runs[name])
    # --hand defaults to the recording's hand.
    assert runs["right"]["hand"] == "right" and runs["left"]["hand"] == "left"
    assert runs["left_as_right"]["hand"] == "right"
    # The networks see exactly the same image either way (one hand is mirrored to the hand they
    # know): the same joints, mirrored, the same error.
    assert runs["left"]["mean_error_mm"] == pytest.approx(runs["right"]["mean_error_mm"], abs=1e-3)
    assert runs["left"]["statuses"] == runs["right"]["statuses"]
    # Told the wrong hand, a hand is estimated as its mirror image: far worse.
    assert runs["left_as_right"]["mean_error_mm"] > runs["left"]["mean_error_mm"] + 5.0


# -- smoothing and the estimator's deadline ------------------------------------------------------

def test_smoothing_keeps_the_raw_joints_in_the_message(endpoint):
    stream = Stream(_config("replay:nyu", endpoint, fast=True, frames=10, wait_subscriber_s=TIMEOUT_S,
                            smooth=OneEuroParams()))
    with subscribe(endpoint, timeout_s=TIMEOUT_S) as messages:
        s = run_stream(stream)
        got = [next(messages) for _ in range(10)]
    assert "mean_error_raw_mm" in s and "smooth" in s["latency_ms"]
    with_hand = [m for m in got if m.status in ("ok", "degraded")]
    assert all(m.raw_joints is not None and m.raw_joints.dtype == np.float32 for m in with_hand)
    np.testing.assert_array_equal(with_hand[0].joints, with_hand[0].raw_joints)   # the first passes through
    assert any(not np.allclose(m.joints, m.raw_joints) for m in with_hand[1:])


@dataclasses.dataclass(frozen=True)
class _EstimateWithEnergy(Estimate):
    pso_energy: tuple[float, ...] = ()


class _DeadlineHierSA(HierSA):
    """Hier_SA with the coming ``deadline=`` interface: reports a degradation when the deadline has
    passed by the time it is done, and per-layer energies (to test what the stream does with them)."""

    deadlines: typing.ClassVar[list[float]] = []

    def __call__(self, depth_mm, intrinsics, deadline=None):
        est = super().__call__(depth_mm, intrinsics)
        if deadline is None:
            return est
        type(self).deadlines.append(deadline - time.perf_counter())
        late = time.perf_counter() > deadline
        return _EstimateWithEnergy(**{**est.__dict__, "status": "degraded" if late and est.status == "ok"
                                      else est.status, "degraded": ("pso_generations",) if late else (),
                                      "pso_energy": (1.5, 2.5)})


def test_the_estimator_gets_a_deadline_and_its_degradation_is_published(endpoint, registered):
    registered.estimator("test_hier_sa_deadline", _DeadlineHierSA)
    _DeadlineHierSA.deadlines.clear()
    stream = Stream(_config("replay:nyu", endpoint, variant="test_hier_sa_deadline", fast=True, frames=6,
                            budget_ms=0.01, wait_subscriber_s=TIMEOUT_S))
    with subscribe(endpoint, timeout_s=TIMEOUT_S) as messages:
        s = run_stream(stream)
        got = [next(messages) for _ in range(6)]
    assert len(_DeadlineHierSA.deadlines) == 6
    assert all(-5.0 < d < 0.0 for d in _DeadlineHierSA.deadlines)   # a perf_counter time, already passed
    for m in got:   # every frame of the clip shows a hand, and every deadline has passed
        assert m.status == "degraded"
        assert m.header["degraded"] == ["pso_generations", "over_budget"]
        assert m.header["pso_energy"] == {"layer0": 1.5, "layer1": 2.5}
    assert s["degraded"]["over_budget"] == 6


# -- pieces ---------------------------------------------------------------------------------------

def test_budgets_shares_and_overrides():
    b = Budgets(30.0, {"layer*": 2.0, "segment": 1.0})
    assert b.for_stage("total") == 30.0
    assert b.for_stage("layer1.onnx") == 2.0 and b.for_stage("segment") == 1.0
    assert b.for_stage("wait") == pytest.approx(7.5) and b.for_stage("unknown.stage") == pytest.approx(7.5)
    assert b.deadline_s(100.0) == pytest.approx(100.0 + (30.0 - 0.6 - 1.5) / 1e3)
    with pytest.raises(StreamError):
        Budgets(0.0)
    with pytest.raises(StreamError):
        Budgets(10.0, {"segment": -1.0})


def test_latest_frame_slot_replaces_and_never_queues(clip):
    import threading

    stop = threading.Event()
    slot = LatestFrameSlot(lossless=False)
    a, b = (Arrival(f, 0.0, 0.0) for f in clip[:2])
    assert slot.put(a, stop) is None
    assert slot.put(b, stop) is a            # a was superseded
    assert slot.take(0.0) is b and slot.take(0.0) is None
    slot.close()
    assert slot.drained
    lossless = LatestFrameSlot(lossless=True)
    c = Arrival(clip[2], 0.0, 0.0)
    assert lossless.put(a, stop) is None
    assert lossless.take(0.0).frame is a.frame   # taken: the estimator is busy with it
    assert lossless.put(b, stop) is None         # the next one waits, ready
    stop.set()
    assert lossless.put(c, stop) is c            # full and stopping: handed back, not queued
    assert lossless.take(0.0).frame is b.frame and lossless.max_waiting == 1


@pytest.mark.subprocess
def test_the_stream_never_imports_torch(endpoint):
    code = ("import sys; from hhpe.pipeline.stream import Stream, StreamConfig, run_stream; "
            "import hhpe.pipeline.cli.stream; "
            f"run_stream(Stream(StreamConfig(variant='hier_sa', frames=2, fast=True, zmq_bind={endpoint!r}))); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=TIMEOUT_S, env=_env())
    assert p.returncode == 0, p.stderr


def test_loop_plays_the_replay_again(tmp_path, clip, endpoint):
    uri = _write_recording(tmp_path / "short", clip[:5], fps=30.0)
    stream = Stream(_config(uri, endpoint, fast=True, loop=True, frames=13, wait_subscriber_s=TIMEOUT_S))
    with subscribe(endpoint, timeout_s=TIMEOUT_S) as messages:
        s = run_stream(stream)
        got = [next(messages) for _ in range(13)]
    assert s["frames_in"] == s["published"] == 13 and s["end"] == "frame_limit"
    assert [m.frame_index for m in got] == [0, 1, 2, 3, 4] * 2 + [0, 1, 2]
    assert [m.seq for m in got] == list(range(13))


def test_bench_stream_reports_latency_and_fps(capsys):
    from hhpe.pipeline.cli.stream import bench_stream_main

    assert bench_stream_main(["--variant", "hier_sa", "--frames", "6"]) == 0
    out = capsys.readouterr().out
    assert "replay:nyu, hier_sa, --fast: 6 of 6 frames published" in out
    assert "sustained" in out and "end-to-end ms  p50" in out and "p99" in out
    assert "Rerun" not in out                                  # off unless asked for


def test_bench_stream_with_rerun_reports_its_cost(capsys, tmp_path):
    from hhpe.pipeline.cli.stream import bench_stream_main

    rrd = tmp_path / "b.rrd"
    assert bench_stream_main(["--variant", "hier_sa", "--frames", "6", "--rerun", f"save:{rrd}"]) == 0
    out = capsys.readouterr().out
    assert "Rerun ms       p50" in out and "6 frames logged" in out
    assert rrd.stat().st_size > 0


def test_a_viewer_nobody_runs_is_one_notice(endpoint):
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    notices: list[str] = []
    cfg = dataclasses.replace(_config("replay:nyu", endpoint, fast=True, frames=2),
                              rerun=f"connect:rerun+http://127.0.0.1:{port}/proxy")
    s = run_stream(Stream(cfg, notify=notices.append))
    assert s["published"] == 2 and s["rerun"] is None
    assert any("nothing listens" in n for n in notices)


def test_curve_encrypted_stream_reaches_a_subscriber_with_the_server_key(tmp_path):
    from hhpe.pipeline.keys import write_keypair

    secret, public = write_keypair(tmp_path / "server")
    stream = Stream(dataclasses.replace(_config("replay:nyu", "tcp://127.0.0.1:*", fast=True, frames=3,
                                                wait_subscriber_s=TIMEOUT_S), zmq_curve_key=str(secret)))
    publisher = next(sink.publisher for sink in stream.sinks if isinstance(sink, ZmqSink))
    assert publisher.curve
    with subscribe(publisher.endpoint, timeout_s=TIMEOUT_S, server_key=public) as messages:
        s = run_stream(stream)
        got = [next(messages) for _ in range(3)]
    assert [m.frame_index for m in got] == [0, 1, 2] and s["published"] == 3


def test_an_oracle_variant_is_refused_by_the_stream(endpoint):
    """`hier_sa?oracle=…` needs each frame's ground truth: an hhpe-eval diagnostic, refused by name
    before the stream opens anything that would be left open."""
    with pytest.raises(VariantOptionError, match="oracle= is an hhpe-eval diagnostic"):
        Stream(_config("replay:nyu", endpoint, variant="hier_sa?oracle=0"))


# -- one thread for --fast from memory; awake before real-time frames -----------------------------

def test_fast_frames_from_memory_go_through_one_thread(tmp_path, clip, endpoint):
    """--fast --preload: the estimator thread reads each frame itself (a lookup), no producer
    thread and no hand-off; every frame is still read, published and accounted for."""
    uri = _write_recording(tmp_path / "c", clip, fps=30.0)
    stream = Stream(_config(uri, endpoint, fast=True, preload=True))
    assert stream.one_thread
    s = run_stream(stream)
    assert stream._producer.ident is None and s["handoff_max_waiting"] == 0
    _accounted(s)
    assert s["frames_in"] == s["published"] == len(clip) and s["spin"]["waits"] == 0
    decoding = Stream(_config(uri, endpoint, fast=True))
    try:
        assert not decoding.one_thread   # decoding: the producer reads ahead
    finally:
        decoding.close()   # its publisher's socket: a ZeroMQ context collected with it open never ends


def test_real_time_frames_are_waited_for_awake_and_the_cost_is_reported(tmp_path, clip, endpoint):
    uri = _write_recording(tmp_path / "c", clip, fps=30.0)
    s = run_stream(Stream(_config(uri, endpoint, spin_ms=3.0)))
    _accounted(s)
    spin = s["spin"]
    assert 0 < spin["waits"] <= s["frames_in"] and 0 <= spin["caught"] <= spin["waits"]   # one per frame at most
    assert 0 < spin["core_share"] < 1
    s = run_stream(Stream(_config(uri, endpoint, spin_ms=0.0)))
    assert s["spin"] == {"waits": 0, "caught": 0, "ms_per_wait": 0.0, "core_share": 0.0}
    with pytest.raises(StreamError, match="spin_ms must be >= 0") as e:   # the setting; hhpe-stream says --spin-ms
        StreamConfig(spin_ms=-1.0)
    assert e.value.setting == "spin_ms"


def test_stay_awake_sleeps_until_the_window_then_polls_until_ready():
    slept = []
    polls = iter([False, False, False, True])
    t = time.perf_counter()
    awake = stay_awake(t + 0.010, t + 5.0, ready=lambda: next(polls), sleep=slept.append)
    assert len(slept) == 1 and 0 < slept[0] <= 0.010     # asleep until the window opened
    assert 0 <= awake < 5.0                               # awake only until ready
    assert stay_awake(t - 1.0, t - 0.5) == pytest.approx(0.0, abs=1e-3)   # a window already past: no wait
