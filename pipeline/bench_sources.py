"""Benchmarks of the sources: renderer and reader frames per second (not a test).

Everything runs in this process on one thread (numba kernels are single-threaded), after a
warm-up that compiles the kernels and fills the OS file cache. Each frame is timed on its own,
and each measurement is repeated (see ``_time``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from hhpe.pipeline.measure import machine, percentiles_ms
from hhpe.replay.sources import IndexedSource, open_source


def _time(source: IndexedSource, frames: int, read=None, repeats: int = 3) -> dict:
    """Time ``read(i)`` over the first ``frames`` frames, ``repeats`` times: ``fps`` is from the
    fastest pass (as ``timeit`` does: the others were slowed by something else on the machine),
    the percentiles (:func:`~hhpe.pipeline.measure.percentiles_ms`) are over every frame of every pass."""
    read = read or source.read
    n = min(frames, len(source))
    for i in range(min(5, n)):
        read(i)
    times = np.empty((repeats, n))
    for r in range(repeats):
        for i in range(n):
            t0 = time.perf_counter()
            read(i)
            times[r, i] = time.perf_counter() - t0
    best = float(times.sum(axis=1).min())
    return {"frames": n, "repeats": repeats, "fps": round(n / best, 1), "ms_per_frame": round(best / n * 1e3, 3),
            **percentiles_ms(times * 1e3)}


def run_benchmarks(*, frames: int = 600, nyu: str | None = None, icvl: str | None = None,
                   msra: str | None = None) -> dict:
    from hhpe.replay.recording import RecordingWriter
    from hhpe.replay.synthetic import open_synthetic

    results: dict[str, dict] = {}
    for preset, mode in (("nyu", "sequence"), ("nyu", "iid"), ("full", "iid"), ("oak", "sequence"),
                         ("clean", "iid")):
        src = open_synthetic(preset, seed=7, frames=frames + 5, mode=mode)
        results[f"render synthetic:{preset} ({mode})"] = _time(src, frames, src.sample)
    clip = open_source("replay:nyu")
    results["read replay:nyu (bundled clip, NYU format)"] = _time(clip, frames)
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rec"
        src = open_synthetic("nyu", seed=8, frames=min(frames, 300))
        with RecordingWriter(rec, intrinsics=src.intrinsics, fps=src.fps) as w:
            for f in src:
                w.write(f)
        results["read replay:PATH (hhpe recording)"] = _time(open_source(f"replay:{rec}"), frames)
    for name, root in (("nyu", nyu), ("icvl", icvl), ("msra", msra)):
        if root:
            results[f"read replay:{name}:{root}"] = _time(open_source(f"replay:{name}:{root}"), frames)
    return {"machine": machine(), "results": results}
