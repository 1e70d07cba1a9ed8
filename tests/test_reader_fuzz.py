"""Fuzzing every dataset reader with malformed files (hypothesis): truncated, bytes overwritten,
random bytes, wrong magic, huge claimed sizes, empty or missing files. Only the documented typed
errors (hhpe.replay.errors) may come out, never anything else.

A valid tiny dataset is written once per reader (in each dataset's exact format, by the writers
in dataset_fixtures); each example copies it, damages one of its files and plays it to the end.
Every error must be about a file of the dataset and name it.
"""

from __future__ import annotations

import json
import shutil
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from dataset_fixtures import TINY_DATASETS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, SourceError
from hhpe.replay.sources import open_source

DOCUMENTED = (DatasetFormatError, DatasetNotFoundError, SourceError)
EXAMPLES = 60


@pytest.fixture(scope="module")
def golden(tmp_path_factory) -> dict[str, tuple[Path, str, list[str]]]:
    out = {}
    for name, make in TINY_DATASETS.items():
        root = tmp_path_factory.mktemp(name)
        uri, _ = make(root, 2)
        files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
        _play(open_source(uri))   # the undamaged dataset plays
        out[name] = (root, uri, files)
    return out


def _play(src) -> int:
    n = 0
    with src:
        for i in range(len(src)):
            f = src[i]
            assert f.depth_mm.dtype == np.uint16 and f.depth_mm.ndim == 2
            n += 1
    return n


# A damage to one file: what it does, and where (fractions of the file, so any file size works).
DAMAGE = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 0.999)),
    st.tuples(st.just("overwrite"), st.floats(0.0, 1.0), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("random"), st.binary(max_size=2048)),
    st.tuples(st.just("magic"), st.binary(min_size=8, max_size=8)),
    st.tuples(st.just("huge"), st.sampled_from([0, 4, 8, 12, 16, 20, 24, 33]),
              st.sampled_from([0xFFFFFFFF, 0x7FFFFFFF, 0x10000, 0])),
    st.tuples(st.just("append"), st.binary(min_size=1, max_size=512)),
    st.tuples(st.just("empty")),
    st.tuples(st.just("delete")),
)


def _damage(path: Path, damage: tuple) -> None:
    kind = damage[0]
    data = path.read_bytes()
    if kind == "truncate":
        data = data[: int(len(data) * damage[1])]
    elif kind == "overwrite":
        at = int(len(data) * damage[1])
        data = data[:at] + damage[2] + data[at + len(damage[2]):]
    elif kind == "random":
        data = damage[1]
    elif kind == "magic":
        data = damage[1] + data[8:]
    elif kind == "huge":
        at = damage[1]
        data = data[:at].ljust(at, b"\0") + struct.pack("<I", damage[2]) + data[at + 4:]
        # PNG and big-endian headers read the same field the other way round as well
        if data[1:4] == b"PNG":
            data = data[:at] + struct.pack(">I", damage[2]) + data[at + 4:]
    elif kind == "append":
        data = data + damage[1]
    elif kind == "empty":
        data = b""
    elif kind == "delete":
        path.unlink()
        return
    path.write_bytes(data)


@pytest.mark.slow
@pytest.mark.parametrize("reader", sorted(TINY_DATASETS))
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_files_raise_only_documented_errors(golden, reader, data):
    root, uri, files = golden[reader]
    target = data.draw(st.sampled_from(files), label="file")
    damage = data.draw(DAMAGE, label="damage")
    with tempfile.TemporaryDirectory(prefix=f"hhpe-fuzz-{reader}-") as tmp:
        copy = Path(tmp) / "d"
        shutil.copytree(root, copy)
        _damage(copy / target, damage)
        try:
            _play(open_source(uri.replace(str(root), str(copy))))
        except DOCUMENTED as e:
            # The damage is to a file, so the error is about a file of the dataset and names it.
            assert isinstance(e, DatasetFormatError | DatasetNotFoundError), f"{type(e).__name__} names no file: {e}"
            assert e.path == copy or copy in e.path.parents, f"the error names {e.path}, not a file of {copy}: {e}"
            assert str(e.path) in str(e), e


# -- depthai .mcap: damaged files played in a child process, so a crash inside depthai shows ------

_MCAP_CHILD = """
import json, sys
from hhpe.device.mcap import open_mcap
from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, SourceError
for path in sys.argv[1:]:
    try:
        with open_mcap(path) as src:
            for f in src:
                assert f.depth_mm.dtype.name == "uint16" and f.depth_mm.ndim == 2
        out = "ok"
    except (DatasetFormatError, DatasetNotFoundError, SourceError) as e:
        out = "documented" if path in str(e) else "unnamed: " + str(e)
    except BaseException as e:
        out = f"{type(e).__name__}: {e}"
    print("RESULT", json.dumps([path, out]), flush=True)   # depthai logs on stdout too
"""


def _mcap_damages(data: bytes, sidecar: bytes, rng: np.random.Generator) -> list[tuple[bytes, bytes | None]]:
    n = len(data)
    out: list[tuple[bytes, bytes | None]] = [
        (b"", sidecar), (data[:8], sidecar), (data[: n // 3], sidecar), (data[:-9], sidecar),
        (data[:-8] + bytes(8), sidecar), (b"\x89MCAP0\r\n" + rng.bytes(3000) + b"\x89MCAP0\r\n", sidecar),
        (data, b"{"), (data, b"[]"), (data, b'{"format": "hhpe-mcap-sidecar", "version": 1, "fps": 1e999}'),
        (data + rng.bytes(200), sidecar),
    ]
    for _ in range(8):   # random bytes written over the records (headers, lengths, chunk data)
        b = bytearray(data)
        at = int(rng.integers(8, n - 64))
        b[at: at + 16] = rng.bytes(16)
        out.append((bytes(b), sidecar))
    for _ in range(4):   # a huge length field
        b = bytearray(data)
        at = int(rng.integers(8, n - 16))
        b[at: at + 8] = struct.pack("<Q", int(rng.choice([2**63 - 1, 2**40, 2**32 + 5])))
        out.append((bytes(b), sidecar))
    return out


@pytest.mark.subprocess
def test_damaged_mcap_files_raise_only_documented_errors_and_never_crash(tmp_path):
    import os
    import subprocess
    import sys

    from hhpe.device.mcap import McapWriter, sidecar_path
    from hhpe.replay.synthetic import open_synthetic

    synth = open_synthetic("clean", frames=2)
    good = tmp_path / "good.mcap"
    with McapWriter(good, fps=30.0, device={"kind": "fuzz"}) as w:
        for i in range(2):
            w.write(synth.read(i))
    data, sidecar = good.read_bytes(), sidecar_path(good).read_bytes()
    paths = []
    for k, (body, side) in enumerate(_mcap_damages(data, sidecar, np.random.default_rng(2016))):
        p = tmp_path / f"d{k}.mcap"
        p.write_bytes(body)
        sidecar_path(p).write_bytes(side)
        paths.append(str(p))
    proc = subprocess.run([sys.executable, "-c", _MCAP_CHILD, *paths], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "DEPTHAI_LEVEL": "error"})
    assert proc.returncode == 0, f"the replay crashed (exit code {proc.returncode}): {proc.stderr[-2000:]}"
    results = dict(json.loads(line[7:]) for line in proc.stdout.splitlines() if line.startswith("RESULT "))
    assert set(results) == set(paths)
    bad = {p: r for p, r in results.items() if r not in ("ok", "documented")}
    assert not bad, bad
    assert list(results.values()).count("documented") >= 8
