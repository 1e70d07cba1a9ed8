"""The oak source without hardware.

Only the device-finding and device-opening functions are replaced: the sessions they return are
real ``OakSession`` objects around real depthai ``MessageQueue``s holding real RAW16
``ImgFrame``s, so queue handling, disconnect detection and frame conversion run as with a device.
An unplug is a closed queue, exactly what depthai does when the device goes away.
"""

from __future__ import annotations

import datetime as dt
import threading

import numpy as np
import pytest

from hhpe.device.oak import (
    DeviceDescription,
    DeviceLostError,
    DeviceNotFoundError,
    OakConfig,
    OakSession,
    OakSource,
    ReconnectPolicy,
    config_from_spec,
    frame_from_imgframe,
    imgframe_from_frame,
    import_depthai,
    intrinsics_of,
    ns_timedelta,
    timedelta_ns,
)
from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.sources import parse_uri

K = Intrinsics(fx=441.25, fy=440.5, cx=319.75, cy=201.0, width=64, height=40)
DEV = DeviceDescription("14442C10D13EABCE00", name="1.3", state="X_LINK_UNBOOTED")
FAST = ReconnectPolicy(initial_delay_s=0.001, factor=2.0, max_delay_s=0.004, max_attempts=5)
JOIN_S = 60.0


def _frame(i: int, k: Intrinsics = K) -> Frame:
    depth = (np.arange(k.width * k.height, dtype=np.uint16).reshape(k.shape) + 7 * i).astype(np.uint16)
    return Frame(depth_mm=depth, intrinsics=k, capture_ns=5_000_000_123 + 33_333_333 * i, source="t", index=i)


class FakeDevices:
    """Scripted device finding/opening: ``found`` is what each find() call returns (the last
    answer repeats); each open() gets the next batch of frames in a real depthai queue."""

    def __init__(self, found: list[list[DeviceDescription]], batches: list[list[Frame]],
                 open_errors: tuple[int, ...] = ()) -> None:
        self.found = list(found)
        self.batches = list(batches)
        self.open_errors = set(open_errors)
        self.finds = 0
        self.opens = 0
        self.sessions: list[OakSession] = []
        self.mcap_paths: list[object] = []

    def find(self) -> list[DeviceDescription]:
        self.finds += 1
        return self.found.pop(0) if len(self.found) > 1 else self.found[0]

    def open(self, device_id: str | None, config: OakConfig, record_mcap) -> OakSession:
        self.opens += 1
        self.mcap_paths.append(record_mcap)
        if self.opens in self.open_errors:
            raise SourceError("oak: depthai could not start the device (X_LINK_DEVICE_ALREADY_IN_USE)")
        dai = import_depthai()
        frames = self.batches.pop(0) if self.batches else []
        queue = dai.MessageQueue("depth", max(len(frames), 1), True)
        for f in frames:
            queue.send(imgframe_from_frame(f))
        session = OakSession(queue, device_info={"kind": "oak", "device_id": device_id or DEV.device_id,
                                                 "session": len(self.sessions)})
        self.sessions.append(session)
        return session


# -- conversion ------------------------------------------------------------------------------

def test_timedelta_conversion_is_exact():
    assert timedelta_ns(dt.timedelta(days=2, seconds=3, microseconds=7)) == (2 * 86400 + 3) * 10**9 + 7000
    assert timedelta_ns(ns_timedelta(123_456_789_999)) == 123_456_789_000


def test_frame_from_imgframe_round_trip():
    f = _frame(3)
    msg = imgframe_from_frame(f, sequence_num=42)
    got = frame_from_imgframe(msg, index=9, source="oak")
    np.testing.assert_array_equal(got.depth_mm, f.depth_mm)
    assert got.intrinsics == K and got.index == 9 and got.source == "oak"
    assert got.capture_ns == f.capture_ns // 1000 * 1000
    assert got.extras == {"sequence_num": 42, "device_timestamp_ns": got.capture_ns}
    assert got.depth_mm.flags.owndata or got.depth_mm.base is not None


def test_intrinsics_come_from_the_transformation_or_the_fallback():
    dai = import_depthai()
    msg = dai.ImgFrame()
    msg.setCvFrame(np.zeros((40, 64), np.uint16), dai.ImgFrame.Type.RAW16)
    with pytest.raises(SourceError, match="no intrinsics"):
        intrinsics_of(msg)
    assert intrinsics_of(msg, K) == K
    with pytest.raises(SourceError, match="64x40"):
        intrinsics_of(msg, Intrinsics(fx=1, fy=1, cx=0, cy=0, width=10, height=10))
    msg.setTransformation(dai.ImgTransformation(64, 40, [[200.0, 0, 30.0], [0, 201.0, 20.0], [0, 0, 1]]))
    assert intrinsics_of(msg, K) == Intrinsics(fx=200.0, fy=201.0, cx=30.0, cy=20.0, width=64, height=40)


def test_non_depth_frames_are_refused():
    dai = import_depthai()
    msg = dai.ImgFrame()
    msg.setCvFrame(np.zeros((40, 64), np.uint8), dai.ImgFrame.Type.GRAY8)
    with pytest.raises(SourceError, match="not RAW16"):
        frame_from_imgframe(msg, index=0, source="oak", fallback_intrinsics=K)
    with pytest.raises(SourceError, match="ImgFrame"):
        frame_from_imgframe(dai.Buffer(), index=0, source="oak")


# -- no device -------------------------------------------------------------------------------

def test_no_device_is_one_line_error():
    from hhpe.replay.sources import open_source

    try:
        open_source("oak").close()
    except DeviceNotFoundError as e:
        assert "no OAK device found" in str(e) and "\n" not in str(e)
    else:
        pytest.skip("an OAK is connected")


def test_missing_mxid_names_the_ones_found():
    fake = FakeDevices([[DEV]], [])
    with pytest.raises(DeviceNotFoundError, match=DEV.device_id):
        OakSource("OTHER", find=fake.find, open_session=fake.open)
    assert fake.opens == 0


# -- reconnect -------------------------------------------------------------------------------

def test_unplug_reconnects_with_backoff_and_reports_status():
    statuses = []
    # find: present at open; absent for two attempts after the unplug; then back.
    fake = FakeDevices([[DEV], [], [], [DEV]], [[_frame(i) for i in range(3)], [_frame(i) for i in (3, 4)]])
    src = OakSource(DEV.device_id, reconnect=FAST, find=fake.find, open_session=fake.open,
                    on_status=statuses.append)
    got = []
    for frame in src:
        got.append(frame)
        if len(got) == 3:
            fake.sessions[0].queue.close()   # the unplug: depthai closes the device's queues
        if len(got) == 5:
            break
    src.close()
    assert [f.index for f in got] == [0, 1, 2, 3, 4]
    for f, i in zip(got, range(5), strict=True):
        np.testing.assert_array_equal(f.depth_mm, _frame(i).depth_mm)
        assert f.intrinsics == K and f.capture_ns == _frame(i).capture_ns // 1000 * 1000
        assert f.source == f"oak:{DEV.device_id}"
    assert src.reconnects == 1 and fake.opens == 2 and fake.finds == 4
    states = [(s.state, s.attempt, s.retry_in_s) for s in statuses]
    assert states == [("streaming", 0, None),
                      ("reconnecting", 1, 0.001), ("reconnecting", 2, 0.002), ("reconnecting", 3, 0.004),
                      ("streaming", 3, None), ("closed", 0, None)]
    assert "queue closed" in statuses[1].message and "back after 3 attempts" in statuses[4].message
    assert src.status.state == "closed" and src.status_history == statuses
    assert src.device_info["session"] == 1


def test_device_that_never_comes_back_raises_after_the_attempts():
    fake = FakeDevices([[DEV], []], [[_frame(0)]])
    policy = ReconnectPolicy(initial_delay_s=0.0, max_attempts=3)
    src = OakSource(None, reconnect=policy, find=fake.find, open_session=fake.open)
    got = []
    with pytest.raises(DeviceLostError, match="not back after 3 attempts") as e:
        for frame in src:
            got.append(frame)
            fake.sessions[0].queue.close()
    assert len(got) == 1 and "\n" not in str(e.value)
    assert src.status.state == "lost" and src.status.attempt == 3
    assert [s.state for s in src.status_history] == ["streaming"] + ["reconnecting"] * 3 + ["lost"]
    src.close()


def test_a_stalled_device_counts_as_lost_and_failed_opens_are_retried():
    # The first session delivers one frame and then nothing: after frame_timeout_s it counts as
    # lost. The first reopen fails (device busy), the second works.
    fake = FakeDevices([[DEV]], [[_frame(0)], [_frame(1)]], open_errors=(2,))
    src = OakSource(None, config=OakConfig(frame_timeout_s=0.05, first_frame_timeout_s=60.0), reconnect=FAST,
                    find=fake.find, open_session=fake.open)
    it = iter(src)
    assert next(it).index == 0
    second = next(it)
    assert second.index == 1
    np.testing.assert_array_equal(second.depth_mm, _frame(1).depth_mm)
    history = src.status_history
    assert "no frame for 0.05 s" in history[1].message
    assert [s.state for s in history] == ["streaming", "reconnecting", "reconnecting", "streaming"]
    src.close()


def test_close_from_another_thread_interrupts_the_backoff():
    fake = FakeDevices([[DEV], []], [[_frame(0)]])
    slow = ReconnectPolicy(initial_delay_s=600.0, max_delay_s=600.0, max_attempts=None)
    src = OakSource(None, reconnect=slow, find=fake.find, open_session=fake.open)
    waiting = threading.Event()
    src.on_status = lambda s: waiting.set() if s.state == "reconnecting" else None
    got = []

    def consume() -> None:
        for frame in src:
            got.append(frame)
            fake.sessions[0].queue.close()

    t = threading.Thread(target=consume)
    t.start()
    assert waiting.wait(JOIN_S)
    src.close()
    t.join(JOIN_S)
    assert not t.is_alive() and len(got) == 1 and src.status.state == "closed"


def test_close_while_streaming_ends_the_iteration():
    fake = FakeDevices([[DEV]], [[_frame(0)]])
    src = OakSource(None, config=OakConfig(frame_timeout_s=600.0, first_frame_timeout_s=600.0), find=fake.find,
                    open_session=fake.open)
    got = []
    t = threading.Thread(target=lambda: got.extend(src))
    t.start()
    src.close()      # closes the queue the consumer waits on
    t.join(JOIN_S)
    assert not t.is_alive() and len(got) <= 1 and fake.opens == 1


def test_mcap_path_per_session(tmp_path):
    fake = FakeDevices([[DEV]], [[_frame(0)], [_frame(1)]])
    src = OakSource(None, reconnect=FAST, record_mcap=tmp_path / "rec.mcap", find=fake.find,
                    open_session=fake.open)
    it = iter(src)
    next(it)
    fake.sessions[0].queue.close()
    next(it)
    src.close()
    assert fake.mcap_paths == [tmp_path / "rec.mcap", tmp_path / "rec.1.mcap"]


# -- policy and options ----------------------------------------------------------------------

def test_backoff_doubles_up_to_the_cap():
    p = ReconnectPolicy(initial_delay_s=0.5, factor=2.0, max_delay_s=5.0, max_attempts=None)
    assert [p.delay_s(k) for k in range(1, 7)] == [0.5, 1.0, 2.0, 4.0, 5.0, 5.0]
    assert p.delay_s(10_000) == 5.0
    with pytest.raises(ValueError):
        p.delay_s(0)
    with pytest.raises(ValueError):
        ReconnectPolicy(factor=0.5)
    with pytest.raises(ValueError):
        ReconnectPolicy(max_attempts=0)


def test_uri_options():
    config, policy = config_from_spec(parse_uri("oak:ABC?fps=60&size=1280x800&preset=fast_density&attempts=0"
                                                "&backoff=0.1&max_backoff=2&timeout=1.5"))
    assert config == OakConfig(size=(1280, 800), fps=60.0, preset="FAST_DENSITY", frame_timeout_s=1.5)
    assert config.first_frame_timeout_s == OakConfig().first_frame_timeout_s
    assert policy == ReconnectPolicy(initial_delay_s=0.1, max_delay_s=2.0, max_attempts=None)
    assert config_from_spec(parse_uri("oak")) == (OakConfig(), ReconnectPolicy())
    for bad in ("oak?size=640", "oak?fps=fast", "oak?fps=0", "oak?attempts=-1", "oak?exposure=3"):
        with pytest.raises(SourceError):
            config_from_spec(parse_uri(bad))
