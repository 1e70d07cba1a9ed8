"""The eval sink: each estimate against the frame's labels, when the source has them.

It measures the error of every message's joints (:meth:`EvalSink.error_mm`, which the stream puts
into :attr:`~hhpe.pipeline.sinks.PoseMessage.error_mm` for every sink) and of the unsmoothed
joints, and reports their means in the summary (``mean_error_mm``, ``error_frames``,
``mean_error_raw_mm``). Frames without labels cost one ``is None``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hhpe.pipeline.sinks import PoseMessage, Scorer, Sink
from hhpe.pipeline.stats import Series
from hhpe.replay.frame import Frame


def mean_joint_error(joints_mm: np.ndarray, truth_mm: np.ndarray) -> float | None:
    """Mean 3-D distance over the joints both have, mm; None when there is none."""
    d = np.linalg.norm(np.asarray(joints_mm, dtype=np.float64) - truth_mm, axis=1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if d.size else None


class EvalSink(Sink, Scorer):
    """Joint errors against the source's labels (see the module docstring)."""

    name = "eval"

    def __init__(self) -> None:
        self.errors = Series()
        self.raw_errors = Series()

    def error_mm(self, frame: Frame, joints_mm: np.ndarray) -> float | None:
        return None if frame.joints_mm is None else mean_joint_error(joints_mm, frame.joints_mm)

    def publish(self, msg: PoseMessage) -> bool:
        if msg.error_mm is not None:
            self.errors.add(msg.error_mm)
        truth = msg.frame.joints_mm
        if truth is not None and msg.raw_joints_mm is not None:
            raw = mean_joint_error(msg.raw_joints_mm, truth)
            if raw is not None:
                self.raw_errors.add(raw)
        return True

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.errors.n:
            out["mean_error_mm"] = round(float(self.errors.mean), 3)
            out["error_frames"] = self.errors.n
        if self.raw_errors.n:
            out["mean_error_raw_mm"] = round(float(self.raw_errors.mean), 3)
        return out
