"""Sinks: the protocol every output of the stream follows, the one message each gets per frame,
and the eval sink's joint error.

A user-written sink (one class, below) is given to the stream through its public path,
``Stream(config, sinks=[...])``, beside the built-in ones, on the labelled bundled clip with real
ZeroMQ sockets. No timing assertions: waits are bounded by generous timeouts.
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import N_JOINTS
from hhpe.pipeline.client import subscribe
from hhpe.pipeline.config import StreamConfigError, StreamError
from hhpe.pipeline.eval_sink import EvalSink
from hhpe.pipeline.sinks import PoseMessage, Sink, SummaryJsonSink
from hhpe.pipeline.stream import Stream, StreamConfig, run_stream
from hhpe.pipeline.wire import STATUSES, decode, encode
from hhpe.pipeline.zmq_sink import ZmqSink, pose_header
from hhpe.replay.errors import DatasetNotFoundError
from hhpe.replay.frame import Frame

TIMEOUT_S = 120.0   # generous: only reached when something is broken
FRAMES = 6


class Recorder(Sink):
    """A user's sink: keeps every message, says what it saw in the summary."""

    name = "recorder"

    def __init__(self, *, accept: bool = True, finish_in_time: bool = True) -> None:
        self.accept = accept
        self.finish_in_time = finish_in_time
        self.messages: list[PoseMessage] = []
        self.threads: set[str] = set()
        self.started = self.closed = 0
        self.ended: list[str] = []
        self.summaries: list[dict] = []

    def start(self, stop: threading.Event) -> None:
        self.started += 1

    def publish(self, msg: PoseMessage) -> bool:
        self.messages.append(msg)
        self.threads.add(threading.current_thread().name)
        return self.accept

    def finish(self, message: str, timeout_s: float) -> bool:
        self.ended.append(message)
        if self.finish_in_time:
            self.close()
        return self.finish_in_time

    def close(self) -> None:
        self.closed += 1

    def summary(self) -> dict:
        return {"recorder_frames": len(self.messages)}

    def final_summary(self, summary) -> None:
        self.summaries.append(dict(summary))


def _config(source: str = "replay:nyu", **kw) -> StreamConfig:
    return StreamConfig(source=source, variant="hier_sa", zmq_bind="tcp://127.0.0.1:*", rerun="off",
                        fast=True, frames=FRAMES, **kw)


def _zmq(stream: Stream) -> ZmqSink:
    return next(sink for sink in stream.sinks if isinstance(sink, ZmqSink))


def test_a_users_sink_gets_every_frames_message_the_same_one_zeromq_sends():
    mine = Recorder()
    stream = Stream(_config(wait_subscriber_s=TIMEOUT_S), sinks=[mine])
    assert stream.sinks[-1] is mine   # after the built-in sinks
    with subscribe(_zmq(stream).publisher.endpoint, timeout_s=TIMEOUT_S) as messages:
        s = run_stream(stream)
        wire = [next(messages) for _ in range(FRAMES)]
    assert [m.frame_index for m in mine.messages] == list(range(FRAMES))
    assert mine.threads == {"hhpe-estimator"} and mine.started == 1 and mine.closed == 1
    assert mine.ended == ["hhpe-stream: frame limit"]
    assert s["recorder_frames"] == FRAMES and s["published"] == FRAMES
    assert list(s)[-1] == "recorder_frames"   # a user sink's keys come after the stream's own
    for msg, got in zip(mine.messages, wire, strict=True):
        assert msg.status in STATUSES and msg.latency_ms["total"] > 0
        assert msg.has_pose   # every frame of the clip shows a hand
        assert msg.joints_mm.shape == (N_JOINTS, 3) and np.isfinite(msg.joints_mm).all()
        # the clip has labels: the eval sink's error is in the message, and on the wire rounded
        assert msg.error_mm is not None and 0 < msg.error_mm < 100
        assert got.frame_index == msg.frame_index and got.capture_ns == msg.capture_ns
        assert got.status == msg.status and got.latency_ms == msg.latency_ms
        assert got.error_mm == round(msg.error_mm, 3)
        np.testing.assert_array_equal(got.joints, msg.joints_mm.astype(np.float32))
    # the summary's mean error is the mean of the messages' errors (the eval sink's, unrounded)
    assert s["error_frames"] == FRAMES
    assert s["mean_error_mm"] == round(float(np.mean([m.error_mm for m in mine.messages])), 3)


def test_a_sink_that_refuses_is_counted_and_one_that_does_not_finish_is_left_open():
    refusing, stuck = Recorder(accept=False), Recorder(finish_in_time=False)
    notices: list[str] = []
    s = run_stream(Stream(_config(), sinks=[refusing, stuck], notify=notices.append))
    assert len(refusing.messages) == len(stuck.messages) == FRAMES
    assert s["published"] == 0 and s["dropped"]["sink_full"] == FRAMES
    assert s["frames_in"] == s["published"] + sum(s["dropped"].values())
    assert refusing.closed == 1 and stuck.closed == 0   # never closed under a thread still in it
    assert any(n == "recorder did not finish within 5 s; leaving it open" for n in notices), notices


def _frame(truth: np.ndarray | None) -> Frame:
    k = Intrinsics(fx=500.0, fy=500.0, cx=32.0, cy=24.0, width=64, height=48)
    return Frame(depth_mm=np.zeros((48, 64), np.uint16), intrinsics=k, capture_ns=0, source="test", index=0,
                 joints_mm=truth)


def test_eval_error_is_the_mean_distance_over_the_joints_labelled():
    rng = np.random.default_rng(0)
    truth = rng.uniform(-80, 80, (N_JOINTS, 3)).astype(np.float32) + np.float32([0, 0, 400])
    # every joint 5 mm off, each in a direction of its own in the x-y plane
    angle = rng.uniform(0, 2 * np.pi, N_JOINTS)
    offset = np.stack([5 * np.cos(angle), 5 * np.sin(angle), np.zeros(N_JOINTS)], axis=1)
    joints = truth + offset
    evaluator = EvalSink()
    assert evaluator.error_mm(_frame(truth), joints) == pytest.approx(5.0, abs=1e-4)
    unlabelled = truth.copy()
    unlabelled[:10] = np.nan    # a dataset without a counterpart for some joints: over the others
    joints[10:] = truth[10:] + [0, 0, 12.0]
    assert evaluator.error_mm(_frame(unlabelled), joints) == pytest.approx(12.0, abs=1e-4)
    assert evaluator.error_mm(_frame(None), joints) is None


def test_the_eval_sink_summarises_what_it_was_given():
    truth = np.zeros((N_JOINTS, 3), np.float32)
    evaluator = EvalSink()
    for error, raw_offset in ((2.0, 4.0), (4.0, 8.0)):
        msg = PoseMessage(frame=_frame(truth), status="ok", joints_mm=truth, centre_mm=None,
                          raw_joints_mm=truth + np.float32([raw_offset, 0, 0]), latency_ms={"total": 1.0},
                          source="test", variant="v", hand="right", error_mm=error)
        assert evaluator.publish(msg)
    assert evaluator.summary() == {"mean_error_mm": 3.0, "error_frames": 2, "mean_error_raw_mm": 6.0}
    assert EvalSink().summary() == {}   # nothing labelled: no keys (as a source without labels)


def test_pose_header_is_wire_format_v1_with_optional_keys_only_when_set():
    joints = np.full((N_JOINTS, 3), np.nan, np.float32)
    bare = PoseMessage(frame=_frame(None), status="no_hand", joints_mm=joints, raw_joints_mm=None, centre_mm=None,
                       latency_ms={"wait": 0.1, "total": 2.5}, source="replay:x", variant="hier_sa", hand="left")
    assert list(pose_header(bare)) == ["frame_index", "capture_ns", "status", "source", "variant", "hand",
                                       "latency_ms"]
    full = PoseMessage(frame=_frame(None), status="no_pose", joints_mm=joints, raw_joints_mm=None, centre_mm=None,
                       latency_ms={"total": 2.5}, source="replay:x", variant="hybr_hier_sa", hand="right",
                       degraded=("over_budget",), reason="no valid pose", pso_energy={"layer0": 1.5},
                       error_mm=7.12345)
    h = pose_header(full)
    assert list(h)[7:] == ["error_mm", "degraded", "reason", "pso_energy"]
    assert h["error_mm"] == 7.123 and h["degraded"] == ["over_budget"]
    got = decode(encode({"seq": 0, **h}, full.joints_mm))
    assert got.status == "no_pose" and got.header["reason"] == "no valid pose" and np.isnan(got.joints).all()


def test_a_stream_that_cannot_open_closes_the_sinks_it_was_given(tmp_path):
    mine = Recorder()
    with pytest.raises(DatasetNotFoundError):
        Stream(_config(source=f"replay:png:{tmp_path / 'absent'}"), sinks=[mine])
    assert mine.closed == 1 and mine.started == 0 and not mine.messages


def test_the_summary_writer_is_a_sink_that_writes_the_runs_whole_summary_once(tmp_path):
    """``summary_json`` (``--summary-json``) is a sink: the file holds the summary run_stream
    returns, which every sink is handed once, after the run (the file before anything prints)."""
    mine = Recorder()
    path = tmp_path / "s.json"
    stream = Stream(_config(summary_json=str(path)), sinks=[mine])
    assert isinstance(stream.sinks[0], SummaryJsonSink)
    s = run_stream(stream)
    assert json.loads(path.read_text()) == json.loads(json.dumps(s))
    assert s["published"] == FRAMES and mine.summaries == [s]
    assert stream.final_summary() == s and len(mine.summaries) == 1   # once


def test_a_summary_writer_with_nowhere_to_write_is_a_typed_error(tmp_path):
    with pytest.raises(StreamConfigError, match="does not exist") as e:
        SummaryJsonSink(tmp_path / "absent" / "s.json")
    assert e.value.setting == "summary_json"
    # A file that cannot be written at the end (here a folder by that name): a StreamError naming it.
    (tmp_path / "taken").mkdir()
    with pytest.raises(StreamError, match="taken: cannot write the summary"):
        SummaryJsonSink(tmp_path / "taken").final_summary({"frames_in": 1})
