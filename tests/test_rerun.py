"""The Rerun sink: write an .rrd, read it back with rerun.chunk.RrdReader, assert what is in it."""

from __future__ import annotations

import socket
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import BONES, JOINT_NAMES
from hhpe.pipeline.rerun_sink import (
    DEFAULT_CONNECT_URL,
    RerunSink,
    RerunSinkError,
    RerunTarget,
    default_rerun_spec,
    has_display,
    open_rerun,
    parse_rerun_spec,
)

K = Intrinsics(fx=200.0, fy=201.0, cx=40.0, cy=30.0, width=80, height=60)
K2 = Intrinsics(fx=210.0, fy=211.0, cx=40.0, cy=30.0, width=80, height=60)
N = 6
NO_HAND = 2


def _joints(i: int) -> np.ndarray:
    j = np.random.default_rng(i).uniform(-50, 50, (21, 3)).astype(np.float32)
    j[:, 2] += 500.0
    return j


def _log(sink: RerunSink, i: int, *, intrinsics: Intrinsics = K) -> None:
    joints = None if i == NO_HAND else _joints(i)
    if joints is not None and i == 3:
        joints[5] = np.nan          # a joint without an estimate is not drawn
    sink.log_frame(frame_index=10 + i, capture_ns=1_000_000_000 + 33_333_333 * i,
                   depth_mm=np.full(intrinsics.shape, 400 + i, np.uint16), intrinsics=intrinsics,
                   joints_mm=joints, status="no_hand" if joints is None else "ok",
                   latency_ms={"segment": 0.5 + i, "total": 2.0 + i},
                   points_mm=np.full((7, 3), float(i), np.float32) if joints is not None else None,
                   pso_energy={"layer1": 0.25 * i}, error_mm=None if joints is None else 10.0 + i)


def _read(path: Path) -> dict[tuple[str, bool], list[pa.RecordBatch]]:
    import rerun.chunk as rc

    chunks = defaultdict(list)
    for chunk in rc.RrdReader(path).stream().to_chunks():
        chunks[(chunk.entity_path, chunk.is_static)].append(chunk.to_record_batch())
    return chunks


def _by_frame(batches: list[pa.RecordBatch], name: str) -> list:
    """Values of a column in ``frame`` order (chunks need not come in time order)."""
    pairs = zip(_column(batches, "frame"), _column(batches, name), strict=True)
    return [v for _, v in sorted(pairs, key=lambda p: p[0])]


def _column(batches: list[pa.RecordBatch], name: str) -> list:
    """Values of a column over all batches, None for rows of batches without it (e.g. a Clear)."""
    rows = []
    for b in batches:
        if name not in b.schema.names:
            rows.extend([None] * b.num_rows)
            continue
        col = b.column(name)
        rows.extend(col.cast(pa.int64()).to_pylist() if pa.types.is_timestamp(col.type) else col.to_pylist())
    return rows


@pytest.fixture(scope="module")
def rrd(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rerun") / "stream.rrd"
    sink = open_rerun(f"save:{path}", recording_id="test")
    assert isinstance(sink, RerunSink) and "rerun " in sink.describe()
    for i in range(N):
        _log(sink, i)
    sink.log_message("OAK lost; attempt 1 in 0.5 s", level="WARN")
    sink.close()
    sink.close()
    return path


def test_entities_and_statics(rrd):
    chunks = _read(rrd)
    entities = {e for e, _ in chunks}
    assert {"/world", "/world/camera", "/world/camera/depth", "/world/camera/joints", "/world/hand",
            "/world/hand/joints", "/world/hand/points", "/latency/segment", "/latency/total", "/pso/layer1",
            "/accuracy/error_mm", "/status"} <= entities
    world = chunks[("/world", True)]
    assert [v for v in _column(world, "ViewCoordinates:xyz") if v is not None] == [[[3, 2, 5]]]  # RDF
    contexts = [c for c in _column(world, "AnnotationContext:context") if c is not None]
    (((hand,),),) = contexts           # one row, one context, one class
    desc = hand["class_description"]
    assert hand["class_id"] == 0 and desc["info"]["label"] == "hand"
    assert [k["label"] for k in desc["keypoint_annotations"]] == list(JOINT_NAMES)
    assert [(c["keypoint0"], c["keypoint1"]) for c in desc["keypoint_connections"]] == list(BONES)
    assert _column(chunks[("/world/hand", True)], "Transform3D:scale") == [[pytest.approx([0.001] * 3)]]
    # The intrinsics did not change: one static Pinhole.
    (k,) = _column(chunks[("/world/camera", True)], "Pinhole:image_from_camera")
    assert k == [[200.0, 0.0, 0.0, 0.0, 201.0, 0.0, 40.0, 30.0, 1.0]]
    assert _column(chunks[("/world/camera", True)], "Pinhole:resolution") == [[[80.0, 60.0]]]
    assert ("/world/camera", False) not in chunks


def test_timelines_and_frame_count(rrd):
    chunks = _read(rrd)
    depth = chunks[("/world/camera/depth", False)]
    assert sorted(_column(depth, "frame")) == [10 + i for i in range(N)]
    assert _by_frame(depth, "capture_time") == [1_000_000_000 + 33_333_333 * i for i in range(N)]
    assert _column(depth, "DepthImage:meter") == [[1000.0]] * N
    assert len(_column(chunks[("/latency/total", False)], "Scalars:scalars")) == N


def test_joint_and_scalar_values(rrd):
    chunks = _read(rrd)
    joints = chunks[("/world/hand/joints", False)]
    frames = sorted(_column(joints, "frame"))
    positions = _by_frame(joints, "Points3D:positions")
    keypoints = _by_frame(joints, "Points3D:keypoint_ids")
    cleared = [f for f, p in zip(frames, positions, strict=True) if p is None]
    assert cleared == [10 + NO_HAND]                       # no hand: the skeleton is cleared
    for f, p, ids in zip(frames, positions, keypoints, strict=True):
        if p is None:
            continue
        i = f - 10
        want = _joints(i)
        valid = np.isfinite(want).all(axis=1) if i != 3 else np.arange(21) != 5
        assert ids == np.flatnonzero(valid).tolist()
        np.testing.assert_array_equal(np.array(p, dtype=np.float32), want[valid])
    joints_2d = chunks[("/world/camera/joints", False)]
    uv = dict(zip(_column(joints_2d, "frame"), _column(joints_2d, "Points2D:positions"), strict=True))
    assert uv[10 + NO_HAND] is None
    np.testing.assert_allclose(np.array(uv[10]), K.project(_joints(0))[:, :2], rtol=1e-5)
    assert _by_frame(chunks[("/latency/total", False)], "Scalars:scalars") == [[2.0 + i] for i in range(N)]
    assert _column(chunks[("/latency/total", True)], "SeriesLines:names") == [["total"]]
    assert _by_frame(chunks[("/pso/layer1", False)], "Scalars:scalars") == [[0.25 * i] for i in range(N)]
    assert _by_frame(chunks[("/accuracy/error_mm", False)], "Scalars:scalars") == [
        [10.0 + i] for i in range(N) if i != NO_HAND]
    texts = _by_frame(chunks[("/status", False)], "TextLog:text")
    assert texts == [["status: ok"], ["status: no_hand"], ["status: ok"], ["OAK lost; attempt 1 in 0.5 s"]]


def test_changed_intrinsics_replace_the_pinhole(tmp_path):
    path = tmp_path / "k.rrd"
    sink = open_rerun(f"save:{path}")
    _log(sink, 0)
    _log(sink, 1, intrinsics=K2)
    sink.close()
    ks = _column(_read(path)[("/world/camera", True)], "Pinhole:image_from_camera")
    assert sorted(k[0][0] for k in ks) == [200.0, 210.0]


def test_depth_every(tmp_path):
    path = tmp_path / "every.rrd"
    sink = open_rerun(f"save:{path}", depth_every=3)
    for i in range(N):
        _log(sink, i)
    sink.close()
    assert sorted(_column(_read(path)[("/world/camera/depth", False)], "frame")) == [10, 13]


@pytest.mark.parametrize(("spec", "target"), [
    ("off", RerunTarget("off")),
    ("spawn", RerunTarget("spawn", port=9876)),
    ("spawn:9100", RerunTarget("spawn", port=9100)),
    ("save:out/x.rrd", RerunTarget("save", path=Path("out/x.rrd"))),
    ("serve", RerunTarget("serve", port=9876)),
    ("serve:9000", RerunTarget("serve", port=9000)),
    ("connect", RerunTarget("connect", url=DEFAULT_CONNECT_URL)),
    ("connect:rerun+http://10.0.0.2:9876/proxy", RerunTarget("connect", url="rerun+http://10.0.0.2:9876/proxy")),
])
def test_parse_spec(spec, target):
    assert parse_rerun_spec(spec) == target


@pytest.mark.parametrize("spec", ["", "on", "save", "save:", "serve:0", "serve:http", "connect:ftp://x",
                                  "spawn:now", "off:1", "spawn:"])
def test_parse_spec_rejects(spec):
    with pytest.raises(RerunSinkError):
        parse_rerun_spec(spec)


def test_default_policy():
    assert has_display({"DISPLAY": ":0"}) and has_display({"WAYLAND_DISPLAY": "wayland-0"})
    assert not has_display({"DISPLAY": ""})
    assert default_rerun_spec({"DISPLAY": ":0"}) == "spawn"
    spec = default_rerun_spec({}, directory="/tmp/runs")
    assert spec.startswith("save:/tmp/runs/hhpe-") and spec.endswith(".rrd")
    assert parse_rerun_spec(spec).kind == "save"


def test_off_and_missing_directory(tmp_path):
    assert open_rerun("off") is None
    with pytest.raises(RerunSinkError, match="does not exist"):
        open_rerun(f"save:{tmp_path / 'no' / 'x.rrd'}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_connect_goes_on_without_rerun():
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    with pytest.warns(RuntimeWarning, match="nothing listens"):
        assert open_rerun(f"connect:{url}") is None


def test_spawn_without_display_fails_at_once_in_one_line(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RerunSinkError, match="no display") as e:
        open_rerun(f"spawn:{_free_port()}")
    assert "\n" not in str(e.value)


def _listening_addresses(port: int) -> set[str]:
    """Local addresses listening on ``port`` (Linux /proc/net/tcp*)."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                out.add(addr)
    return out


def test_serve_binds_loopback_and_a_viewer_client_can_connect():
    port = _free_port()
    server = open_rerun(f"serve:{port}", recording_id="served")
    try:
        assert "127.0.0.1" in server.describe()
        _log(server, 0)
        if Path("/proc/net/tcp").exists():
            assert _listening_addresses(port) == {"0100007F"}     # 127.0.0.1 only, never 0.0.0.0
        with pytest.raises(RerunSinkError, match="taken"):
            open_rerun(f"serve:{port}")
        # A second stream connects to it as a viewer would (the connect: path, reachable this time).
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            client = open_rerun(f"connect:rerun+http://127.0.0.1:{port}/proxy")
        assert client is not None
        _log(client, 1)
        client.close()
    finally:
        server.close()
