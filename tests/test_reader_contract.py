"""The contract of every replay reader (replay:nyu, replay:icvl, replay:msra, replay:png and hhpe
recordings, replay:DIR), one parametrised test per clause:

- a dataset that is not there is ``DatasetNotFoundError`` naming the path;
- an unknown option is a ``SourceError`` naming it; a URI without the path it needs says what to give;
- a frame file that is missing or damaged (not a PNG, truncated, corrupt, other pixels, another
  size) is a typed error naming that file, raised when that frame is read; the other frames still
  read; the first frame is read at open, so a damaged first frame fails there;
- every error is one line; a frame index out of range is ``IndexError``.

What is particular to one format (NYU's .mat, ICVL's label lines, MSRA's headers, meta.json, the
PNG folder's sidecar) stays in that reader's own test file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from dataset_fixtures import TINY_DATASETS, corrupt_file, nyu_png, truncate_file, write_png

from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, HhpeError, SourceError
from hhpe.replay.sources import open_source

N = 3   # frames of each tiny dataset


@dataclass(frozen=True)
class Reader:
    """What differs between readers: how a frame file is damaged and what the error then says."""

    no_path: tuple[str, str] | None      # (URI without a path, what its error says); None: it has a default
    env: str | None = None               # the environment variable that gives the path
    # damage → (writes the damaged file, words the error has); a damage a format cannot have is absent
    damages: dict[str, tuple[Callable[[Path], None], tuple[str, ...]]] | None = None
    # a PNG folder has no list of its frames, and its first frame gives the size: deleting the first
    # frame, or giving it another size, leaves a folder that is as valid as before
    folder_of_frames: bool = False


def _not_png(path: Path) -> None:
    path.write_bytes(b"GIF89a" + bytes(100))


def _gray16(shape: tuple[int, int]) -> Callable[[Path], None]:
    return lambda path: write_png(path, np.full(shape, 2000, np.uint16))


def _gray8(shape: tuple[int, int]) -> Callable[[Path], None]:
    return lambda path: write_png(path, np.full(shape, 200, np.uint8))


def _colour16(shape: tuple[int, int]) -> Callable[[Path], None]:
    return lambda path: write_png(path, np.full((*shape, 3), 2000, np.uint16))


def _no_image(path: Path) -> None:   # a PNG's signature and its end, and nothing between
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40 + b"\x00\x00\x00\x00IEND\xaeB`\x82")


_PNG_DAMAGES = {"not a PNG": (_not_png, ("not a PNG",)), "truncated": (truncate_file, ("truncated",)),
                "corrupt": (corrupt_file, ("corrupt",)), "no image": (_no_image, ("corrupt",))}


def _sixteen_bit_png_reader(shape: tuple[int, int], size_words: tuple[str, ...]) -> dict:
    """The damages of a reader of 16-bit single-channel PNGs of ``shape`` that reads them with
    hhpe.replay.native.read_png (ICVL, hhpe recordings)."""
    h, w = shape
    return {**_PNG_DAMAGES,
            "8-bit": (_gray8(shape), ("uint8 with 1 channel(s)", f"expected uint16 with 1 channel(s), {w}x{h}")),
            "colour": (_colour16(shape), ("3 channel(s)",)),
            "other size": (_gray16((2 * h, 2 * w)), size_words)}


READERS = {
    "nyu": Reader(no_path=None, damages={
        **_PNG_DAMAGES,
        # NYU's PNGs are 8-bit colour, the depth in G and B: a 16-bit grey one is not NYU's
        "16-bit grey": (_gray16((480, 640)), ("uint16 with 1 channel(s)", "expected uint8 with 3 channel(s), 640x480")),
        "other size": (lambda p: nyu_png(p, np.full((240, 320), 900, np.uint16)), ("320x240",)),
    }),
    "icvl": Reader(no_path=("replay:icvl", "HHPE_ICVL_ROOT"), env="HHPE_ICVL_ROOT",
                   damages=_sixteen_bit_png_reader((240, 320), ("640x480",))),
    "recording": Reader(no_path=("replay:", "give the recording directory"),
                        damages=_sixteen_bit_png_reader((120, 160), ("320x240",))),
    "png": Reader(no_path=("replay:png:?unit_mm=1&fx=1&fy=1&cx=1&cy=1", "give the folder"), folder_of_frames=True,
                  damages={**_PNG_DAMAGES,
                           "8-bit": (_gray8((6, 8)), ("8-bit",)),
                           "colour": (_colour16((6, 8)), ("3-channel (colour)",)),
                           "other size": (_gray16((6, 9)), ("is 9x6, but the folder's first frame 0.png is 8x6",))}),
    # MSRA's frames are .bin files: a header and float32 depths
    "msra": Reader(no_path=("replay:msra", "HHPE_MSRA_ROOT"), env="HHPE_MSRA_ROOT", damages={
        "truncated": (lambda p: p.write_bytes(p.read_bytes()[:-4]), ("truncated",)),
        "header only": (lambda p: p.write_bytes(p.read_bytes()[:10]), ("shorter than the 24-byte header",)),
    }),
}
assert set(READERS) == set(TINY_DATASETS)
DAMAGES = [(r, d) for r in sorted(READERS) for d in READERS[r].damages]
AT_OPEN = [(r, d) for r, d in [*DAMAGES, *((r, "deleted") for r in sorted(READERS))]
           if not (READERS[r].folder_of_frames and d in ("deleted", "other size"))]


@pytest.fixture
def dataset(request, tmp_path):
    """(reader name, URI, frame files, the undamaged frames' depth) of a tiny dataset."""
    name = request.param
    uri, files = TINY_DATASETS[name](tmp_path / name, N)
    with open_source(uri) as src:
        depth = [src.read(i).depth_mm for i in range(N)]
    return name, uri, files, depth


def _one_line(e: BaseException) -> str:
    text = str(e)
    assert text and "\n" not in text, text
    return text


def _with_option(uri: str, option: str) -> str:
    return uri + ("&" if "?" in uri else "?") + option


@pytest.mark.parametrize("dataset", sorted(READERS), indirect=True)
def test_a_dataset_that_is_not_there_is_not_found_naming_it(dataset, tmp_path):
    name, uri, _, _ = dataset
    root = tmp_path / name
    missing = tmp_path / "nope"
    with pytest.raises(DatasetNotFoundError) as e:
        open_source(uri.replace(str(root), str(missing)))
    assert str(missing) in _one_line(e.value) and "not found" in str(e.value)
    assert e.value.path == missing or missing in e.value.path.parents


@pytest.mark.parametrize("dataset", sorted(READERS), indirect=True)
def test_an_unknown_option_is_a_source_error_naming_it(dataset):
    _, uri, _, _ = dataset
    with pytest.raises(SourceError) as e:
        open_source(_with_option(uri, "bogus=1"))
    assert not isinstance(e.value, DatasetNotFoundError)
    assert "unknown option" in _one_line(e.value) and "bogus" in str(e.value)


@pytest.mark.parametrize("name", sorted(n for n, r in READERS.items() if r.no_path))
def test_a_uri_without_its_path_says_what_to_give(name, monkeypatch):
    reader = READERS[name]
    if reader.env:
        monkeypatch.delenv(reader.env, raising=False)
    uri, words = reader.no_path
    with pytest.raises(SourceError) as e:
        open_source(uri)
    assert words in _one_line(e.value)


@pytest.mark.parametrize("dataset, damage", DAMAGES, indirect=["dataset"])
def test_a_damaged_frame_fails_when_read_naming_its_file_and_the_others_still_read(dataset, damage):
    name, uri, files, depth = dataset
    make, words = READERS[name].damages[damage]
    with open_source(uri) as src:
        make(files[1])
        with pytest.raises(DatasetFormatError) as e:
            src.read(1)
        assert e.value.path == files[1] and str(files[1]) in _one_line(e.value)
        for w in words:
            assert w in str(e.value), (w, str(e.value))
        for i in (0, 2):
            np.testing.assert_array_equal(src.read(i).depth_mm, depth[i])


@pytest.mark.parametrize("dataset", sorted(READERS), indirect=True)
def test_a_frame_file_deleted_after_open_is_not_found_when_read(dataset):
    _, uri, files, depth = dataset
    with open_source(uri) as src:
        files[2].unlink()
        with pytest.raises(DatasetNotFoundError) as e:
            src.read(2)
        assert e.value.path == files[2] and "not found" in _one_line(e.value)
        np.testing.assert_array_equal(src.read(1).depth_mm, depth[1])


@pytest.mark.parametrize("dataset, damage", AT_OPEN, indirect=["dataset"])
def test_a_damaged_or_missing_first_frame_fails_at_open_naming_it(dataset, damage):
    name, uri, files, _ = dataset
    if damage == "deleted":
        files[0].unlink()
        kinds: tuple[type[HhpeError], ...] = (DatasetNotFoundError, DatasetFormatError)   # or a listing's error
        words: tuple[str, ...] = ()
    else:
        make, words = READERS[name].damages[damage]
        make(files[0])
        kinds = (DatasetFormatError,)
    with pytest.raises(kinds) as e:
        open_source(uri)
    assert files[0].name in _one_line(e.value), str(e.value)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


@pytest.mark.parametrize("dataset", sorted(READERS), indirect=True)
def test_frames_out_of_range_are_index_errors(dataset):
    _, uri, _, _ = dataset
    with open_source(uri) as src:
        assert len(src) == N and src[-1].index == N - 1
        for bad in (N, -N - 1):
            with pytest.raises(IndexError):
                src.read(bad)
