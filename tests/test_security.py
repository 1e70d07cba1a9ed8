"""Security: CURVE on the ZeroMQ stream (hhpe-keys, a CURVE publisher, clients with and without
the key), bounded inbound frames, loopback-only binds, and no unpickling or eval in the package.

Real sockets and a real subscriber process; every wait is bounded by a timeout, never asserted on.
"""

from __future__ import annotations

import json
import re
import shutil
import stat
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import zmq
from processes import finish

from hhpe.pipeline.cli.keys import keys_main
from hhpe.pipeline.client import MAX_FRAME_BYTES, subscribe
from hhpe.pipeline.keys import CurveKeyError, read_key, write_keypair
from hhpe.pipeline.wire import TOPIC_JOINTS, encode
from hhpe.pipeline.zmq_sink import InsecureBindError, ZmqPublisher
from hhpe.replay.errors import HhpeError

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 30.0
FIELDS = {"frame_index": 0, "capture_ns": 0, "status": "ok", "source": "test", "variant": "none",
          "latency_ms": {"total": 1.0}}
JOINTS = np.arange(63, dtype=np.float32).reshape(21, 3)


@pytest.fixture
def keys(tmp_path):
    return write_keypair(tmp_path / "server")


def test_hhpe_keys_writes_a_z85_pair_with_a_private_secret_and_refuses_to_overwrite(tmp_path, capsys):
    stem = tmp_path / "server"
    assert keys_main(["--out", str(stem)]) == 0
    secret, public = tmp_path / "server.key", tmp_path / "server.pub"
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    sec, pub = read_key(secret), read_key(public)
    assert len(sec) == len(pub) == 40 and zmq.curve_public(sec) == pub    # a matching pair
    assert keys_main(["--out", str(stem)]) == 2
    err = capsys.readouterr().err   # the library's KeyExistsError, with the command's own flag in it
    assert "exists" in err and "without --force" in err and read_key(secret) == sec  # untouched
    assert keys_main(["--out", str(stem), "--force"]) == 0
    assert read_key(secret) != sec and stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert keys_main(["--out", str(tmp_path / "missing" / "k")]) == 2


@pytest.mark.parametrize("key", ["short", "x" * 41, b"\xff" * 40, "~" * 40])
def test_bad_keys_are_typed_errors(key, tmp_path):
    with pytest.raises(CurveKeyError):
        read_key(key)
    path = tmp_path / "bad.pub"
    path.write_bytes(key.encode() if isinstance(key, str) else key)
    with pytest.raises(CurveKeyError, match=re.escape(str(path))):
        read_key(path)
    with pytest.raises(CurveKeyError, match="cannot read"):
        read_key(tmp_path / "none.pub")
    with pytest.raises(CurveKeyError):
        ZmqPublisher("tcp://127.0.0.1:*", curve_secret_key=path)
    with pytest.raises(CurveKeyError):
        subscribe("tcp://127.0.0.1:1", server_key=path)
    assert issubclass(CurveKeyError, HhpeError)


@pytest.mark.subprocess
def test_a_subscriber_process_receives_over_curve_on_a_network_bind(keys, tmp_path):
    secret, public = keys
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # CURVE on a non-loopback address: allowed, no warning
        pub = ZmqPublisher("tcp://0.0.0.0:*", curve_secret_key=secret)
    out = tmp_path / "messages.jsonl"
    with pub:
        assert pub.curve
        port = pub.endpoint.rsplit(":", 1)[1]
        code = "import sys; from hhpe.pipeline.cli.record import listen_main; sys.exit(listen_main(sys.argv[1:]))"
        proc = subprocess.Popen([sys.executable, "-c", code, "--endpoint", f"tcp://127.0.0.1:{port}",
                                 "--server-key", str(public), "--count", "5", "--out", str(out),
                                 "--timeout", str(TIMEOUT_S), "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert pub.wait_for_subscriber(TIMEOUT_S), "the CURVE client never completed the handshake"
            for i in range(5):
                assert pub.publish({**FIELDS, "frame_index": i}, JOINTS + i)
        finally:
            rc, _, err = finish(proc, TIMEOUT_S)
    assert rc == 0, err
    got = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["header"]["seq"] for r in got] == list(range(5))
    np.testing.assert_array_equal(np.array(got[4]["joints_mm"], dtype=np.float32), JOINTS + 4)


def test_subscribers_without_the_right_server_key_receive_nothing(keys, tmp_path):
    secret, public = keys
    _, other_public = write_keypair(tmp_path / "other")
    with ZmqPublisher("tcp://127.0.0.1:*", curve_secret_key=secret) as pub:
        plain = subscribe(pub.endpoint, timeout_s=0.5)
        wrong = subscribe(pub.endpoint, timeout_s=0.5, server_key=other_public)
        # Neither completes the CURVE handshake, so neither subscription ever reaches the publisher.
        assert not pub.wait_for_subscriber(1.0)
        right = subscribe(pub.endpoint, timeout_s=TIMEOUT_S, server_key=public)
        assert pub.wait_for_subscriber(TIMEOUT_S)
        for i in range(20):
            pub.publish({**FIELDS, "frame_index": i}, JOINTS)
        with right:
            assert [m.seq for _, m in zip(range(20), right, strict=False)] == list(range(20))
        with plain, wrong:
            assert list(plain) == [] and plain.timed_out and plain.malformed == 0
            assert list(wrong) == [] and wrong.timed_out and wrong.malformed == 0


def test_a_network_bind_without_curve_or_insecure_is_refused(keys):
    with pytest.raises(InsecureBindError, match=r"tcp://0\.0\.0\.0:\*.*CURVE") as e:
        ZmqPublisher("tcp://0.0.0.0:*")
    assert isinstance(e.value, HhpeError)
    with pytest.raises(InsecureBindError):
        ZmqPublisher("tcp://[::]:*")


def test_a_frame_larger_than_any_valid_one_is_dropped_before_it_is_allocated():
    """A rogue publisher sends an 8 MB 'header': ZeroMQ drops the connection on the frame's size
    field (MAXMSGSIZE) without allocating it; the client never sees it, not even as a malformed
    message, and hears nothing more from that publisher."""
    ctx = zmq.Context()
    rogue = ctx.socket(zmq.XPUB)
    rogue.setsockopt(zmq.LINGER, 0)
    port = rogue.bind_to_random_port("tcp://127.0.0.1")
    try:
        with subscribe(f"tcp://127.0.0.1:{port}", timeout_s=1.0) as sub:
            assert rogue.poll(TIMEOUT_S * 1000), "the client never subscribed"
            rogue.recv()
            good = encode({**FIELDS, "seq": 7}, JOINTS)
            rogue.send_multipart(good)
            assert next(sub).seq == 7                       # the connection works
            rogue.send_multipart([TOPIC_JOINTS, b" " * (8 * 2**20), good[2]])
            for _ in range(5):
                rogue.send_multipart(good)
            assert list(sub) == [] and sub.timed_out
            assert sub.received == 1 and sub.malformed == 0   # the 8 MB message never reached the decoder
    finally:
        rogue.close()
        ctx.term()
    assert MAX_FRAME_BYTES == 65536


# -- nothing is unpickled or evaluated ------------------------------------------------------------

_FORBIDDEN = [
    (re.compile(r"^\s*(import|from)\s+(pickle|cPickle|dill|shelve|marshal|joblib)\b", re.M), "a pickle module"),
    (re.compile(r"\b(pickle|marshal|dill|joblib)\.loads?\("), "unpickling"),
    (re.compile(r"\btorch\.load\("), "torch.load (pickle)"),
    (re.compile(r"(?<![.\w])eval\("), "eval"),
    (re.compile(r"(?<![.\w])exec\("), "exec"),
    (re.compile(r"\byaml\.load\("), "yaml.load"),
    (re.compile(r"allow_pickle\s*=\s*True"), "allow_pickle=True"),
]


def test_the_package_never_unpickles_or_evaluates():
    files = [p for d in ("device", "pipeline", "models", "replay") for p in (ROOT / d).rglob("*.py")]
    assert len(files) > 20
    for path in files:
        text = path.read_text()
        for pattern, what in _FORBIDDEN:
            m = pattern.search(text)
            assert m is None, f"{path.relative_to(ROOT)}: {what}: {m.group(0)!r}"
        # Every np.load says allow_pickle=False (numpy's default, but stated where it is read).
        for m in re.finditer(r"np\.load\(([^)]*)\)", text):
            assert "allow_pickle=False" in m.group(1), f"{path.relative_to(ROOT)}: {m.group(0)}"


def test_a_model_that_does_not_match_its_manifest_is_refused_before_loading(tmp_path):
    from hhpe.pipeline.estimator import ModelError, ModelSet, create_estimator, default_models_dir

    models = tmp_path / "weights"
    shutil.copytree(default_models_dir(), models)
    target = models / "hier_sa.l2.int8.onnx"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01          # one bit
    target.write_bytes(bytes(data))
    with pytest.raises(ModelError, match=re.escape(str(target)) + ".*sha256.*refusing"):
        create_estimator("hier_sa", ModelSet(models))
    assert create_estimator("holi", ModelSet(models)).name == "holi"   # the other models still load
