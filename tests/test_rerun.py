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
from hhpe.models.hand import BONES, FINGER_NAMES, JOINT_FINGER, JOINT_NAMES, N_FINGERS
from hhpe.pipeline.overlay import FINGER_BGR
from hhpe.pipeline.rerun_sink import (
    DEFAULT_CONNECT_URL,
    PSO_SERIES,
    STAGE_SERIES,
    RerunSink,
    RerunSinkError,
    RerunTarget,
    default_rerun_spec,
    has_display,
    open_rerun,
    parse_rerun_spec,
    rgba32,
)

K = Intrinsics(fx=200.0, fy=201.0, cx=40.0, cy=30.0, width=80, height=60)
K2 = Intrinsics(fx=210.0, fy=211.0, cx=40.0, cy=30.0, width=80, height=60)
N = 6
NO_HAND = 2
NO_LABELS = 4
NAN_JOINT = 5          # in frame 3: the pinky's root, so the pinky loses its first two bones
BUDGET_MS = 33.3
CUBE_MM = 250.0


def _joints(i: int) -> np.ndarray:
    j = np.random.default_rng(i).uniform(-50, 50, (21, 3)).astype(np.float32)
    j[:, 2] += 500.0
    return j


def _truth(i: int) -> np.ndarray:
    return _joints(i) + np.float32(7.0)


def _latency(i: int) -> dict[str, float]:
    """The stages a Hybr_Hier_SA frame reports (sub-stages and sums included)."""
    return {"wait": 0.25 + i, "segment": 0.5 + i, "crops": 0.1, "layer0.crops": 0.2, "layer0.onnx": 1.0,
            "layer1.crops": 0.05, "layer1.onnx": 0.5, "pso.observe": 0.1, "pso.layer0": 0.3, "pso": 0.4,
            "estimate": 3.0 + i, "total": 5.0 + 3 * i}


def _log(sink: RerunSink, i: int, *, intrinsics: Intrinsics = K) -> None:
    joints = None if i == NO_HAND else _joints(i)
    if joints is not None and i == 3:
        joints[NAN_JOINT] = np.nan          # a joint without an estimate is not drawn, nor its bones
    sink.log_frame(frame_index=10 + i, capture_ns=1_000_000_000 + 33_333_333 * i,
                   depth_mm=np.full(intrinsics.shape, 400 + i, np.uint16), intrinsics=intrinsics,
                   joints_mm=joints, status="no_hand" if joints is None else "ok",
                   latency_ms=_latency(i), budget_ms=BUDGET_MS,
                   points_mm=np.full((7, 3), float(i), np.float32) if joints is not None else None,
                   centre_mm=None if joints is None else np.array([1.0, 2.0, 500.0 + i]), cube_mm=CUBE_MM,
                   truth_mm=None if i == NO_LABELS else _truth(i),
                   pso_energy={"layer0": 0.25 * i, "layer2": 0.5} if joints is not None else None,
                   error_mm=None if joints is None else 10.0 + i)


def _read(path: Path, *, blueprint: bool = False) -> dict[tuple[str, bool], list[pa.RecordBatch]]:
    import rerun.chunk as rc

    reader = rc.RrdReader(path)
    store = reader.blueprints()[0] if blueprint else None
    chunks = defaultdict(list)
    for chunk in reader.stream(store=store).to_chunks():
        chunks[(chunk.entity_path, chunk.is_static)].append(chunk.to_record_batch())
    return chunks


def _by_frame(batches: list[pa.RecordBatch], name: str) -> list:
    """Values of a column in ``frame`` order (chunks need not come in time order)."""
    pairs = zip(_column(batches, "frame"), _column(batches, name), strict=True)
    return [v for _, v in sorted(pairs, key=lambda p: p[0])]


def _at_frames(batches: list[pa.RecordBatch], name: str) -> dict[int, object]:
    return dict(zip(_column(batches, "frame"), _column(batches, name), strict=True))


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


def _static(chunks, entity: str, name: str):
    (value,) = [v for v in _column(chunks[(entity, True)], name) if v is not None]
    return value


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
    assert {"/world", "/world/camera", "/world/camera/depth", "/world/camera/bones", "/world/camera/joints",
            "/world/camera/truth", "/world/hand", "/world/hand/bones", "/world/hand/joints", "/world/hand/truth",
            "/world/hand/points", "/world/hand/cube", "/latency/total", "/latency/budget", "/latency/stages",
            "/pso/energy", "/accuracy/error_mm", "/status"} <= entities
    world = chunks[("/world", True)]
    assert [v for v in _column(world, "ViewCoordinates:xyz") if v is not None] == [[[3, 2, 5]]]  # RDF
    contexts = [c for c in _column(world, "AnnotationContext:context") if c is not None]
    (((hand,),),) = contexts           # one row, one context, one class
    desc = hand["class_description"]
    assert hand["class_id"] == 0 and desc["info"]["label"] == "hand"
    assert [k["label"] for k in desc["keypoint_annotations"]] == list(JOINT_NAMES)
    assert not desc["keypoint_connections"]     # the bones are drawn as bones, not again as thin connections
    assert _column(chunks[("/world/hand", True)], "Transform3D:scale") == [[pytest.approx([0.001] * 3)]]
    # The intrinsics did not change: one static Pinhole.
    (k,) = _column(chunks[("/world/camera", True)], "Pinhole:image_from_camera")
    assert k == [[200.0, 0.0, 0.0, 0.0, 201.0, 0.0, 40.0, 30.0, 1.0]]
    assert _column(chunks[("/world/camera", True)], "Pinhole:resolution") == [[[80.0, 60.0]]]
    assert ("/world/camera", False) not in chunks
    assert _static(chunks, "/world/camera/depth", "DepthImage:meter") == [1000.0]


def test_timelines_and_frame_count(rrd):
    chunks = _read(rrd)
    depth = chunks[("/world/camera/depth", False)]
    assert sorted(_column(depth, "frame")) == [10 + i for i in range(N)]
    assert _by_frame(depth, "capture_time") == [1_000_000_000 + 33_333_333 * i for i in range(N)]
    assert len(_column(chunks[("/latency/total", False)], "Scalars:scalars")) == N


def test_no_labels_drawn_and_no_strings_per_frame(rrd):
    """Joint names pile up over a hand: none is drawn, and no frame carries a string (only the
    status log, which is text)."""
    chunks = _read(rrd)
    for entity in ("/world/hand/joints", "/world/camera/joints"):
        kind = "Points3D" if "hand" in entity else "Points2D"
        assert _static(chunks, entity, f"{kind}:show_labels") == [False]
        assert _static(chunks, entity, f"{kind}:class_ids") == [0]
    for (entity, static), batches in chunks.items():
        if static or entity == "/status":
            continue
        for b in batches:
            for field in b.schema:
                assert "labels" not in field.name, (entity, field.name)
                assert "string" not in str(field.type) and "utf8" not in str(field.type), (entity, field.name)


def _segments(value) -> np.ndarray:
    return np.array(value, dtype=np.float64).reshape(-1, 2, np.array(value[0]).shape[-1])


def test_bones_one_colour_per_finger_each_finger_a_chain_from_the_wrist(rrd):
    """Read back as a person sees them: the bones of one colour form one finger, a chain of four
    bones from the wrist to the tip through that finger's joints; five colours, those of the
    overlay pictures."""
    chunks = _read(rrd)
    bones = chunks[("/world/hand/bones", False)]
    strips, colours = _at_frames(bones, "LineStrips3D:strips"), _at_frames(bones, "LineStrips3D:colors")
    assert strips[10 + NO_HAND] is None                       # no hand: cleared
    want_rgba = {f: int(rgba32(np.array(FINGER_BGR[f][::-1]))) for f in range(1, N_FINGERS + 1)}
    assert len(set(want_rgba.values())) == N_FINGERS
    for i in range(N):
        if i == NO_HAND:
            continue
        joints = _joints(i)
        segments, rgba = _segments(strips[10 + i]), colours[10 + i]
        assert len(segments) == len(rgba) == (len(BONES) - 2 if i == 3 else len(BONES))
        for f in range(1, N_FINGERS + 1):
            chain = segments[np.array(rgba) == want_rgba[f]]
            finger = [0] + [j for j in range(21) if JOINT_FINGER[j] == f]      # wrist, root .. tip
            if i == 3 and f == JOINT_FINGER[NAN_JOINT]:
                assert len(chain) == 2, FINGER_NAMES[f - 1]                # only the bones off the NaN joint
                finger = finger[2:]
            else:
                np.testing.assert_allclose(chain[0, 0], joints[0], atol=1e-4)     # from the wrist
            assert len(chain) == len(finger) - 1
            np.testing.assert_allclose(chain[:, 0], joints[finger[:-1]], atol=1e-4)
            np.testing.assert_allclose(chain[:, 1], joints[finger[1:]], atol=1e-4)
    radii = _static(chunks, "/world/hand/bones", "LineStrips3D:radii")
    assert radii[0] < 0 and -radii[0] >= 2.0       # UI points (negative), thick whatever the zoom


def test_2d_skeleton_is_the_pinhole_projection_of_the_3d_one(rrd):
    chunks = _read(rrd)
    b3 = _at_frames(chunks[("/world/hand/bones", False)], "LineStrips3D:strips")
    b2 = _at_frames(chunks[("/world/camera/bones", False)], "LineStrips2D:strips")
    j2 = _at_frames(chunks[("/world/camera/joints", False)], "Points2D:positions")
    ids = _at_frames(chunks[("/world/camera/joints", False)], "Points2D:keypoint_ids")
    assert b2[10 + NO_HAND] is None and j2[10 + NO_HAND] is None
    for i in (0, 3, 5):
        seg3, seg2 = _segments(b3[10 + i]), _segments(b2[10 + i])
        x, y, z = seg3[..., 0], seg3[..., 1], seg3[..., 2]
        np.testing.assert_allclose(seg2[..., 0], K.fx * x / z + K.cx, rtol=1e-5)
        np.testing.assert_allclose(seg2[..., 1], K.fy * y / z + K.cy, rtol=1e-5)
        joints = _joints(i)
        valid = np.arange(21) != NAN_JOINT if i == 3 else np.ones(21, bool)
        assert ids[10 + i] == np.flatnonzero(valid).tolist()
        np.testing.assert_allclose(np.array(j2[10 + i]), K.project(joints[valid])[:, :2], rtol=1e-5)


def test_truth_beside_the_estimate_when_the_frame_has_labels(rrd):
    chunks = _read(rrd)
    truth = _at_frames(chunks[("/world/hand/truth", False)], "LineStrips3D:strips")
    assert truth[10 + NO_LABELS] is None
    for i in (0, NO_HAND, 5):                    # a frame without a hand still shows its labels
        t = _truth(i)
        np.testing.assert_allclose(_segments(truth[10 + i]), t[np.array(BONES)], atol=1e-4)
    assert _at_frames(chunks[("/world/camera/truth", False)], "LineStrips2D:strips")[10 + NO_LABELS] is None
    colour = _static(chunks, "/world/hand/truth", "LineStrips3D:colors")
    assert colour == [int(rgba32(np.array([255, 255, 255])))]


def test_the_hand_cube_and_the_depth_range_follow_the_hand(rrd):
    chunks = _read(rrd)
    cube = chunks[("/world/hand/cube", False)]
    centres, halves = _at_frames(cube, "Boxes3D:centers"), _at_frames(cube, "Boxes3D:half_sizes")
    assert centres[10 + NO_HAND] is None
    assert centres[10 + 1] == [pytest.approx([1.0, 2.0, 501.0])]
    assert halves[10 + 1] == [pytest.approx([CUBE_MM / 2] * 3)]
    ranges = _at_frames(chunks[("/world/camera/depth", False)], "DepthImage:depth_range")
    assert ranges[10 + 1] == [pytest.approx([351.0, 651.0])]        # the hand's depth ± 150 mm
    assert ranges[10 + NO_HAND] is None


def test_latency_total_against_budget_and_stages_that_add_up(rrd):
    chunks = _read(rrd)
    assert _by_frame(chunks[("/latency/total", False)], "Scalars:scalars") == [[5.0 + 3 * i] for i in range(N)]
    assert _by_frame(chunks[("/latency/budget", False)], "Scalars:scalars") == [[BUDGET_MS]] * N
    assert _static(chunks, "/latency/total", "SeriesLines:names") == ["total"]
    assert _static(chunks, "/latency/budget", "SeriesLines:names") == ["budget"]
    assert _static(chunks, "/latency/stages", "SeriesLines:names") == list(STAGE_SERIES)
    colours = _static(chunks, "/latency/stages", "SeriesLines:colors")
    assert len(set(colours)) == len(STAGE_SERIES)                   # no two series alike
    stages = _by_frame(chunks[("/latency/stages", False)], "Scalars:scalars")
    for i, row in enumerate(stages):
        got = dict(zip(STAGE_SERIES, row, strict=True))
        lat = _latency(i)
        assert got["wait"] == pytest.approx(lat["wait"]) and got["segment"] == pytest.approx(lat["segment"])
        assert got["crops"] == pytest.approx(0.1 + 0.2 + 0.05)       # the first crop and each layer's
        assert got["networks"] == pytest.approx(1.0 + 0.5)
        assert got["pso"] == pytest.approx(0.4)                      # pso.* are inside pso
        assert got["mirror"] == got["smooth"] == 0.0                 # stages this frame did not run
        assert sum(row) == pytest.approx(lat["total"])               # a partition of the total


def test_pso_error_and_status(rrd):
    chunks = _read(rrd)
    assert _static(chunks, "/pso/energy", "SeriesLines:names") == list(PSO_SERIES)
    energy = _by_frame(chunks[("/pso/energy", False)], "Scalars:scalars")
    assert len(energy) == N - 1                      # none without a hand
    assert energy[0][0] == 0.0 and energy[0][2] == 0.5
    assert np.isnan(energy[0][1]) and np.isnan(energy[0][3])       # a layer without an energy: a gap
    assert _by_frame(chunks[("/accuracy/error_mm", False)], "Scalars:scalars") == [
        [10.0 + i] for i in range(N) if i != NO_HAND]
    texts = _by_frame(chunks[("/status", False)], "TextLog:text")
    assert texts == [["status: ok"], ["status: no_hand"], ["status: ok"], ["OAK lost; attempt 1 in 0.5 s"]]


def test_blueprint_shows_the_recorded_entities(rrd):
    """The .rrd carries its blueprint: each view looks at entities the recording has; the 3D view
    holds the hand's cube, not the camera's image plane, and the whole depth cloud starts hidden."""
    recorded = {e for e, _ in _read(rrd)}
    views: dict[str, dict[str, object]] = defaultdict(dict)
    hidden = set()
    for (entity, _), batches in _read(rrd, blueprint=True).items():
        for name in ("ViewBlueprint:class_identifier", "ViewBlueprint:display_name", "ViewBlueprint:space_origin",
                     "ViewContents:query"):
            values = [v for v in _column(batches, name) if v is not None]
            if values:
                views[entity.split("/")[2]][name.split(":")[1]] = values[0]
        if [v for v in _column(batches, "EntityBehavior:visible") if v is not None] == [[False]]:
            hidden.add((entity.split("/")[2], entity.split("/ViewContents/overrides")[1].removesuffix("/visualizers")))
    by_name = {v["display_name"][0]: v for v in views.values()}
    assert {n: v["class_identifier"][0] for n, v in by_name.items()} == {
        "hand (3D)": "3D", "depth": "2D", "latency: total vs budget (ms)": "TimeSeries",
        "latency per stage (ms)": "TimeSeries", "error (mm)": "TimeSeries", "PSO energy": "TimeSeries",
        "status": "TextLog"}
    for v in by_name.values():
        origin = "/" + v["space_origin"][0]
        assert any(e == origin or e.startswith(origin + "/") for e in recorded), origin
        for rule in v["query"]:
            if rule.startswith("+ /") and not rule.endswith("**"):
                assert rule[2:] in recorded, rule
    hand = by_name["hand (3D)"]
    assert "- /world/camera/**" in hand["query"]
    (view_id,) = [k for k, v in views.items() if v is hand]
    assert hidden == {(view_id, "/world/camera/depth")}
    assert by_name["latency: total vs budget (ms)"]["query"] == ["+ /latency/total", "+ /latency/budget"]
    assert by_name["status"]["space_origin"] == ["status"]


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
