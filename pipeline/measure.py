"""What every measurement reports beside its numbers: one percentile summary and one machine description.

The stream's summary, ``hhpe-bench``, ``hhpe-bench estimator`` and ``hhpe-bench sources`` all
summarise a series of times with :func:`percentiles_ms` (one key set, :data:`PERCENTILE_KEYS`) and
describe the machine with :func:`machine` / :func:`machine_line`.
"""

from __future__ import annotations

import os
import platform
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

#: The keys of a percentile summary: the count, then p50, p90, p99, max and mean, in ms.
PERCENTILE_KEYS = ("n", "p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms")


def percentiles_ms(values_ms: Iterable[float] | np.ndarray) -> dict[str, float | int | None]:
    """The summary of a series of durations in ms: ``n`` and p50/p90/p99/max/mean (ms, rounded to
    µs; None for an empty series). The keys are :data:`PERCENTILE_KEYS`."""
    x = np.asarray(values_ms if isinstance(values_ms, np.ndarray) else list(values_ms), dtype=np.float64).ravel()
    if not x.size:
        return dict.fromkeys(PERCENTILE_KEYS, None) | {"n": 0}
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"n": int(x.size), "p50_ms": round(float(p50), 3), "p90_ms": round(float(p90), 3),
            "p99_ms": round(float(p99), 3), "max_ms": round(float(x.max()), 3), "mean_ms": round(float(x.mean()), 3)}


def machine() -> dict[str, Any]:
    """Facts about this machine that a number needs next to it (JSON-ready): CPU model, cores, the
    instruction sets INT8 speed depends on (None where unknown), Python, onnxruntime, load average."""
    first: dict[str, str] = {}   # the first core's "model name" and "flags" lines of /proc/cpuinfo
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            first.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    cpu = first.get("model name") or platform.processor() or platform.machine()
    flags = set(first.get("flags", "").split())
    import onnxruntime

    # INT8 speed depends on these (onnxruntime's U8S8 kernels: VNNI or not).
    isa = {f: f in flags for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8")} if flags else None
    return {"cpu": cpu, "cores": os.cpu_count(), "machine": platform.machine(), "system": platform.system(),
            "isa": isa, "python": platform.python_version(), "onnxruntime": onnxruntime.__version__,
            "load_average": [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None}


def machine_line(m: dict[str, Any] | None = None) -> str:
    """:func:`machine` (default: measured now) in one line, for people."""
    m = machine() if m is None else m
    isa = m.get("isa")
    vnni = "" if isa is None else (", VNNI" if isa.get("avx512_vnni") or isa.get("avx_vnni") else ", no VNNI")
    return (f"{m['cpu']}{vnni}, {m['cores']} cores, {m['system']}, Python {m['python']}, "
            f"onnxruntime {m['onnxruntime']}, load average {m['load_average']}")


__all__ = ["PERCENTILE_KEYS", "machine", "machine_line", "percentiles_ms"]
