"""Wire format v1: encode → decode round trip, the documented bytes, and rejection of malformed input."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hhpe.models.hand import JOINT_NAMES
from hhpe.pipeline.wire import (
    JOINTS_NBYTES,
    MAX_HEADER_BYTES,
    TOPIC_JOINTS,
    TOPIC_STATUS,
    Message,
    StatusMessage,
    WireFormatError,
    decode,
    decode_any,
    decode_status,
    encode,
    encode_status,
)
from hhpe.replay.errors import HhpeError

FIELDS = {"seq": 7, "frame_index": 12, "capture_ns": 123_456_789, "publish_ns": 1_700_000_000_000_000_000,
          "status": "ok", "source": "replay:nyu", "variant": "hier_sa",
          "latency_ms": {"segment": 0.5, "cascade": 3.25, "total": 4.0}}


def _joints(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-300, 900, (21, 3)).astype(np.float32)


def test_round_trip_and_documented_layout():
    joints = _joints()
    frames = encode({**FIELDS, "error_mm": 11.5, "degraded": ["pso_generations"], "pso_energy": {"layer1": 2.5}},
                    joints)
    assert len(frames) == 3 and frames[0] == b"hhpe.joints"
    header = json.loads(frames[1].decode("utf-8"))
    assert header["v"] == 1 and header["dtype"] == "<f4" and header["shape"] == [21, 3]
    assert header["joint_names"] == list(JOINT_NAMES) and header["units"] == "mm"
    assert "raw_joints" not in header
    # Frame 2 is 21*3 little-endian float32, row-major: what a client in C would read.
    assert len(frames[2]) == 252
    assert struct.unpack("<63f", frames[2]) == tuple(joints.ravel().tolist())
    msg = decode(frames)
    assert isinstance(msg, Message)
    assert (msg.seq, msg.frame_index, msg.capture_ns, msg.status) == (7, 12, 123_456_789, "ok")
    assert msg.publish_ns == FIELDS["publish_ns"] and msg.error_mm == 11.5
    assert msg.latency_ms == FIELDS["latency_ms"] and msg.header["degraded"] == ["pso_generations"]
    assert msg.joints.dtype == np.float32 and msg.joints.shape == (21, 3)
    np.testing.assert_array_equal(msg.joints, joints)
    assert msg.raw_joints is None and not msg.joints.flags.writeable


def test_raw_joints_travel_as_a_fourth_frame():
    smooth, raw = _joints(1), _joints(2)
    frames = encode(FIELDS, smooth, raw_joints=raw)
    assert len(frames) == 4 and json.loads(frames[1])["raw_joints"] is True
    msg = decode(frames)
    np.testing.assert_array_equal(msg.joints, smooth)
    np.testing.assert_array_equal(msg.raw_joints, raw)
    with pytest.raises(WireFormatError, match="raw_joints"):
        decode(frames[:3])                 # header promises a 4th frame
    with pytest.raises(WireFormatError, match="raw_joints"):
        decode(encode(FIELDS, smooth) + [frames[3]])  # a 4th frame nobody announced


@pytest.mark.parametrize("status", ["no_hand", "no_pose"])
def test_no_hand_and_no_pose_are_nan_and_publish_ns_defaults_to_now(status):
    fields = {k: v for k, v in FIELDS.items() if k != "publish_ns"}
    msg = decode(encode({**fields, "status": status}, np.full((21, 3), np.nan)))
    assert msg.status == status and np.isnan(msg.joints).all()
    assert isinstance(msg.publish_ns, int) and msg.publish_ns > 1_600_000_000 * 10**9


def test_decode_accepts_zmq_frames_and_memoryviews():
    zmq = pytest.importorskip("zmq")
    frames = encode(FIELDS, _joints())
    msg = decode([zmq.Frame(f) for f in frames])
    np.testing.assert_array_equal(msg.joints, _joints())
    msg2 = decode([memoryview(f) for f in frames])
    assert msg2.header == msg.header


def test_big_endian_host_order_is_irrelevant():
    joints = _joints().astype(">f4")       # whatever the caller's byte order, the wire is little-endian
    frames = encode(FIELDS, joints)
    np.testing.assert_array_equal(decode(frames).joints, joints.astype(np.float32))


def test_status_messages():
    frames = encode_status(state="reconnecting", message="OAK lost; attempt 1 in 0.5 s", attempt=1)
    assert frames[0] == TOPIC_STATUS and len(frames) == 2
    status = decode_status(frames)
    assert isinstance(status, StatusMessage) and status.state == "reconnecting" and status.header["attempt"] == 1
    assert isinstance(decode_any(frames), StatusMessage)
    assert isinstance(decode_any(encode(FIELDS, _joints())), Message)
    with pytest.raises(WireFormatError):
        decode(frames)
    with pytest.raises(WireFormatError):
        decode_status(encode(FIELDS, _joints()))


@pytest.mark.parametrize(("change", "match"), [
    ({"seq": -1}, "seq"),
    ({"seq": 1.5}, "seq"),
    ({"seq": True}, "seq"),
    ({"status": "fine"}, "status"),
    ({"latency_ms": {"segment": 1.0}}, "total"),
    ({"latency_ms": {"total": -1.0}}, "latency"),
    ({"latency_ms": {"total": float("nan")}}, "latency"),
    ({"error_mm": float("inf")}, "error_mm"),
    ({"source": 3}, "source"),
    ({"degraded": "pso"}, "degraded"),
    ({"pso_energy": "high"}, "pso_energy"),
    ({"v": 2}, "set by the encoder"),
    ({"shape": [21, 3]}, "set by the encoder"),
    ({"extra": object()}, "JSON"),
])
def test_encode_refuses_bad_fields(change, match):
    with pytest.raises(WireFormatError, match=match):
        encode({**FIELDS, **change}, _joints())


def test_encode_refuses_missing_field_and_bad_shape():
    with pytest.raises(WireFormatError, match="frame_index"):
        encode({k: v for k, v in FIELDS.items() if k != "frame_index"}, _joints())
    with pytest.raises(WireFormatError, match=r"\(21, 3\)"):
        encode(FIELDS, np.zeros((20, 3)))


def _tamper(key: str, value: object) -> list[bytes]:
    frames = encode(FIELDS, _joints())
    header = json.loads(frames[1])
    if value is KeyError:
        del header[key]
    else:
        header[key] = value
    return [frames[0], json.dumps(header).encode(), frames[2]]


@pytest.mark.parametrize("frames", [
    [],
    [TOPIC_JOINTS],
    [TOPIC_JOINTS, b"{}"],
    [b"hhpe.joint", *encode(FIELDS, _joints())[1:]],          # wrong topic
    [TOPIC_JOINTS, b"\xff\xfe", bytes(JOINTS_NBYTES)],          # not UTF-8
    [TOPIC_JOINTS, b"{not json", bytes(JOINTS_NBYTES)],
    [TOPIC_JOINTS, b"[1, 2]", bytes(JOINTS_NBYTES)],            # not an object
    [TOPIC_JOINTS, b'{"v": NaN}', bytes(JOINTS_NBYTES)],
    [TOPIC_JOINTS, b"[" * 50_000 + b"]" * 50_000, bytes(JOINTS_NBYTES)],  # deep nesting
    [TOPIC_JOINTS, b'{"v": 1, "seq": 1' + b"0" * 5000 + b"}", bytes(JOINTS_NBYTES)],  # huge int
    [TOPIC_JOINTS, b" " * (MAX_HEADER_BYTES + 1), bytes(JOINTS_NBYTES)],
    [*encode(FIELDS, _joints())[:2], bytes(JOINTS_NBYTES - 4)],   # byte count mismatch
    [*encode(FIELDS, _joints())[:2], bytes(JOINTS_NBYTES + 4)],
    [*encode(FIELDS, _joints()), bytes(JOINTS_NBYTES), b""],      # too many frames
    _tamper("v", 2),
    _tamper("v", True),
    _tamper("v", KeyError),
    _tamper("dtype", ">f4"),
    _tamper("dtype", "<f8"),
    _tamper("shape", [2**40, 3]),        # a huge shape is refused before anything is allocated
    _tamper("shape", [21.0, 3.0]),
    _tamper("shape", [63]),
    _tamper("joint_names", list(JOINT_NAMES)[::-1]),
    _tamper("units", "m"),
    _tamper("raw_joints", "yes"),
    _tamper("capture_ns", "now"),
    _tamper("publish_ns", KeyError),
    "not frames",
    {0: TOPIC_JOINTS, 1: b"{}", 2: b""},
    [TOPIC_JOINTS, 12, bytes(JOINTS_NBYTES)],
    [TOPIC_JOINTS, None, None],
])
def test_decode_rejects_malformed_input(frames):
    with pytest.raises(WireFormatError):
        decode(frames)
    with pytest.raises(WireFormatError):
        decode_any(frames)


def test_wire_format_error_is_an_hhpe_error():
    assert issubclass(WireFormatError, HhpeError)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=400), max_size=6))
def test_decode_random_bytes_raises_only_wire_format_error(frames):
    for fn in (decode, decode_status, decode_any):
        try:
            fn(frames)
        except WireFormatError:
            pass


@pytest.mark.slow
@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted({*FIELDS, "v", "dtype", "shape", "joint_names", "units",
                                               "raw_joints", "error_mm"})),
                       st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5)
                       | st.lists(st.integers(), max_size=3), max_size=12))
def test_decode_random_headers_raises_only_wire_format_error(header):
    frames = encode(FIELDS, _joints())
    good = json.loads(frames[1])
    text = json.dumps({**good, **header}).encode()
    try:
        msg = decode([TOPIC_JOINTS, text, frames[2]])
    except WireFormatError:
        return
    assert msg.joints.shape == (21, 3)
