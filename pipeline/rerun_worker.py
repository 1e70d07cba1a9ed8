"""The Rerun sink of the stream: logs each message to a :class:`~hhpe.pipeline.rerun_sink.RerunSink`
from a thread of its own, so Rerun (the depth image, the point cloud, a slow viewer) never holds
up the estimator."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.pipeline.sinks import PoseMessage, Sink
from hhpe.pipeline.slot import LatestFrameSlot
from hhpe.pipeline.stats import StreamStats


def hand_points(depth_mm: np.ndarray, k: Intrinsics, centre_mm: np.ndarray, cube_mm: float,
                step: int = 2) -> np.ndarray:
    """The hand's point cloud: valid pixels inside the cube around ``centre_mm`` (every ``step``-th
    row and column), back-projected; (N, 3) float32, mm, camera frame."""
    from hhpe.pipeline.segment import _crop_box

    cu, cv, su, sv, zc, r = _crop_box(centre_mm, cube_mm, k)
    u0, u1 = max(int(cu - su), 0), min(int(cu + su) + 1, k.width)
    v0, v1 = max(int(cv - sv), 0), min(int(cv + sv) + 1, k.height)
    if u0 >= u1 or v0 >= v1:
        return np.empty((0, 3), dtype=np.float32)
    win = depth_mm[v0:v1:step, u0:u1:step]
    vv, uu = np.nonzero((win > 0) & (np.abs(win.astype(np.float32) - zc) <= r))
    z = win[vv, uu].astype(np.float32)
    u = (uu * step + u0).astype(np.float32)
    v = (vv * step + v0).astype(np.float32)
    return np.column_stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z])


class RerunWorker(Sink):
    """The stream's Rerun sink: logs to ``rerun`` (a :class:`~hhpe.pipeline.rerun_sink.RerunSink`)
    from its own thread.

    The hand-off is a :class:`LatestFrameSlot`: in real time a frame Rerun has not started on is
    replaced by the next one (``frames_skipped``); with ``lossless`` (``--fast``) the estimator
    waits for it instead, so every frame is logged. Device statuses are logged in order.
    """

    name = "Rerun"

    def __init__(self, rerun: Any, *, lossless: bool, cube_mm: float, budget_ms: float, stats: StreamStats) -> None:
        self.rerun = rerun
        self.cube_mm = cube_mm
        self.budget_ms = budget_ms
        self.stats = stats
        self.frames_skipped = 0
        self._stop = threading.Event()
        self._slot = LatestFrameSlot(lossless=lossless)
        self._messages: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="hhpe-rerun", daemon=True)
        self._thread.start()

    def start(self, stop: threading.Event) -> None:
        self._stop = stop   # a lossless hand-off gives up waiting once the stream stops

    def publish(self, msg: PoseMessage) -> bool:
        if self._slot.put(msg, self._stop) is not None:   # replaced, or handed back while stopping
            self.frames_skipped += 1
        return True

    def status(self, state: str, message: str) -> None:
        with self._lock:
            self._messages.append((message, "INFO" if state == "streaming" else "WARN"))

    def _flush_messages(self) -> None:
        with self._lock:
            pending, self._messages = self._messages, []
        for text, level in pending:
            self.rerun.log_message(text, level=level)

    def _run(self) -> None:
        self._slot.serve(self._log, self._flush_messages)

    def _log(self, msg: PoseMessage) -> None:
        t = time.perf_counter()
        f = msg.frame
        centre = msg.centre_mm if msg.has_pose else None
        points = hand_points(f.depth_mm, f.intrinsics, centre, self.cube_mm) if centre is not None else None
        self.rerun.log_frame(frame_index=f.index, capture_ns=f.capture_ns, depth_mm=f.depth_mm,
                             intrinsics=f.intrinsics, joints_mm=msg.joints_mm if msg.has_pose else None,
                             status=msg.status, latency_ms=msg.latency_ms, budget_ms=self.budget_ms,
                             points_mm=points, centre_mm=centre, cube_mm=self.cube_mm, truth_mm=f.joints_mm,
                             pso_energy=msg.pso_energy, error_mm=msg.error_mm)
        self.stats.add_latency({"rerun": (time.perf_counter() - t) * 1e3})

    def finish(self, message: str, timeout_s: float) -> bool:
        """Log what is pending and stop the thread; False (Rerun left open) when it did not stop
        within ``timeout_s``."""
        self._slot.close()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            return False
        self.rerun.close()
        return True

    def close(self) -> None:
        self._slot.close()
        self.rerun.close()

    def summary(self) -> dict[str, Any]:
        return {"rerun": {"target": self.rerun.describe(), "frames_logged": self.rerun.frames_logged,
                          "frames_skipped": self.frames_skipped}}
