"""The realsense and replay:bag sources without a camera.

A ``pyrealsense2.software_device`` is the camera: a depth sensor made in-process, with a z16 stream,
intrinsics on the stream and ``depth_units`` as a read-only option, whose frames the tests inject.
Only device finding and opening are replaced (the ``find`` / ``open_session`` seams of
``RealSenseSource``): the session reads the SDK's own frame queue, so waiting, frame numbers,
filters, units, intrinsics and timestamps run through the real SDK. Recordings are written by the
SDK's recorder from such a device (``.db3``: SDK 2.57+ records nothing else) and, for ``.bag``, by an
older SDK once (``tests/data/realsense_sw.bag``, see ``realsense_bag_fixture.py``).
"""

from __future__ import annotations

import builtins
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the [realsense] extra) is not installed or "
                                                "cannot load (libusb-1.0 missing?)")

import realsense_bag_fixture as fixture  # noqa: E402 (after the skip: it needs nothing, but is only for these)
from test_realdata import SR305  # noqa: E402 (the shared real frames, found as that test finds them)

from hhpe.device.realsense import (  # noqa: E402
    BagSource,
    RealSenseConfig,
    RealSenseSession,
    RealSenseSource,
    RealSenseUnavailableError,
    config_from_spec,
    frame_from_rs,
    import_realsense,
    make_filters,
    unit_mm,
)
from hhpe.device.reconnect import (  # noqa: E402
    DeviceDescription,
    DeviceLostError,
    DeviceNotFoundError,
    ReconnectPolicy,
)
from hhpe.models.camera import Intrinsics  # noqa: E402
from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, SourceError  # noqa: E402
from hhpe.replay.sources import open_source, parse_uri  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "tests" / "data" / "realsense_sw.bag"
# Values a float32 holds exactly: the SDK stores intrinsics as float32.
K = Intrinsics(fx=441.25, fy=440.5, cx=31.75, cy=19.5, width=64, height=40)
DEV = DeviceDescription("123456789012", name="Software D435")
FAST = ReconnectPolicy(initial_delay_s=0.001, factor=2.0, max_delay_s=0.004, max_attempts=5)
SMALL = RealSenseConfig(width=64, height=40)
WAIT_MS = 5000
JOIN_S = 60.0


class SoftwareCamera:
    """A software device with one video stream (z16 depth unless told), its sensor started into a
    frame queue, or into the SDK's recorder when ``record`` names a file; with ``start=False`` left
    for a pipeline to start (``open_device(..., device=cam.device)``)."""

    def __init__(self, k: Intrinsics = K, *, units_m: float = 0.001, fps: int = 30, fmt: str = "z16",
                 stream: str = "depth", intrinsics_size: tuple[int, int] | None = None,
                 record: Path | None = None, start: bool = True) -> None:
        self.k, self.fmt = k, getattr(rs.format, fmt)
        self.bpp = {"z16": 2, "y16": 2, "y8": 1}[fmt]
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.name, DEV.name)   # a pipeline's device has a name
        self.device.register_info(rs.camera_info.serial_number, DEV.device_id)
        self.sensor = self.device.add_sensor("Stereo Module")
        intr = rs.intrinsics()
        intr.width, intr.height = intrinsics_size or (k.width, k.height)
        intr.fx, intr.fy, intr.ppx, intr.ppy = k.fx, k.fy, k.cx, k.cy
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = getattr(rs.stream, stream), 0, 0
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = k.width, k.height, fps, self.bpp, self.fmt
        vs.intrinsics = intr
        self.profile = self.sensor.add_video_stream(vs).as_video_stream_profile()
        self.sensor.add_read_only_option(rs.option.depth_units, units_m)
        self.queue = rs.frame_queue(64, keep_frames=True)
        self.recorder = rs.recorder(str(record), self.device) if record is not None else None
        self.started = self.recorder.query_sensors()[0] if self.recorder is not None else self.sensor
        if start:
            self.started.open(self.profile)
            self.started.start(self.queue)
        self._pixels: list[np.ndarray] = []   # the SDK may read them after on_video_frame returns
        self._stopped = not start

    def inject(self, pixels: np.ndarray, *, number: int, timestamp_ms: float) -> None:
        # The SDK reads stride x height bytes whatever it is given: never hand it a shorter buffer.
        dtype = np.uint8 if self.bpp == 1 else np.uint16
        assert pixels.shape == self.k.shape and pixels.dtype == dtype, (pixels.shape, pixels.dtype)
        pixels = np.ascontiguousarray(pixels)
        self._pixels.append(pixels)
        f = rs.software_video_frame()
        f.pixels, f.stride, f.bpp = pixels, self.k.width * self.bpp, self.bpp
        f.timestamp, f.domain, f.frame_number = timestamp_ms, rs.timestamp_domain.hardware_clock, number
        f.profile = self.profile
        self.sensor.on_video_frame(f)

    def session(self, names: tuple[str, ...] = ()) -> RealSenseSession:
        return RealSenseSession(self.queue, device_info={"kind": "realsense", "device_id": DEV.device_id},
                                filters=make_filters(names), stop=self.stop)

    def stop(self) -> None:
        """Stop and close the sensor (the unplug, or the end of a recording). Idempotent."""
        if not self._stopped:
            self._stopped = True
            self.started.stop()
            self.started.close()
            if self.recorder is not None:
                self.recorder.pause()
                self.recorder = self.started = None   # the file is complete once the recorder is released


def _counts(i: int, k: Intrinsics = K) -> np.ndarray:
    c = ((np.arange(k.width * k.height, dtype=np.int64).reshape(k.shape) * 13 + 101 * i) % 65536).astype(np.uint16)
    c[::7, ::3] = 0
    return c


def _source(cameras: list[SoftwareCamera], *, found: list[list[DeviceDescription]] | None = None,
            config: RealSenseConfig = SMALL, **kw) -> RealSenseSource:
    """A RealSenseSource whose k-th open gets the k-th camera's session."""
    found = list(found or [[DEV]])
    opened = iter(cameras)

    def find() -> list[DeviceDescription]:
        return found.pop(0) if len(found) > 1 else found[0]

    def open_session(serial, cfg, record_to):
        assert record_to is None
        cam = next(opened, None)
        if cam is None:
            raise SourceError("realsense: the SDK could not start the device (busy)")
        return cam.session(cfg.filters)

    return RealSenseSource(DEV.device_id, config=config, find=find, open_session=open_session, **kw)


# -- conversion ------------------------------------------------------------------------------

def test_units_are_the_decimal_the_device_was_given():
    assert unit_mm(np.float32(0.001)) == 1.0
    assert unit_mm(np.float32(0.000125)) == 0.125
    assert unit_mm(np.float32(0.0001)) == 0.1
    with pytest.raises(SourceError, match="not a positive"):
        unit_mm(0.0)


@pytest.mark.parametrize("units_m", [0.001, 0.000125])
def test_depth_in_mm_intrinsics_timestamps_and_dropped_frames(units_m):
    cam = SoftwareCamera(units_m=units_m)
    numbers = [0, 1, 2, 5, 6, 7]
    for n in numbers:
        cam.inject(_counts(n), number=n, timestamp_ms=1000.0 + 33.25 * n)
    src = _source([cam])
    got = [f for _, f in zip(numbers, src, strict=False)]
    src.close()
    assert [f.index for f in got] == list(range(6)) and src.hand == "unknown"
    for n, f in zip(numbers, got, strict=True):
        want = np.rint(_counts(n) * (units_m * 1000)).astype(np.uint16)
        np.testing.assert_array_equal(f.depth_mm, want)
        assert (f.depth_mm[::7, ::3] == 0).all()          # no depth stays 0
        assert f.intrinsics == K and f.source == f"realsense:{DEV.device_id}"
        assert f.capture_ns == round((1000.0 + 33.25 * n) * 1e6)
        assert f.extras["frame_number"] == n and f.extras["timestamp_domain"] == "hardware_clock"
    assert [f.extras["dropped_before"] for f in got] == [0, 0, 0, 2, 0, 0]
    assert src.dropped_frames == 2
    assert got[0].depth_mm.base is None or got[0].depth_mm.flags.owndata   # ours, not the SDK's buffer


def test_wrong_format_stream_and_size_are_typed_errors():
    y8 = SoftwareCamera(fmt="y8")
    y8.inject(np.zeros(K.shape, np.uint8), number=0, timestamp_ms=0.0)
    with pytest.raises(SourceError, match="not z16"):
        next(iter(_source([y8])))
    ir = SoftwareCamera(fmt="y8", stream="infrared")
    ir.inject(np.zeros(K.shape, np.uint8), number=0, timestamp_ms=0.0)
    with pytest.raises(SourceError, match="not depth"):
        next(iter(_source([ir])))
    small = Intrinsics(fx=100.0, fy=100.0, cx=16.0, cy=20.0, width=32, height=40)
    other = SoftwareCamera(small)
    other.inject(_counts(0, small), number=0, timestamp_ms=0.0)
    with pytest.raises(SourceError, match="32x40, but the stream was asked for 64x40"):
        next(iter(_source([other])))
    bad_k = SoftwareCamera(intrinsics_size=(32, 40))
    bad_k.inject(_counts(0), number=0, timestamp_ms=0.0)
    with pytest.raises(SourceError, match="intrinsics are for 32x40"):
        next(iter(_source([bad_k])))
    for cam in (y8, ir, other, bad_k):
        cam.stop()


def test_frame_from_rs_takes_the_depth_of_a_frameset():
    cam = SoftwareCamera(units_m=0.000125)
    sync = rs.syncer()
    cam.started.stop()
    cam.started.start(sync)
    cam.inject(_counts(3), number=3, timestamp_ms=5.0)
    ok, frames = sync.try_wait_for_frames(WAIT_MS)
    assert ok and frames.is_frameset()
    f = frame_from_rs(frames, index=0, source="realsense")
    np.testing.assert_array_equal(f.depth_mm, np.rint(_counts(3) * 0.125).astype(np.uint16))
    cam.stop()


def test_hole_filling_filter_runs_on_the_sdk_frame():
    cam = SoftwareCamera()
    flat = np.full(K.shape, 800, np.uint16)
    flat[10:12, 20:22] = 0
    cam.inject(flat, number=0, timestamp_ms=0.0)
    src = _source([cam], config=RealSenseConfig(width=64, height=40, filters=("holes",)))
    f = next(iter(src))
    src.close()
    assert (f.depth_mm == 800).all()


# -- no camera, no SDK, nothing hangs ---------------------------------------------------------

def test_no_camera_is_one_line_error():
    try:
        open_source("realsense").close()
    except DeviceNotFoundError as e:
        assert "no RealSense camera found" in str(e) and "\n" not in str(e)
    else:
        pytest.skip("a RealSense camera is connected")


def test_missing_serial_names_the_ones_found():
    with pytest.raises(DeviceNotFoundError, match=DEV.device_id):
        RealSenseSource("999", find=lambda: [DEV], open_session=lambda *a: pytest.fail("opened"))


def test_missing_sdk_is_a_typed_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)   # what `import` does when it is not installed
    with pytest.raises(RealSenseUnavailableError, match=r"not installed \(pip install 'hhpe-stream\[realsense\]'\)"):
        import_realsense()
    with pytest.raises(RealSenseUnavailableError):
        open_source("realsense")
    with pytest.raises(DeviceNotFoundError):   # the same class the CLI reports for a missing camera
        open_source("replay:bag:" + str(BAG))


def test_an_sdk_that_cannot_load_says_why(monkeypatch):
    real_import = builtins.__import__

    def no_libusb(name, *args, **kwargs):   # what the wheel raises on a machine without libusb-1.0
        if name == "pyrealsense2":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_libusb)
    with pytest.raises(RealSenseUnavailableError, match=r"cannot load \(libusb-1\.0\.so\.0.*apt-get install libusb"):
        import_realsense()


@pytest.mark.subprocess
def test_importing_the_registry_does_not_import_the_sdk():
    code = ("import sys; from hhpe.replay.sources import registered_schemes; "
            "assert 'realsense' in registered_schemes() and 'replay:bag' in registered_schemes(); "
            "assert 'pyrealsense2' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.subprocess
def test_cli_without_a_camera_says_so_in_one_line_with_exit_code_2():
    if rs.context().query_devices().size():
        pytest.skip("a RealSense camera is connected")
    proc = subprocess.run([sys.executable, "-c", "import sys; from hhpe.pipeline.cli.stream import stream_main; "
                           "sys.exit(stream_main(['--source', 'realsense']))"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no RealSense camera found" in lines[0], proc.stderr


def test_a_camera_that_sends_nothing_is_lost_after_the_attempts():
    silent = SoftwareCamera()
    src = _source([silent], found=[[DEV], []], reconnect=ReconnectPolicy(initial_delay_s=0.0, max_attempts=2),
                  config=RealSenseConfig(width=64, height=40, first_frame_timeout_s=0.2))
    with pytest.raises(DeviceLostError, match=r"no frame for 0\.2 s"):
        list(src)
    assert [s.state for s in src.status_history] == ["streaming", "reconnecting", "reconnecting", "lost"]
    src.close()


def test_unplug_reconnects_with_backoff_and_reports_status():
    first, second = SoftwareCamera(), SoftwareCamera()
    for n in range(3):
        first.inject(_counts(n), number=n, timestamp_ms=33.0 * n)
    for n in (0, 1):   # the camera numbers frames from 0 again after a replug
        second.inject(_counts(10 + n), number=n, timestamp_ms=5000.0 + 33.0 * n)
    statuses = []
    src = _source([first, second], found=[[DEV], [], [DEV]], reconnect=FAST, on_status=statuses.append,
                  config=RealSenseConfig(width=64, height=40, frame_timeout_s=0.2))
    got = []
    for f in src:
        got.append(f)
        if len(got) == 3:
            first.stop()       # the unplug: no more frames
        if len(got) == 5:
            break
    src.close()
    np.testing.assert_array_equal(got[3].depth_mm, _counts(10))
    assert [f.index for f in got] == [0, 1, 2, 3, 4] and src.reconnects == 1 and src.dropped_frames == 0
    assert [(s.state, s.attempt) for s in statuses] == [("streaming", 0), ("reconnecting", 1), ("reconnecting", 2),
                                                        ("streaming", 2), ("closed", 0)]
    assert "no frame for 0.2 s" in statuses[1].message and "back after 2 attempts" in statuses[3].message
    second.stop()


def test_close_from_another_thread_ends_a_wait():
    cam = SoftwareCamera()
    src = _source([cam], config=RealSenseConfig(width=64, height=40, frame_timeout_s=600.0,
                                                first_frame_timeout_s=600.0))
    got = []
    t = threading.Thread(target=lambda: got.extend(src))
    t.start()
    src.close()
    t.join(JOIN_S)
    assert not t.is_alive() and got == [] and src.status.state == "closed"


# -- options ---------------------------------------------------------------------------------

def test_uri_options():
    config, policy, hand = config_from_spec(parse_uri("realsense:123?width=848&height=480&fps=15"
                                                      "&filters=temporal,spatial&hand=right&timeout=1&attempts=0"))
    assert (config.width, config.height, config.fps, config.filters) == (848, 480, 15, ("temporal", "spatial"))
    assert config.frame_timeout_s == 1.0 and policy.max_attempts is None and hand == "right"
    assert parse_uri("realsense:123").path == "123" and parse_uri("replay:bag:/x/y.bag").path == "/x/y.bag"
    for bad, match in (("realsense?filters=median", "unknown filter"), ("realsense?hand=both", "hand must be"),
                       ("realsense?size=1x1", "unknown option"), ("realsense?fps=0", "fps must be"),
                       ("replay:bag:x.bag?paced=2", "paced must be"), ("replay:bag", "give the file")):
        with pytest.raises(SourceError, match=match):
            open_source(bad)


# -- replay:bag ------------------------------------------------------------------------------

def _record(path: Path, numbers: list[int], *, units_m: float = 0.000125, period_s: float = 0.0) -> None:
    """Record frames ``numbers`` (``period_s`` apart: the recorder keeps the host's arrival times,
    which a real-time playback follows)."""
    cam = SoftwareCamera(units_m=units_m, record=path)
    for n in numbers:
        cam.inject(_counts(n), number=n, timestamp_ms=2000.0 + 33.25 * n)
        time.sleep(period_s)
    for _ in numbers:   # every frame reached the recorder before it stops
        assert cam.queue.try_wait_for_frame(WAIT_MS)[0]
    cam.stop()


def _check_replayed(got: list, numbers: list[int]) -> None:
    for n, f in zip(numbers, got, strict=True):
        np.testing.assert_array_equal(f.depth_mm, np.rint(_counts(n) * 0.125).astype(np.uint16))
        assert f.intrinsics == K and f.capture_ns == round((2000.0 + 33.25 * n) * 1e6)


def test_db3_recorded_by_the_sdk_replays_every_frame_as_fast_as_read(tmp_path):
    path = tmp_path / "rec.db3"
    numbers = [0, 1, 2, 3, 6, 7, 8, 9]
    _record(path, numbers)
    src = open_source(f"replay:bag:{path}")
    assert src.fps == 30.0 and not src.paced and src.hand == "unknown"
    for _ in range(2):   # and it plays again
        got = []
        for f in src:
            got.append(f)
            time.sleep(0.02)   # a reader slower than the file: the playback waits for it
        assert [f.extras["frame_number"] for f in got] == numbers and [f.index for f in got] == list(range(8))
        _check_replayed(got, numbers)
    assert src.dropped_frames == 2 * 2
    src.close()


def test_db3_replays_at_the_recorded_pace(tmp_path):
    path = tmp_path / "rec.db3"
    numbers = list(range(6))
    _record(path, numbers, period_s=1 / 30)
    src = open_source(f"replay:bag:{path}?paced=1")
    assert src.paced
    got = list(src)
    # In real time the SDK may skip a frame it is late for (a busy machine): what comes is in order.
    kept = [f.extras["frame_number"] for f in got]
    assert kept == sorted(set(kept)) and set(kept) <= set(numbers) and kept[-1] == numbers[-1]
    _check_replayed(got, kept)


def test_ros1_bag_replays_every_frame():
    src = BagSource(BAG)
    got = list(src)
    assert [f.extras["frame_number"] for f in got] == list(fixture.NUMBERS)
    k = Intrinsics(fx=fixture.FX, fy=fixture.FY, cx=fixture.PPX, cy=fixture.PPY, width=fixture.W, height=fixture.H)
    for n, f in zip(fixture.NUMBERS, got, strict=True):
        np.testing.assert_array_equal(f.depth_mm, np.rint(fixture.counts(n) * 0.125).astype(np.uint16))
        assert f.intrinsics == k and f.capture_ns == round((fixture.T0_MS + fixture.PERIOD_MS * n) * 1e6)
    assert src.dropped_frames == 2


def test_close_ends_a_replay_in_another_thread(tmp_path):
    path = tmp_path / "rec.db3"
    _record(path, list(range(30)))
    src = BagSource(path, paced=True)
    got = []

    def consume() -> None:
        for f in src:
            got.append(f)
            if len(got) == 2:
                src.close()

    t = threading.Thread(target=consume)
    t.start()
    t.join(JOIN_S)
    assert not t.is_alive() and 2 <= len(got) < 30


def test_missing_or_corrupt_recordings_are_typed_errors_naming_the_file(tmp_path):
    with pytest.raises(DatasetNotFoundError, match=r"nope\.bag: RealSense recording"):
        open_source(f"replay:bag:{tmp_path / 'nope.bag'}")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag\n" * 10)
    truncated = tmp_path / "cut.bag"
    truncated.write_bytes(BAG.read_bytes()[:2000])
    rec = tmp_path / "rec.db3"
    _record(rec, [0, 1])
    cut_db3 = tmp_path / "cut.db3"
    cut_db3.write_bytes(rec.read_bytes()[:3000])
    for path in (junk, truncated, cut_db3):
        with pytest.raises(DatasetFormatError, match="the RealSense SDK cannot play it") as e:
            open_source(f"replay:bag:{path}")
        assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_a_recording_without_depth_is_refused(tmp_path):
    path = tmp_path / "ir.db3"
    cam = SoftwareCamera(fmt="y8", stream="infrared", record=path)
    cam.inject(np.zeros(K.shape, np.uint8), number=0, timestamp_ms=0.0)
    assert cam.queue.try_wait_for_frame(WAIT_MS)[0]
    cam.stop()
    with pytest.raises(DatasetFormatError, match="holds no z16 depth stream"):
        BagSource(path)


# -- hhpe-record --keep-sdk-recording ---------------------------------------------------------

def _lines(path: Path) -> int:
    return path.read_text().count("\n") if path.exists() else 0


def _feed(cam: SoftwareCamera, frames: list[tuple[int, int]], written: Path, *, unplug=None) -> None:
    """Inject ``(index, number)`` frames in lockstep with the recording: frame ``index`` once ``written``
    (frames.jsonl) has ``index`` lines, so no frame is superseded in the pipeline's queue; then
    ``unplug()`` once the last one is written."""
    deadline = time.monotonic() + JOIN_S
    for index, number in [*frames, (frames[-1][0] + 1, None)]:
        while _lines(written) < index:
            if time.monotonic() > deadline:
                return   # the test fails on what was recorded
            time.sleep(0.005)
        if number is None:
            if unplug is not None:
                unplug()
            return
        cam.inject(_counts(index), number=number, timestamp_ms=3000.0 + 33.25 * index)


def test_record_keeps_the_sdk_recording_beside_ours(tmp_path, monkeypatch, capsys):
    """hhpe-record --keep-sdk-recording through the real open_device: a pipeline on a software device
    with enable_record_to_file. The camera stops after 3 frames and comes back (numbering from 0
    again): the SDK's two files, played by replay:bag, give the mm of our recording, frame for frame,
    and meta.json names them."""
    from hhpe.device import realsense
    from hhpe.pipeline.cli.record import record_main
    from hhpe.replay.recording import RecordingSource

    out = tmp_path / "rec"
    written = out / "frames.jsonl"
    batches = [[(0, 0), (1, 1), (2, 2)], [(3, 0), (4, 1)]]
    cams = [SoftwareCamera(units_m=0.000125, start=False) for _ in batches]
    real_open = realsense.open_device
    asked: list[Path | None] = []

    def open_device(serial, config, record_to):
        k = len(asked)
        asked.append(record_to)
        session = real_open(serial, config, record_to, device=cams[k].device)
        unplug = session.close if k == 0 else None   # the SDK stops delivering: the session is gone
        threading.Thread(target=_feed, args=(cams[k], batches[k], written), kwargs={"unplug": unplug},
                         daemon=True).start()
        return session

    monkeypatch.setattr(realsense, "find_devices", lambda: [DEV])
    monkeypatch.setattr(realsense, "open_device", open_device)
    uri = "realsense?width=64&height=40&timeout=30&backoff=0&attempts=3"
    assert record_main(["--source", uri, "--out", str(out), "--frames", "5", "--keep-sdk-recording"]) == 0
    suffix = realsense.sdk_recording_suffix(rs.__version__)
    names = [f"realsense{suffix}", f"realsense.1{suffix}"]
    assert asked == [out / n for n in names]
    assert f"and the SDK's {out / names[0]}, {out / names[1]}" in capsys.readouterr().out
    ours = list(RecordingSource(out))   # the SDK's files beside ours do not disturb replay:DIR
    assert RecordingSource(out).device["sdk_recordings"] == names
    sdk = [list(open_source(f"replay:bag:{out / n}")) for n in names]
    assert [[f.extras["frame_number"] for f in frames] for frames in sdk] == [[0, 1, 2], [0, 1]]
    sdk_frames = [f for frames in sdk for f in frames]
    assert len(ours) == len(sdk_frames) == 5
    for i, (a, b) in enumerate(zip(ours, sdk_frames, strict=True)):
        want = np.rint(_counts(i).astype(np.float64) * 0.125).astype(np.uint16)   # counts x 0.125 mm
        np.testing.assert_array_equal(a.depth_mm, want)
        np.testing.assert_array_equal(b.depth_mm, a.depth_mm)
        assert a.capture_ns == b.capture_ns == round((3000.0 + 33.25 * i) * 1e6)
        assert a.intrinsics == b.intrinsics == K


def test_record_keep_sdk_without_a_camera_is_one_line_and_leaves_no_directory(tmp_path, capsys):
    if rs.context().query_devices().size():
        pytest.skip("a RealSense camera is connected")
    from hhpe.pipeline.cli.record import record_main

    out = tmp_path / "rec"
    assert record_main(["--source", "realsense", "--out", str(out), "--keep-sdk-recording"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hhpe-record: error: realsense: no RealSense camera found") and "\n" not in err, err
    assert not out.exists()


def test_sdk_recording_suffix_is_what_the_installed_sdk_records(tmp_path):
    """SDK 2.57 switched its recorder to ROS 2 .db3 and refuses other names; the suffix follows the version."""
    from hhpe.device.realsense import open_device, sdk_recording_suffix

    assert [sdk_recording_suffix(v) for v in ("2.55.1", "2.56.3", "2.57.0", "2.59.1", "3.0")] == \
        [".bag", ".bag", ".db3", ".db3", ".db3"]
    with pytest.raises(SourceError, match="cannot read the SDK's version"):
        sdk_recording_suffix("dev")
    suffix = sdk_recording_suffix(rs.__version__)
    other = ".bag" if suffix == ".db3" else ".db3"
    cam = SoftwareCamera(start=False)
    if suffix == ".db3":   # this SDK refuses a .bag name, in one typed line naming the file
        with pytest.raises(SourceError, match=rf"recording to .*x\{other}") as e:
            open_device(None, SMALL, tmp_path / f"x{other}", device=cam.device)
        assert "\n" not in str(e.value)
    session = open_device(None, SMALL, tmp_path / f"x{suffix}", device=cam.device)
    session.close()
    assert (tmp_path / f"x{suffix}").exists()


# -- real SR305 frames -----------------------------------------------------------------------

SR305_URI = "?unit_mm=0.125&fx=476.007&fy=476.007&cx=313.683&cy=242.755"


@pytest.mark.slow
@pytest.mark.skipif(SR305 is None, reason=f"no shared/realdata/realsense_sr305 above {REPO}")
def test_sr305_frames_through_the_sdk_match_replay_png(tmp_path):
    """The SR305's PNGs (0.125 mm counts) injected at their unit, live and recorded, give the mm of replay:png."""
    folders = sorted(p for p in SR305.iterdir() if p.is_dir() and any(p.glob("*.png")))
    assert folders, f"no PNG folders in {SR305}"
    for folder in folders:   # a recording each: one folder, one camera mode
        png = open_source(f"replay:png:{folder}{SR305_URI}")
        k = png.intrinsics
        counts = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in png.paths]
        bag = tmp_path / f"{folder.name}.db3"
        cam = SoftwareCamera(k, units_m=0.000125, record=bag)
        for n, c in enumerate(counts):
            cam.inject(c, number=n, timestamp_ms=33.0 * n)
        src = _source([cam], config=RealSenseConfig(width=k.width, height=k.height))
        live = [f for _, f in zip(counts, src, strict=False)]
        src.close()   # stops the camera, and with it the recording
        replayed = list(open_source(f"replay:bag:{bag}"))
        want = list(png)
        assert len(live) == len(replayed) == len(want) == len(counts) > 0
        _check_same(want, live, replayed, k)


def _check_same(want: list, live: list, replayed: list, k: Intrinsics) -> None:
    for w, a, b in zip(want, live, replayed, strict=True):
        np.testing.assert_array_equal(a.depth_mm, w.depth_mm, err_msg=w.label)
        np.testing.assert_array_equal(b.depth_mm, w.depth_mm, err_msg=w.label)
        for got in (a.intrinsics, b.intrinsics):   # the SDK keeps intrinsics as float32
            assert got.shape == w.intrinsics.shape
            np.testing.assert_allclose([got.fx, got.fy, got.cx, got.cy],
                                       [k.fx, k.fy, k.cx, k.cy], rtol=1e-6)
