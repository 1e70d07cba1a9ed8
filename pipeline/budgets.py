"""Latency budgets: the end-to-end budget of a frame and each stage's share of it (ms)."""

from __future__ import annotations

import fnmatch
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from hhpe.pipeline.config import StreamError

#: Each stage's share of the end-to-end budget (first matching pattern wins; fnmatch patterns
#: on the stage names of ``latency_ms``). Generous: a miss means something is wrong, not jitter.
STAGE_SHARES: tuple[tuple[str, float], ...] = (
    ("total", 1.0),
    ("wait", 0.25),
    ("read", 1.0),
    ("estimate", 0.8),
    ("segment", 0.15),
    ("crops", 0.05),
    ("layer*", 0.15),
    ("pso*", 0.4),
    ("mirror", 0.02),
    ("smooth", 0.02),
    ("publish", 0.05),
    ("rerun", 0.25),
    ("*", 0.25),
)
#: Stages that come after the estimator within a message's total (reserved from its deadline).
_AFTER_ESTIMATE = ("smooth", "publish")

@dataclass(frozen=True)
class Budgets:
    """The end-to-end budget and each stage's, ms.

    Attributes:
        total_ms: end-to-end budget (frame hand-over to ZeroMQ).
        overrides: stage name or fnmatch pattern → ms, before ``STAGE_SHARES``.
    """

    total_ms: float
    overrides: Mapping[str, float] = field(default_factory=dict)
    _cache: dict[str, float] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name, ms in {"total": self.total_ms, **self.overrides}.items():
            if not (isinstance(ms, int | float) and math.isfinite(ms) and ms > 0):
                raise StreamError(f"budget for {name!r} must be a positive number of ms, got {ms!r}")

    def for_stage(self, stage: str) -> float:
        """The budget of ``stage``, ms: an override, else its share of the total (looked up once)."""
        ms = self._cache.get(stage)
        if ms is None:
            ms = next((float(v) for p, v in self.overrides.items() if fnmatch.fnmatchcase(stage, p)), None)
            if ms is None:
                ms = self.total_ms * next(share for p, share in STAGE_SHARES if fnmatch.fnmatchcase(stage, p))
            self._cache[stage] = ms
        return ms

    def deadline_s(self, handed_over_s: float) -> float:
        """The estimator's deadline (``time.perf_counter`` s) for a frame handed over at ``handed_over_s``."""
        reserve = sum(self.for_stage(s) for s in _AFTER_ESTIMATE)
        return handed_over_s + max(self.total_ms - reserve, 0.0) / 1e3

