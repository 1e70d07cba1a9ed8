"""The counters and latencies of one run of the stream (:class:`StreamStats`)."""

from __future__ import annotations

import math
import random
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
    """One measure's values over a run, in bounded memory (a stream may run for days): every
    value up to ``capacity``, then a uniform random sample of all of them (reservoir sampling,
    seeded: the same values give the same sample), which the percentiles are taken from; the
    count, mean, first, last and largest value exact; the last ``RECENT`` values in order.
    No per-frame allocation."""

    #: Values kept (exactly, up to this many: 2 min 16 s at 30 fps; a sample of this size after):
    #: 32 KB a stage, reached within hhpe-bench --soak's warm-up's double.
    CAPACITY = 1 << 12
    #: The latest values kept in order (the status line's window).
    RECENT = 256

    def __init__(self, capacity: int = CAPACITY) -> None:
        self.capacity = int(capacity)
        self.values = np.empty(min(256, self.capacity))
        self.n = 0
        self.total = 0.0
        self.first = self.last = self.max = math.nan
        self._recent = np.empty(self.RECENT)
        self._rng = random.Random(0)

    def add(self, v: float) -> None:
        k = self.n
        if k < self.capacity:
            if k == len(self.values):
                grown = np.empty(min(2 * len(self.values), self.capacity))
                grown[:k] = self.values
                self.values = grown
            self.values[k] = v
        else:
            j = self._rng.randrange(k + 1)   # value k+1 stays in the sample with probability capacity/(k+1)
            if j < self.capacity:
                self.values[j] = v
        self._recent[k % self.RECENT] = v
        if k == 0:
            self.first = self.max = v
        elif v > self.max:
            self.max = v
        self.last = v
        self.total += v
        self.n = k + 1

    def data(self) -> np.ndarray:
        """Every value (up to ``capacity``), else the sample, in no particular order once sampled."""
        return self.values[:min(self.n, self.capacity)]

    def recent(self, count: int) -> np.ndarray:
        """The last ``count`` values (at most ``RECENT``), oldest first (a copy)."""
        m = min(count, self.n, self.RECENT)
        idx = (np.arange(self.n - m, self.n)) % self.RECENT
        return self._recent[idx]

    @property
    def mean(self) -> float:
        return self.total / self.n if self.n else math.nan

    def percentiles_ms(self) -> dict[str, float | int | None]:
        """:func:`hhpe.pipeline.measure.percentiles_ms` of the values: the percentiles of the
        sample once there are more than ``capacity``, ``n``, ``max_ms`` and ``mean_ms`` exact."""
        out = percentiles_ms(self.data())
        if self.n > self.capacity:
            out.update(n=self.n, max_ms=round(float(self.max), 3), mean_ms=round(float(self.mean), 3))
        return out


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
            t = self.publish_s.recent(window)
            total = self.latency["total"].recent(window) if "total" in self.latency else np.empty(0)
            fps = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0
            p50, p99 = (np.percentile(total, [50, 99]) if total.size else (math.nan, math.nan))
            return {"frames_in": self.frames_in, "published": self.published, "fps": fps, "p50": p50, "p99": p99,
                    "dropped": sum(self.dropped.values()), "misses": self.misses.get("total", 0)}

    def summary(self) -> dict[str, Any]:
        """The run's counts, per-stage latency percentiles and budget misses, fps, the spin's cost
        (what each sink adds, :meth:`hhpe.pipeline.sinks.Sink.summary`, comes after these keys)."""
        with self._lock:
            t = self.publish_s
            wall = (t.last - self.first_in_s) if t.n and self.first_in_s is not None else 0.0
            out: dict[str, Any] = {
                "frames_in": self.frames_in,
                "published": self.published,
                "dropped": {r: self.dropped.get(r, 0) for r in DROP_REASONS},
                "statuses": {s: self.statuses.get(s, 0) for s in STATUS_NAMES},
                "degraded": dict(self.degraded),
                "latency_ms": {s: v.percentiles_ms() for s, v in self.latency.items() if v.n},
                "budget_ms": {s: round(self.budgets.for_stage(s), 3) for s in self.latency},
                "budget_misses": {s: self.misses.get(s, 0) for s in self.latency},
                "fps": round((t.n - 1) / (t.last - t.first), 2) if t.n > 1 and t.last > t.first else None,
                "seconds": round(wall, 3),
                "spin": {"waits": self.spin_waits, "caught": self.spin_caught,
                         "ms_per_wait": round(1e3 * self.spin_s / self.spin_waits, 3) if self.spin_waits else 0.0,
                         "core_share": round(self.spin_s / wall, 4) if wall > 0 else 0.0},
            }
            return out

