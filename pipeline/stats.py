"""The counters and latencies of one run of the stream (:class:`StreamStats`)."""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Mapping
from typing import Any

import numpy as np

from hhpe.pipeline.budgets import Budgets
from hhpe.pipeline.measure import percentiles_ms

DROP_REASONS = ("superseded", "stale", "unreadable", "estimator", "sink_full", "shutdown")
#: Statuses a message can have (hhpe.pipeline.wire.STATUSES).
STATUS_NAMES = ("ok", "degraded", "no_hand", "no_pose")


class Series:
    """A growable float64 array (amortised doubling): no per-frame allocation."""

    def __init__(self) -> None:
        self.values = np.empty(256)
        self.n = 0

    def add(self, v: float) -> None:
        if self.n == len(self.values):
            self.values = np.concatenate([self.values, np.empty_like(self.values)])
        self.values[self.n] = v
        self.n += 1

    def data(self) -> np.ndarray:
        return self.values[:self.n]


class StreamStats:
    """Counters and latencies of one run; shared by the threads (a lock guards every update)."""

    def __init__(self, budgets: Budgets) -> None:
        self.budgets = budgets
        self._lock = threading.Lock()
        self.frames_in = 0
        self.published = 0
        self.dropped: Counter[str] = Counter()
        self.statuses: Counter[str] = Counter()
        self.degraded: Counter[str] = Counter()
        self.misses: Counter[str] = Counter()
        self.latency: dict[str, Series] = {}
        self.publish_s = Series()      # perf_counter of each publish, for fps
        self.first_in_s: float | None = None
        self.warnings: Counter[str] = Counter()
        self.spin_s = 0.0           # seconds the estimator thread spent awake waiting for frames
        self.spin_waits = 0
        self.spin_caught = 0        # frames that came while it was awake

    def spun(self, seconds: float, caught: bool) -> None:
        with self._lock:
            self.spin_s += seconds
            self.spin_waits += 1
            self.spin_caught += int(caught)

    def frame_in(self) -> None:
        with self._lock:
            self.frames_in += 1
            if self.first_in_s is None:
                self.first_in_s = time.perf_counter()

    def drop(self, reason: str) -> None:
        with self._lock:
            self.dropped[reason] += 1

    def add_latency(self, lat: Mapping[str, float]) -> None:
        """Record stage latencies (ms) and count each stage over its budget."""
        with self._lock:
            for stage, ms in lat.items():
                series = self.latency.get(stage)
                if series is None:
                    series = self.latency[stage] = Series()
                series.add(ms)
                if ms > self.budgets.for_stage(stage):
                    self.misses[stage] += 1

    def published_one(self, status: str, degraded: tuple[str, ...]) -> None:
        with self._lock:
            self.published += 1
            self.publish_s.add(time.perf_counter())
            self.statuses[status] += 1
            self.degraded.update(degraded)

    def live(self, window: int = 120) -> dict[str, Any]:
        """Numbers for the status line: fps and total latency over the last ``window`` messages."""
        with self._lock:
            t = self.publish_s.data()[-window:]
            total = self.latency["total"].data()[-window:] if "total" in self.latency else np.empty(0)
            fps = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0
            p50, p99 = (np.percentile(total, [50, 99]) if total.size else (math.nan, math.nan))
            return {"frames_in": self.frames_in, "published": self.published, "fps": fps, "p50": p50, "p99": p99,
                    "dropped": sum(self.dropped.values()), "misses": self.misses.get("total", 0)}

    def summary(self) -> dict[str, Any]:
        """The run's counts, per-stage latency percentiles and budget misses, fps, the spin's cost
        (what each sink adds, :meth:`hhpe.pipeline.sinks.Sink.summary`, comes after these keys)."""
        with self._lock:
            t = self.publish_s.data()
            wall = (t[-1] - self.first_in_s) if len(t) and self.first_in_s is not None else 0.0
            out: dict[str, Any] = {
                "frames_in": self.frames_in,
                "published": self.published,
                "dropped": {r: self.dropped.get(r, 0) for r in DROP_REASONS},
                "statuses": {s: self.statuses.get(s, 0) for s in STATUS_NAMES},
                "degraded": dict(self.degraded),
                "latency_ms": {s: percentiles_ms(v.data()) for s, v in self.latency.items() if v.n},
                "budget_ms": {s: round(self.budgets.for_stage(s), 3) for s in self.latency},
                "budget_misses": {s: self.misses.get(s, 0) for s in self.latency},
                "fps": round((len(t) - 1) / (t[-1] - t[0]), 2) if len(t) > 1 and t[-1] > t[0] else None,
                "seconds": round(wall, 3),
                "spin": {"waits": self.spin_waits, "caught": self.spin_caught,
                         "ms_per_wait": round(1e3 * self.spin_s / self.spin_waits, 3) if self.spin_waits else 0.0,
                         "core_share": round(self.spin_s / wall, 4) if wall > 0 else 0.0},
            }
            return out

