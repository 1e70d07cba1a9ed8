"""The ZeroMQ publisher and client, with real subscribers in other processes over tcp and ipc.

No timing assertions: every wait is bounded by a generous timeout, and readiness is signalled
(XPUB subscription notifications, a subscriber's "ready" line) instead of slept for.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from processes import finish

from hhpe.models.hand import JOINT_NAMES
from hhpe.pipeline.client import subscribe
from hhpe.pipeline.wire import TOPIC_JOINTS, Message, StatusMessage, encode
from hhpe.pipeline.zmq_sink import (
    DEFAULT_ENDPOINT,
    InsecureBindError,
    InsecureBindWarning,
    ZmqPublisher,
    ZmqSinkError,
    is_local_endpoint,
)

TIMEOUT_S = 60.0   # generous: only reached when something is broken
FIELDS = {"capture_ns": 0, "status": "ok", "source": "test", "variant": "none"}


def _header(i: int, **extra: object) -> dict:
    status = ("ok", "degraded", "no_hand")[i % 3]
    return {**FIELDS, "frame_index": 100 + i, "capture_ns": 33_333_333 * i, "status": status,
            "latency_ms": {"segment": 0.25 * i, "total": 1.0 + i},
            **({"degraded": ["pso_generations"]} if status == "degraded" else {}), **extra}


def _joints(i: int) -> np.ndarray:
    return (np.arange(63, dtype=np.float32).reshape(21, 3) + 1000.0 * i).astype(np.float32)


def _listener(endpoint: str, out: Path, count: int) -> subprocess.Popen:
    """hhpe-listen in another interpreter, recording ``count`` messages to ``out``."""
    code = "import sys; from hhpe.pipeline.cli.record import listen_main; sys.exit(listen_main(sys.argv[1:]))"
    return subprocess.Popen([sys.executable, "-c", code, "--endpoint", endpoint, "--count", str(count),
                             "--out", str(out), "--timeout", str(TIMEOUT_S), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    return finish(proc, TIMEOUT_S)


@pytest.fixture
def ipc_endpoint():
    # ipc paths are limited to 107 characters: pytest's tmp_path can be longer.
    d = tempfile.mkdtemp(prefix="hhpe-", dir="/tmp")
    path = os.path.join(d, "s")
    yield f"ipc://{path}"
    for p in (path, d):
        try:
            os.remove(p) if p == path else os.rmdir(p)
        except OSError:
            pass


def _check_received(records: list[dict], n: int) -> None:
    assert len(records) == n
    for i, rec in enumerate(records):
        h = rec["header"]
        assert h["seq"] == i and h["frame_index"] == 100 + i and h["capture_ns"] == 33_333_333 * i
        assert h["status"] == ("ok", "degraded", "no_hand")[i % 3]
        assert h["latency_ms"] == {"segment": 0.25 * i, "total": 1.0 + i}
        assert h["shape"] == [21, 3] and h["dtype"] == "<f4" and h["joint_names"] == list(JOINT_NAMES)
        np.testing.assert_array_equal(np.array(rec["joints_mm"], dtype=np.float32), _joints(i))


@pytest.mark.subprocess
@pytest.mark.parametrize("transport", ["tcp", "ipc"])
def test_subscriber_in_another_process(transport, tmp_path, ipc_endpoint):
    bind = "tcp://127.0.0.1:*" if transport == "tcp" else ipc_endpoint
    n = 6
    with ZmqPublisher(bind) as pub:
        out = tmp_path / "messages.jsonl"
        proc = _listener(pub.endpoint, out, n)
        try:
            assert pub.wait_for_subscriber(TIMEOUT_S), "the listener never subscribed"
            for i in range(n):
                assert pub.publish(_header(i), _joints(i))
        finally:
            rc, _, err = _finish(proc)
        assert rc == 0, err
        assert pub.sent == n and pub.seq == n and pub.dropped == 0
    _check_received([json.loads(line) for line in out.read_text().splitlines()], n)
    assert f"{n} messages" in err


@pytest.mark.subprocess
def test_stalled_subscriber_never_blocks_the_publisher(tmp_path):
    """A subscriber that connects and never reads: 20k publishes still complete, all counted."""
    code = ("import sys, zmq; s = zmq.Context().socket(zmq.SUB); s.setsockopt(zmq.RCVHWM, 1); "
            "s.setsockopt(zmq.SUBSCRIBE, b'hhpe.'); s.connect(sys.argv[1]); print('ready', flush=True); "
            "sys.stdin.read()")
    with ZmqPublisher("tcp://127.0.0.1:*", sndhwm=4) as pub:
        proc = subprocess.Popen([sys.executable, "-c", code, pub.endpoint], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            assert pub.wait_for_subscriber(TIMEOUT_S)
            joints = _joints(1)
            header = _header(0)
            for _ in range(20_000):
                pub.publish(header, joints)
            assert pub.sent + pub.dropped == 20_000 and pub.seq == 20_000
            assert pub.subscriptions == 1
        finally:
            proc.stdin.close()  # the subscriber exits when its stdin closes
            try:
                proc.wait(timeout=TIMEOUT_S)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()


@pytest.mark.subprocess
def test_late_joiner_gets_the_next_frame(tmp_path):
    with ZmqPublisher("tcp://127.0.0.1:*") as pub:
        for i in range(5):                     # nobody listens yet: these go nowhere
            pub.publish(_header(i), _joints(i))
        out = tmp_path / "late.jsonl"
        proc = _listener(pub.endpoint, out, 1)
        try:
            # Once XPUB has reported the subscription, it is in effect: the next frame reaches it.
            assert pub.wait_for_subscriber(TIMEOUT_S)
            pub.publish(_header(5), _joints(5))
        finally:
            rc, _, err = _finish(proc)
        assert rc == 0, err
    (rec,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert rec["header"]["seq"] == 5 and rec["header"]["frame_index"] == 105
    np.testing.assert_array_equal(np.array(rec["joints_mm"], dtype=np.float32), _joints(5))


def test_client_latest_only_and_status():
    with ZmqPublisher("tcp://127.0.0.1:*") as pub, \
            subscribe(pub.endpoint, timeout_s=TIMEOUT_S, latest_only=True, include_status=True) as sub:
        assert pub.wait_for_subscriber(TIMEOUT_S)
        assert pub.publish_status(state="reconnecting", message="OAK lost")
        status = next(sub)
        assert isinstance(status, StatusMessage) and status.state == "reconnecting"
        for i in range(10):
            pub.publish(_header(i), _joints(i))
        # Wait until everything is queued: a probe message marks the end.
        pub.publish_status(state="probe", message="end of burst")
        newest = next(sub)
        while not (isinstance(newest, StatusMessage) and newest.state == "probe"):
            newest = next(sub)
        assert sub.skipped >= 1


def test_client_times_out_and_closes_cleanly():
    with ZmqPublisher("tcp://127.0.0.1:*") as pub:
        sub = subscribe(pub.endpoint, timeout_s=0.2)
        assert list(sub) == [] and sub.timed_out
        sub.close()
        sub.close()
        assert list(sub) == []


def test_client_skips_malformed_messages_and_gets_raw_joints():
    with ZmqPublisher("tcp://127.0.0.1:*") as pub, subscribe(pub.endpoint, timeout_s=TIMEOUT_S) as sub:
        assert pub.wait_for_subscriber(TIMEOUT_S)
        pub._socket.send_multipart([TOPIC_JOINTS, b"{garbage", b""])   # not v1: skipped and counted
        pub.publish(_header(0), _joints(1), raw_joints_mm=_joints(2))
        msg = next(sub)
        assert isinstance(msg, Message) and msg.seq == 0 and sub.malformed == 1 and sub.received == 1
        np.testing.assert_array_equal(msg.joints, _joints(1))
        np.testing.assert_array_equal(msg.raw_joints, _joints(2))


def test_strict_client_raises_on_malformed_messages():
    from hhpe.pipeline.wire import WireFormatError

    with ZmqPublisher("tcp://127.0.0.1:*") as pub, \
            subscribe(pub.endpoint, timeout_s=TIMEOUT_S, strict=True) as sub:
        assert pub.wait_for_subscriber(TIMEOUT_S)
        pub._socket.send_multipart([TOPIC_JOINTS, b"{}", b""])
        with pytest.raises(WireFormatError):
            next(sub)


def test_publisher_assigns_seq_and_validates():
    with ZmqPublisher("tcp://127.0.0.1:*") as pub:
        with pytest.raises(ValueError, match="seq"):
            pub.publish({**_header(0), "seq": 3}, _joints(0))
        from hhpe.pipeline.wire import WireFormatError

        with pytest.raises(WireFormatError):
            pub.publish({**_header(0), "status": "bad"}, _joints(0))
    assert pub.closed
    with pytest.raises(ValueError, match="closed"):
        pub.publish(_header(0), _joints(0))
    pub.close()


@pytest.mark.parametrize(("endpoint", "local"), [
    (DEFAULT_ENDPOINT, True),
    ("tcp://127.0.0.5:1", True),
    ("tcp://localhost:5556", True),
    ("tcp://[::1]:5556", True),
    ("tcp://lo:5556", True),
    ("ipc:///tmp/x", True),
    ("inproc://x", True),
    ("tcp://0.0.0.0:5556", False),
    ("tcp://*:5556", False),
    ("tcp://192.168.1.4:5556", False),
    ("tcp://eth0:5556", False),
    ("tcp://[::]:5556", False),
    ("pgm://eth0;239.192.1.1:5555", False),
    ("nonsense", False),
])
def test_is_local_endpoint(endpoint, local):
    assert is_local_endpoint(endpoint) is local


def test_non_loopback_bind_needs_insecure():
    with pytest.raises(InsecureBindError, match="insecure"):
        ZmqPublisher("tcp://0.0.0.0:*")
    with pytest.warns(InsecureBindWarning, match="without authentication"):
        pub = ZmqPublisher("tcp://0.0.0.0:*", insecure=True)
    pub.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ZmqPublisher("tcp://127.0.0.1:*").close()   # loopback: no warning


def test_bind_errors_are_typed():
    with ZmqPublisher("tcp://127.0.0.1:*") as pub:
        with pytest.raises(ZmqSinkError, match="cannot bind"):
            ZmqPublisher(pub.endpoint)          # address in use
    with pytest.raises(ZmqSinkError):
        ZmqPublisher("tcp://127.0.0.1:notaport")


def test_listen_cli_reports_a_timeout_in_one_line(capsys):
    from hhpe.pipeline.cli.record import listen_main

    with ZmqPublisher("tcp://127.0.0.1:*") as pub:
        assert listen_main(["--endpoint", pub.endpoint, "--timeout", "0.2"]) == 1
    err = capsys.readouterr().err
    assert "0 messages" in err and "no message within 0.2 s" in err


def test_message_line():
    from hhpe.pipeline.cli.record import message_line
    from hhpe.pipeline.wire import decode

    line = message_line(decode(encode({**_header(1), "seq": 1, "error_mm": 12.25}, _joints(1))))
    assert line.split()[:5] == ["seq", "1", "frame", "101", "degraded"]
    assert "total    2.00 ms" in line and "error   12.2 mm" in line and "degraded: pso_generations" in line
