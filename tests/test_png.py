"""``replay:png``: folders of 16-bit depth PNGs written with OpenCV, and the real SR305 folder."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_realdata import SR305, needs_sr305

from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, SourceError
from hhpe.replay.png import to_mm
from hhpe.replay.sources import IndexedSource, open_source

CAMERA = "fx=476.007&fy=476.007&cx=313.683&cy=242.755"


def _write(folder: Path, names: list[str], shape=(6, 8), start: int = 0) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for k, name in enumerate(names):
        img = ((np.arange(np.prod(shape)).reshape(shape) * 997 + 131 * (k + start)) % 65536).astype(np.uint16)
        assert cv2.imwrite(str(folder / name), img)
        out.append(img)
    return out


def test_counts_become_millimetres_exactly(tmp_path):
    counts = np.array([[0, 1, 3, 4, 5, 12, 8000, 65535]], np.uint16)
    assert cv2.imwrite(str(tmp_path / "0.png"), counts)
    src = open_source(f"replay:png:{tmp_path}?unit_mm=0.125&{CAMERA}")
    assert isinstance(src, IndexedSource) and len(src) == 1
    f = src[0]
    # x/8 rounded to nearest (halves to even): 0 stays 0, 4/8 = 0.5 -> 0, 12/8 = 1.5 -> 2.
    np.testing.assert_array_equal(f.depth_mm, [[0, 0, 0, 0, 1, 2, 1000, 8192]])
    assert f.depth_mm.dtype == np.uint16 and f.joints_mm is None and f.label == str(tmp_path / "0.png")
    assert (f.intrinsics.width, f.intrinsics.height, f.intrinsics.fx, f.intrinsics.cy) == (8, 1, 476.007, 242.755)
    assert f.source == "replay:png" and src.hand == "unknown"
    # Beyond 65535 mm (a unit above 1 mm) clips to the farthest a uint16 frame can say.
    np.testing.assert_array_equal(to_mm(np.array([[0, 7, 6553, 6554, 65535]], np.uint16), 10.0),
                                  [[0, 70, 65530, 65535, 65535]])
    unit = open_source(f"replay:png:{tmp_path}?unit_mm=1&{CAMERA}")[0]
    np.testing.assert_array_equal(unit.depth_mm, counts)


def test_numeric_names_in_numeric_order_else_lexicographic(tmp_path):
    imgs = _write(tmp_path / "num", ["20.png", "0.png", "100.png", "3.png"])
    src = open_source(f"replay:png:{tmp_path / 'num'}?unit_mm=1&{CAMERA}&fps=10")
    assert [p.name for p in src.paths] == ["0.png", "3.png", "20.png", "100.png"]
    assert [src[i].capture_ns for i in range(4)] == [0, 100_000_000, 200_000_000, 300_000_000]
    np.testing.assert_array_equal(src[3].depth_mm, imgs[2])     # 100.png
    assert src.fps == 10.0 and [f.index for f in src] == [0, 1, 2, 3]
    _write(tmp_path / "mixed", ["b10.png", "a2.png", "10.png", "9.png"])
    (tmp_path / "mixed" / "notes.txt").write_text("not a frame")
    (tmp_path / "mixed" / "sub").mkdir()
    _write(tmp_path / "mixed" / "sub", ["0.png"])
    mixed = open_source(f"replay:png:{tmp_path / 'mixed'}?unit_mm=1&{CAMERA}")
    assert [p.name for p in mixed.paths] == ["10.png", "9.png", "a2.png", "b10.png"]


def test_the_sidecar_gives_the_camera_and_options_override_it(tmp_path):
    _write(tmp_path, ["0.png", "1.png"])
    (tmp_path / "camera.json").write_text(json.dumps(
        {"unit_mm": 0.125, "fx": 500, "fy": 501, "cx": 3.5, "cy": 2.5, "fps": 15, "hand": "right"}))
    src = open_source(f"replay:png:{tmp_path}")
    K = src.intrinsics
    assert (src.unit_mm, K.fx, K.fy, K.cx, K.cy, src.fps, src.hand) == (0.125, 500, 501, 3.5, 2.5, 15, "right")
    over = open_source(f"replay:png:{tmp_path}?fx=600&hand=left&unit_mm=1")
    assert (over.intrinsics.fx, over.intrinsics.fy, over.hand, over.unit_mm) == (600, 501, "left", 1.0)


@pytest.mark.parametrize(("query", "words"), [
    ("unit_mm=1&fy=1&cx=1&cy=1", ["fx missing", "camera.json"]),
    (f"unit_mm=0&{CAMERA}", ["unit_mm", "positive", "0.0"]),
    (f"unit_mm=-0.125&{CAMERA}", ["unit_mm", "positive"]),
    (f"unit_mm=1&{CAMERA}&fps=0", ["fps", "positive"]),
    ("unit_mm=1&fx=abc&fy=1&cx=1&cy=1", ["fx='abc'", "not a number"]),
    ("unit_mm=nan&fx=1&fy=1&cx=1&cy=1", ["unit_mm", "finite"]),
    (f"unit_mm=1&{CAMERA}&hand=both", ["hand", "right, left, unknown", "'both'"]),
])
def test_bad_options_are_source_errors_naming_the_value(tmp_path, query, words):
    _write(tmp_path, ["0.png"])
    with pytest.raises(SourceError) as e:
        open_source(f"replay:png:{tmp_path}?{query}")
    assert not isinstance(e.value, DatasetNotFoundError)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


@pytest.mark.parametrize(("sidecar", "words"), [
    ("{not json", ["camera.json", "not valid JSON"]),
    ("[1, 2]", ["camera.json", "JSON object"]),
    ('{"unit_mm": 1, "focal": 5}', ["camera.json", "unknown key", "focal"]),
    ('{"unit_mm": "0.125"}', ["camera.json", "unit_mm", "'0.125'"]),
    ('{"unit_mm": -1}', ["camera.json", "unit_mm", "positive"]),
    ('{"hand": "both"}', ["camera.json", "hand", "'both'"]),
])
def test_a_bad_sidecar_is_a_format_error_naming_it(tmp_path, sidecar, words):
    _write(tmp_path, ["0.png"])
    (tmp_path / "camera.json").write_text(sidecar)
    with pytest.raises(DatasetFormatError) as e:
        open_source(f"replay:png:{tmp_path}?unit_mm=1&{CAMERA}")
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_missing_or_empty_folder(tmp_path):
    (tmp_path / "a-file").write_text("")
    with pytest.raises(DatasetNotFoundError, match="it is a file"):
        open_source(f"replay:png:{tmp_path / 'a-file'}?unit_mm=1&{CAMERA}")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "camera.json").write_text("{}")
    with pytest.raises(DatasetNotFoundError, match=r"no depth PNGs \(\*\.png\)") as e:
        open_source(f"replay:png:{tmp_path / 'empty'}?unit_mm=1&{CAMERA}")
    assert e.value.path == tmp_path / "empty"
    with pytest.raises(SourceError, match="give the folder"):
        open_source(f"replay:png:?unit_mm=1&{CAMERA}")


@needs_sr305
def test_the_sr305_folder_as_a_source():
    folder = SR305 / "20210326-231615"
    src = open_source(f"replay:png:{folder}?unit_mm=0.125&{CAMERA}")
    assert len(src) == 11
    assert [p.name for p in src.paths][:3] == ["0.png", "20.png", "40.png"]
    for i in range(len(src)):
        f = src[i]
        raw = cv2.imread(f.label, cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(f.depth_mm, np.round(raw / 8).astype(np.uint16))
        assert f.intrinsics.shape == (480, 640)
