"""Where the stream's poses go: the :class:`Sink` protocol, the one message every sink gets
(:class:`PoseMessage`), and :func:`build_sinks`, which makes the sinks a :class:`StreamConfig` asks for.

The estimator thread builds one :class:`PoseMessage` per frame and hands it to every sink in
order, in that thread. A sink that needs time (Rerun: the depth image, a viewer) hands the
message to a thread of its own and returns at once: :meth:`Sink.publish` must never block for
long in real time, and a sink that fails raises a typed error (``HhpeError``) only when it
cannot go on at all. A new sink is one class::

    class CsvSink(Sink):
        name = "csv"

        def __init__(self, path):
            self._file = open(path, "w")

        def publish(self, msg: PoseMessage) -> bool:
            self._file.write(f"{msg.frame_index},{msg.status},{msg.latency_ms['total']}\\n")
            return True

        def close(self) -> None:
            self._file.close()

    run_stream(Stream(config, sinks=[CsvSink("poses.csv")]))
"""

from __future__ import annotations

import json
import threading
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from hhpe.replay.frame import Frame

if TYPE_CHECKING:
    from hhpe.pipeline.config import StreamConfig
    from hhpe.pipeline.stats import StreamStats


@dataclass(frozen=True)
class PoseMessage:
    """One frame's estimate as every sink gets it, built once per frame by the stream.

    Attributes:
        frame: the frame estimated (depth, intrinsics, capture time, labels when the source has them).
        status: ``ok``, ``degraded``, ``no_hand`` or ``no_pose`` (``hhpe.pipeline.wire.STATUSES``).
        joints_mm: (21, 3) float32, mm, camera frame (y down), smoothed when smoothing is on;
            NaN when the status has no pose.
        raw_joints_mm: the unsmoothed joints when ``joints_mm`` are smoothed, else None.
        centre_mm: (3,) the hand's centre, mm, camera frame, when there is a pose; else None.
        latency_ms: stage → ms (rounded to 0.1 µs), the message's own stages, ``total`` included
            (from the frame's hand-over to this message).
        source, variant, hand: the source URI, the estimator variant, the hand in view.
        degraded: what the latency budget degraded (``over_budget`` last when the total was over it).
        reason: why there is no pose (``no_pose`` only; at most 500 characters), else None.
        pso_energy: PSO energy per layer (``layer0`` ...; finite ones only), None without PSO.
        error_mm: mean joint error against the frame's labels, mm (from the eval sink); None
            without labels or without a pose.
    """

    frame: Frame
    status: str
    joints_mm: np.ndarray
    raw_joints_mm: np.ndarray | None
    centre_mm: np.ndarray | None
    latency_ms: Mapping[str, float]
    source: str
    variant: str
    hand: str
    degraded: tuple[str, ...] = ()
    reason: str | None = None
    pso_energy: Mapping[str, float] | None = None
    error_mm: float | None = None

    @property
    def frame_index(self) -> int:
        return int(self.frame.index)

    @property
    def capture_ns(self) -> int:
        return int(self.frame.capture_ns)

    @property
    def has_pose(self) -> bool:
        return self.status in ("ok", "degraded")


class Sink(ABC):
    """Something the stream hands every frame's :class:`PoseMessage` to.

    Every method is called from the stream's estimator thread (or, for :meth:`start`, the thread
    that starts the stream), never from two threads at once.

    Attributes:
        name: a short name for notices and errors ("ZeroMQ", "Rerun", ...).
        stage: the latency stage its :meth:`publish` is timed as (in the summary's ``latency_ms``
            and budgets), None: not timed.
    """

    name: ClassVar[str] = "sink"
    stage: ClassVar[str | None] = None

    @abstractmethod
    def publish(self, msg: PoseMessage) -> bool:
        """Take one frame's message, without blocking for long. Returns False when the sink
        refused it (a transport pushing back: counted as dropped, ``sink_full``)."""

    def start(self, stop: threading.Event) -> None:  # noqa: B027 (most sinks need no start)
        """Before the first frame (a ZeroMQ sink waits for a subscriber); returns when ``stop`` is set."""

    def status(self, state: str, message: str) -> None:  # noqa: B027
        """A status of the source (``streaming``, ``reconnecting``, ... from a camera)."""

    def finish(self, message: str, timeout_s: float) -> bool:
        """The run ended (``message`` says how; the estimator thread has stopped): deliver what is
        pending within ``timeout_s`` and close. False: it could not in time and is left open."""
        self.close()
        return True

    def close(self) -> None:  # noqa: B027
        """Close at once (idempotent); also after an error while the stream opens."""

    def summary(self) -> dict[str, Any]:
        """What this sink adds to the run's summary (its own keys)."""
        return {}

    def final_summary(self, summary: Mapping[str, Any]) -> None:  # noqa: B027 (most sinks keep no summary)
        """The run's whole summary, once, after :meth:`finish` (a summary writer writes it).

        Raises:
            HhpeError: it could not be kept (the stream hands it to every other sink first)."""


class SummaryJsonSink(Sink):
    """Writes the run's summary as JSON to ``path`` when the run ends (``--summary-json``); a
    frame's message costs it nothing.

    Raises:
        StreamConfigError: ``path``'s folder does not exist (at once, before the run).
        StreamError: the file cannot be written at the end."""

    name = "summary JSON"

    def __init__(self, path: str | Path) -> None:
        from hhpe.pipeline.config import StreamConfigError

        self.path = Path(path)
        folder = self.path.resolve().parent
        if not folder.is_dir():
            raise StreamConfigError("summary_json", f"{{setting}} {path}: directory {folder} does not exist")

    def publish(self, msg: PoseMessage) -> bool:
        return True

    def final_summary(self, summary: Mapping[str, Any]) -> None:
        from hhpe.pipeline.config import StreamError

        try:
            self.path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        except OSError as e:
            raise StreamError(f"{self.path}: cannot write the summary ({e.strerror})") from None


class Scorer(ABC):
    """A sink that measures each estimate against the frame's labels before the message is
    built (the eval sink): its number goes into :attr:`PoseMessage.error_mm` for every sink."""

    @abstractmethod
    def error_mm(self, frame: Frame, joints_mm: np.ndarray) -> float | None:
        """The estimate's error against ``frame``'s labels, mm; None when the frame has none."""


#: Summary keys of the built-in sinks, in the summary's order; None where the sink is off
#: (``rerun``). Other keys a sink adds come after the stream's own.
SUMMARY_KEYS = ("zmq_endpoint", "rerun")


@dataclass(frozen=True)
class SinkContext:
    """What the stream knows once its source and estimator are open, for :func:`build_sinks`.

    Attributes:
        realtime: frames come at a camera's pace (a sink that falls behind skips, never queues).
        budget_ms: the end-to-end budget, ms.
        cube_mm: the hand cube's edge, mm (the estimator's).
        stats: the run's statistics (a sink may time its own thread's work there).
        notify: one-line notices for the user.
    """

    realtime: bool
    budget_ms: float
    cube_mm: float
    stats: StreamStats
    notify: Callable[[str], None]


def build_sinks(config: StreamConfig, context: SinkContext) -> list[Sink]:
    """The sinks ``config`` asks for, in the order they get each message: the summary writer
    (``config.summary_json``), the eval sink, ZeroMQ, Rerun (``config.rerun`` not ``off``, and a
    viewer there). Opens them in that order; on an error closes those already open and raises it.

    Raises:
        StreamConfigError, ZmqSinkError, CurveKeyError, RerunSinkError: a sink that cannot be opened.
    """
    from hhpe.pipeline.eval_sink import EvalSink
    from hhpe.pipeline.rerun_sink import open_rerun
    from hhpe.pipeline.rerun_worker import RerunWorker
    from hhpe.pipeline.zmq_sink import ZmqPublisher, ZmqSink

    sinks: list[Sink] = [] if config.summary_json is None else [SummaryJsonSink(config.summary_json)]
    sinks.append(EvalSink())
    try:
        publisher = ZmqPublisher(config.zmq_bind, insecure=config.zmq_insecure, curve_secret_key=config.zmq_curve_key)
        sinks.append(ZmqSink(publisher, wait_subscriber_s=config.wait_subscriber_s, notify=context.notify))
        with warnings.catch_warnings(record=True) as caught:   # "no viewer there": one line for the user
            warnings.simplefilter("always", RuntimeWarning)
            rerun = open_rerun(config.rerun, depth_every=config.rerun_depth_every)
        for w in caught:
            context.notify(str(w.message))
        if rerun is not None:
            context.notify(rerun.describe())
            sinks.append(RerunWorker(rerun, lossless=not context.realtime, stats=context.stats,
                                     budget_ms=context.budget_ms, cube_mm=context.cube_mm))
    except BaseException:
        for sink in reversed(sinks):
            sink.close()
        raise
    return sinks
