"""The stream: source → producer thread → latest-frame hand-off → estimator thread → ZeroMQ and Rerun.

Threads (each owns its loop; the caller's thread only waits, shows the status line and handles
signals):

- **producer**: reads the source. Replays are paced at their recorded rate (each frame is handed
  over at its recorded time, from ``capture_ns``, and read just before; a wrap of ``--loop``
  restarts the clock), a live camera paces itself. ``fast`` hands each frame of a replay over the
  moment the estimator is free for it, having read it meanwhile.
- **hand-off** (:class:`LatestFrameSlot`): room for one frame. In real time (paced replays and
  cameras) a new frame replaces one the estimator has not taken yet, which is dropped as
  ``superseded``: a slow estimator makes the stream drop frames, never queue them, so latency
  stays bounded. With ``fast`` the producer waits for the slot instead (nothing is dropped).
- **estimator** thread: takes the newest frame, estimates, smooths, publishes on ZeroMQ (the
  socket belongs to this thread) and hands what Rerun shows to the **rerun** thread
  (:class:`RerunWorker`), which logs it (depth image, point cloud, skeleton, scalars).

Every frame read is accounted for: ``frames_in = published + sum(dropped.values())``. Drop reasons:

    superseded   a newer frame arrived before the estimator took this one (real time only)
    stale        it had waited longer than the whole end-to-end budget when the estimator
                 became free (real time only): it could not be published in time
    unreadable   the source could not read it (a corrupt or missing file: a typed error, counted)
    estimator    the estimator refused it with a typed error
    sink_full    ZeroMQ refused the message (a transport pushing back)
    shutdown     still in the hand-off when Ctrl-C or SIGTERM stopped the stream

Latency (ms, ``time.perf_counter``): ``wait`` (in the hand-off), the estimator's own stages,
``estimate`` (the estimator's total, ``mirror`` in it when the hand in view is not the networks'),
``smooth`` when used, and ``total``: from the
frame's hand-over by the producer to the message handed to ZeroMQ. ``read`` (the producer's
time to get the frame from the source), ``publish`` (encoding and sending) and ``rerun`` are
measured too (summary only: they happen outside a message's own total).

Budgets (:class:`Budgets`): the end-to-end budget defaults to one frame period of the source;
each stage has a share of it (``STAGE_SHARES``) unless given in ms. Degradation policy, in order:

1. the hand-off drops what real time cannot use (``superseded``, ``stale``);
2. the estimator gets a deadline (``time.perf_counter()`` seconds) = hand-over + the end-to-end
   budget − the budgets of ``smooth`` and ``publish``, when it takes one (``deadline=``); it
   degrades itself (fewer PSO generations, skipped refinement layers that fall back to the last
   good pose) and says what it did in ``Estimate.degraded``, with status ``degraded``;
3. a message whose ``total`` is over the end-to-end budget gets ``"over_budget"`` in
   ``degraded`` and status ``degraded`` (if it was ``ok``);
4. Rerun logs in a thread of its own; in real time, when it falls behind it logs the newest
   frame and skips those in between (``rerun.frames_skipped``), never holding up the estimator;
5. every stage over its own budget is counted (``budget_misses``) per stage.
"""

from __future__ import annotations

import fnmatch
import inspect
import math
import signal
import threading
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import HAND_SIDES
from hhpe.pipeline.measure import percentiles_ms
from hhpe.pipeline.smooth import OneEuroFilter, OneEuroParams
from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, HhpeError, SettingError
from hhpe.replay.frame import Frame

#: The default variant: the better one on measured data (README, "Results"): Hier_SA, the
#: hierarchy of spatial-attention networks without the partial PSO (``hybr_hier_sa``, the paper's
#: full method, is a --variant away; docs/architecture.md has why it is not the default).
DEFAULT_VARIANT = "hier_sa"
#: What the CLI uses while ``DEFAULT_VARIANT`` has no models.
FALLBACK_VARIANT = "holi"
#: Frame rate assumed for a source that does not say (for the default budget and pacing).
FALLBACK_FPS = 30.0
HANDS = HAND_SIDES
#: Sources that are cameras: they pace themselves (never paced from their timestamps).
LIVE_SCHEMES = ("oak", "realsense")
DROP_REASONS = ("superseded", "stale", "unreadable", "estimator", "sink_full", "shutdown")
#: Statuses a message can have (hhpe.pipeline.wire.STATUSES).
STATUS_NAMES = ("ok", "degraded", "no_hand", "no_pose")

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


def choose_variant(requested: str | None, models: str | None = None) -> tuple[str, str | None]:
    """(variant, notice): ``requested``, or the default variant, or its fallback (with a notice)
    while the default has no models (``models``: a model folder, None for the shipped ones)."""
    if requested is not None:
        return requested, None
    from hhpe.pipeline.estimator import ModelSet, available_variants

    if DEFAULT_VARIANT in available_variants(ModelSet(models)):
        return DEFAULT_VARIANT, None
    return FALLBACK_VARIANT, f"variant {DEFAULT_VARIANT} is not available (no models for it); using {FALLBACK_VARIANT}"


class StreamError(HhpeError):
    """A stream that cannot work (bad settings, an unwritable summary)."""


class StreamConfigError(StreamError, SettingError):
    """A :class:`StreamConfig` field with a value it cannot take (``setting``: the field's name)."""


# -- budgets ----------------------------------------------------------------------------------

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


# -- the hand -------------------------------------------------------------------------------

def mean_joint_error(joints_mm: np.ndarray, truth_mm: np.ndarray) -> float | None:
    """Mean 3-D distance over the joints both have, mm; None when there is none."""
    d = np.linalg.norm(np.asarray(joints_mm, dtype=np.float64) - truth_mm, axis=1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if d.size else None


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


# -- the hand-off ---------------------------------------------------------------------------

#: How long before a real-time frame is due the estimator thread stays awake (polling instead of
#: sleeping), ms. A CPU that idles for a camera's 33 ms between frames is slow to wake: the thread
#: itself, the core's idle state, a VM's halted CPU (docs/streaming.md, "Latency at a camera's
#: pace"). Costs this long of one core per frame at most (the summary's ``spin``); 0: sleep.
DEFAULT_SPIN_MS = 2.0


def stay_awake(wake_s: float, until_s: float, *, ready: Callable[[], bool] = lambda: False,
               sleep: Callable[[float], object] = time.sleep) -> float:
    """Wait for ``ready()`` until ``until_s`` (``time.perf_counter`` s): asleep (``sleep(s)``, which
    may return early) until ``wake_s``, then awake, polling ``ready`` and releasing the GIL between
    polls. Returns the seconds spent awake (the CPU it cost)."""
    now = time.perf_counter()
    if wake_s > now and not ready():
        sleep(wake_s - now)
    t0 = time.perf_counter()
    while not ready() and time.perf_counter() < until_s:
        time.sleep(0)   # releases the GIL (the producer may be handing the frame over) and stays runnable
    return time.perf_counter() - t0

@dataclass(frozen=True)
class Arrival:
    """A frame as the producer hands it over: ``handed_over_s`` (perf_counter), ``read_ms``."""

    frame: Frame
    handed_over_s: float
    read_ms: float


class LatestFrameSlot:
    """Room for one frame between the producer and the estimator thread.

    ``lossless=False`` (real time): :meth:`put` replaces a frame not yet taken and returns it
    (the caller counts it as dropped). ``lossless=True`` (``--fast``): :meth:`put` waits until the
    slot is empty, so the next frame is ready the moment the estimator is free (the producer reads
    it while the estimator works), and :meth:`take` stamps an :class:`Arrival`'s
    ``handed_over_s`` with that moment: the latency of a ``--fast`` frame counts from when the
    estimator takes it, as from a camera exactly as fast as the estimator, not from when the
    producer happened to read it. ``max_waiting`` stays 1: nothing ever queues up.
    """

    def __init__(self, *, lossless: bool) -> None:
        self.lossless = lossless
        self._cond = threading.Condition()
        self._item: Any = None
        self._closed = False
        self.max_waiting = 0

    def put(self, item: Any, stop: threading.Event) -> Any:
        """Hand over ``item``; returns the frame it replaced (real time), else None.
        With ``lossless``, returns ``item`` itself if ``stop`` was set while waiting."""
        with self._cond:
            if self.lossless:
                while self._item is not None:
                    if stop.is_set():
                        return item
                    self._cond.wait(0.05)
            old, self._item = self._item, item
            self.max_waiting = max(self.max_waiting, 1)
            self._cond.notify_all()
            return old

    def take(self, timeout_s: float) -> Any:
        """The frame waiting, or None after ``timeout_s`` (or once closed and empty)."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout_s)
            item, self._item = self._item, None
            self._cond.notify_all()
        if self.lossless and isinstance(item, Arrival):
            item = replace(item, handed_over_s=time.perf_counter())
        return item

    def wait_item(self, timeout_s: float) -> None:
        """Sleep until an item is waiting (or closed), at most ``timeout_s``; takes nothing."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout_s)

    def serve(self, handle: Callable[[Any], None], between: Callable[[], None]) -> None:
        """The consumer's loop: ``handle`` each item until closed and empty, calling ``between``
        before each wait and at the end."""
        while True:
            between()
            item = self.take(0.1)
            if item is None:
                if self.drained:
                    break
                continue
            handle(item)
        between()

    @property
    def waiting(self) -> bool:
        return self._item is not None

    def close(self) -> None:
        """No more frames will come."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def drained(self) -> bool:
        with self._cond:
            return self._closed and self._item is None


# -- statistics ---------------------------------------------------------------------------------

class _Series:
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
        self.latency: dict[str, _Series] = {}
        self.errors = _Series()
        self.raw_errors = _Series()
        self.publish_s = _Series()      # perf_counter of each publish, for fps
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
                    series = self.latency[stage] = _Series()
                series.add(ms)
                if ms > self.budgets.for_stage(stage):
                    self.misses[stage] += 1

    def published_one(self, status: str, degraded: list[str], error_mm: float | None,
                      raw_error_mm: float | None) -> None:
        with self._lock:
            self.published += 1
            self.publish_s.add(time.perf_counter())
            self.statuses[status] += 1
            self.degraded.update(degraded)
            if error_mm is not None:
                self.errors.add(error_mm)
            if raw_error_mm is not None:
                self.raw_errors.add(raw_error_mm)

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
            if self.errors.n:
                out["mean_error_mm"] = round(float(self.errors.data().mean()), 3)
                out["error_frames"] = self.errors.n
            if self.raw_errors.n:
                out["mean_error_raw_mm"] = round(float(self.raw_errors.data().mean()), 3)
            return out


# -- Rerun in its own thread ------------------------------------------------------------------

@dataclass(frozen=True)
class _RerunItem:
    """What Rerun logs of one published frame (joints and centre None without a pose)."""

    frame: Frame
    joints_mm: np.ndarray | None
    centre_mm: np.ndarray | None
    status: str
    latency_ms: Mapping[str, float]
    pso_energy: Mapping[str, float] | None
    error_mm: float | None


class RerunWorker:
    """Logs to a :class:`~hhpe.pipeline.rerun_sink.RerunSink` from its own thread, so Rerun (the
    depth image, the point cloud, a slow viewer) never holds up the estimator.

    The hand-off is a :class:`LatestFrameSlot`: in real time a frame Rerun has not started on is
    replaced by the next one (``frames_skipped``); with ``lossless`` (``--fast``) the estimator
    waits for it instead, so every frame is logged. Device messages are logged in order.
    """

    def __init__(self, sink: Any, *, lossless: bool, cube_mm: float, budget_ms: float, stats: StreamStats) -> None:
        self.sink = sink
        self.cube_mm = cube_mm
        self.budget_ms = budget_ms
        self.stats = stats
        self.frames_skipped = 0
        self._slot = LatestFrameSlot(lossless=lossless)
        self._messages: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="hhpe-rerun", daemon=True)
        self._thread.start()

    def log(self, item: _RerunItem, stop: threading.Event) -> None:
        if self._slot.put(item, stop) is not None:   # replaced, or handed back while stopping
            self.frames_skipped += 1

    def message(self, text: str, level: str) -> None:
        with self._lock:
            self._messages.append((text, level))

    def _flush_messages(self) -> None:
        with self._lock:
            pending, self._messages = self._messages, []
        for text, level in pending:
            self.sink.log_message(text, level=level)

    def _run(self) -> None:
        self._slot.serve(self._log, self._flush_messages)

    def _log(self, item: _RerunItem) -> None:
        t = time.perf_counter()
        f = item.frame
        points = (hand_points(f.depth_mm, f.intrinsics, item.centre_mm, self.cube_mm)
                  if item.centre_mm is not None else None)
        self.sink.log_frame(frame_index=f.index, capture_ns=f.capture_ns, depth_mm=f.depth_mm,
                            intrinsics=f.intrinsics, joints_mm=item.joints_mm, status=item.status,
                            latency_ms=item.latency_ms, budget_ms=self.budget_ms, points_mm=points,
                            centre_mm=item.centre_mm, cube_mm=self.cube_mm, truth_mm=f.joints_mm,
                            pso_energy=item.pso_energy, error_mm=item.error_mm)
        self.stats.add_latency({"rerun": (time.perf_counter() - t) * 1e3})

    def close(self, timeout_s: float) -> bool:
        """Log what is pending and stop the thread; True when it stopped within ``timeout_s``."""
        self._slot.close()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()


# -- configuration --------------------------------------------------------------------------

@dataclass(frozen=True)
class StreamConfig:
    """What ``hhpe-stream`` runs. Times in ms unless named otherwise.

    Attributes:
        source: source URI (``hhpe.replay.sources``).
        variant: estimator variant (``hhpe.pipeline.estimator``); None: ``DEFAULT_VARIANT``, or
            ``FALLBACK_VARIANT`` while the models have none for it (``choose_variant``).
        models: model folder (None: the shipped models).
        fast: replays as fast as the estimator takes them (no pacing, nothing dropped).
        loop: replays start again at the end.
        preload: read every frame of a replay into memory first (:class:`PreloadedSource`).
        frames: stop after this many frames read (None: end of source).
        budget_ms: end-to-end budget (None: one frame period of the source).
        stage_budget_ms: per-stage budgets, stage name or fnmatch pattern → ms.
        hand: ``right`` or ``left``: the hand in view (the estimator mirrors it when its networks know
            the other); None: the source's hand where it knows it (``Source.hand``), else ``right``.
        smooth: One-Euro parameters, or None for no smoothing.
        zmq_bind: ZeroMQ endpoint; ``zmq_insecure`` allows a non-loopback one without CURVE.
        zmq_curve_key: the CURVE secret key (an ``hhpe-keys`` ``.key`` file or the Z85 text):
            messages encrypted, the server authenticated; None: plain.
        wait_subscriber_s: wait up to this long for a subscriber before starting, s.
        rerun: ``--rerun`` value (``hhpe.pipeline.rerun_sink``); ``off`` for none.
        rerun_depth_every: log the depth image every N-th frame.
        spin_ms: in real time, the estimator thread stays awake this long before the next frame
            is due (``DEFAULT_SPIN_MS``; 0: it sleeps until the frame comes).
    """

    source: str = "replay:nyu"
    variant: str | None = DEFAULT_VARIANT
    models: str | None = None
    fast: bool = False
    loop: bool = False
    preload: bool = False
    frames: int | None = None
    budget_ms: float | None = None
    stage_budget_ms: Mapping[str, float] = field(default_factory=dict)
    hand: str | None = None
    smooth: OneEuroParams | None = None
    zmq_bind: str = "tcp://127.0.0.1:5556"
    zmq_insecure: bool = False
    zmq_curve_key: str | None = None
    wait_subscriber_s: float = 0.0
    rerun: str = "off"
    rerun_depth_every: int = 1
    spin_ms: float = DEFAULT_SPIN_MS

    def __post_init__(self) -> None:
        if self.hand is not None and self.hand not in HANDS:
            raise StreamConfigError("hand", f"{{setting}} must be right or left, got {self.hand!r}")
        if self.frames is not None and self.frames < 1:
            raise StreamConfigError("frames", f"{{setting}} must be >= 1, got {self.frames}")
        if self.budget_ms is not None and not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise StreamConfigError("budget_ms", f"{{setting}} must be > 0, got {self.budget_ms}")
        if not (math.isfinite(self.wait_subscriber_s) and self.wait_subscriber_s >= 0):
            raise StreamConfigError("wait_subscriber_s", f"{{setting}} must be >= 0 s, got {self.wait_subscriber_s}")
        if self.rerun_depth_every < 1:
            raise StreamConfigError("rerun_depth_every", f"{{setting}} must be >= 1, got {self.rerun_depth_every}")
        if not (math.isfinite(self.spin_ms) and self.spin_ms >= 0):
            raise StreamConfigError("spin_ms", f"{{setting}} must be >= 0, got {self.spin_ms}")


@dataclass
class _Unreadable:
    """A frame the source could not read (counted as dropped, reason ``unreadable``)."""

    index: int
    error: str


# -- the runtime ------------------------------------------------------------------------------

class Stream:
    """One run of the stream (see the module docstring). Build it, then :meth:`run` it.

    Opening happens in the constructor, in this order so that a missing camera fails first and
    fast: the source, the estimator (models verified and loaded), ZeroMQ, Rerun.

    Args:
        config: what to run.
        notify: called with one-line notices for the user (source notices, Rerun target, ...).

    Raises:
        HhpeError (and subclasses: SourceError, DeviceNotFoundError, ModelError, ZmqSinkError,
        RerunSinkError, StreamError): anything that cannot be opened; nothing is left open.
    """

    def __init__(self, config: StreamConfig, *, notify: Callable[[str], None] = lambda s: None) -> None:
        # The source first, before the estimator's, ZeroMQ's and Rerun's imports (numba, onnxruntime,
        # rerun: most of a second): a camera that is not there says so at once.
        from hhpe.replay.sources import IndexedSource, PreloadedSource, open_source, parse_uri

        self.config = config
        self.notify = notify
        self._closers: list[Callable[[], None]] = []
        self.stop_event = threading.Event()
        self._status_lock = threading.Lock()
        self._status_messages: list[tuple[str, str]] = []
        self._error: BaseException | None = None
        self.end_reason = "end_of_source"
        self._first_run_told = False
        self._models = None   # the ModelSet, once made (its ONNX sessions are made once)
        try:
            spec = parse_uri(config.source)
            live = spec.scheme in LIVE_SCHEMES
            self._prepare_bundled_clip(spec)
            self.source = open_source(config.source)
            self._closers.append(self.source.close)
            if self.source.notice:
                notify(self.source.notice)
            self.indexed = isinstance(self.source, IndexedSource)
            if config.preload:
                if not self.indexed:
                    raise StreamConfigError("preload", f"{{setting}}: {config.source} is not a replay with random "
                                            "access (datasets, recordings, the bundled clip); it cannot be preloaded")
                t = time.perf_counter()
                shown = [0]

                def progress(k: int, n: int) -> None:   # a line every 10 % of a long preload
                    if n >= 1000 and 10 * k // n > shown[0]:
                        shown[0] = 10 * k // n
                        notify(f"preloading {config.source}: {k} of {n} frames")

                self.source = PreloadedSource(self.source, progress=progress)
                self._closers[-1] = self.source.close
                notify(f"preloaded {len(self.source)} frames ({self.source.nbytes / 2**20:.0f} MB) "
                       f"in {time.perf_counter() - t:.1f} s")
            self.fps = self.source.fps or FALLBACK_FPS
            if not self.source.fps:
                notify(f"{config.source}: no recorded frame rate; assuming {FALLBACK_FPS:g} fps")
            # Pace replays ourselves, unless the source already keeps its recorded timing.
            self.paced = not (config.fast or live or self.source.paced)
            self.realtime = not config.fast or live
            self.budgets = Budgets(config.budget_ms or 1e3 / self.fps, dict(config.stage_budget_ms))
            if self.source.live:   # a camera: its reconnects go on the stream
                self.source.on_status = self._on_device_status
                self._on_device_status(self.source.status)
            #: the hand in view: --hand, else the source's, else DEFAULT_HAND
            from hhpe.pipeline.estimator import ModelSet, create_estimator
            from hhpe.pipeline.mirror import hand_in_view
            from hhpe.pipeline.rerun_sink import open_rerun
            from hhpe.pipeline.zmq_sink import ZmqPublisher

            self.hand = hand_in_view(self.source, config.hand)
            # The variant is chosen once the source is open: a missing camera stays a one-line error.
            self.variant, notice = choose_variant(config.variant, config.models)
            if notice:
                notify(notice)
            self.estimator = create_estimator(self.variant, self._models or ModelSet(config.models), hand=self.hand)
            self.takes_deadline = "deadline" in inspect.signature(self.estimator).parameters
            self.publisher = ZmqPublisher(config.zmq_bind, insecure=config.zmq_insecure,
                                          curve_secret_key=config.zmq_curve_key)
            self._closers.append(self.publisher.close)
            with warnings.catch_warnings(record=True) as caught:   # "no viewer there": one line for the user
                warnings.simplefilter("always", RuntimeWarning)
                self.rerun = open_rerun(config.rerun, depth_every=config.rerun_depth_every)
            for w in caught:
                notify(str(w.message))
            if self.rerun is not None:
                self._closers.append(self.rerun.close)
                notify(self.rerun.describe())
        except BaseException:
            self.close()
            raise
        self.stats = StreamStats(self.budgets)
        self.slot = LatestFrameSlot(lossless=not self.realtime)
        self.smoother = OneEuroFilter(config.smooth) if config.smooth is not None else None
        self.rerun_worker = None if self.rerun is None else RerunWorker(
            self.rerun, lossless=not self.realtime, stats=self.stats, budget_ms=self.budgets.total_ms,
            cube_mm=self.estimator.locator.config.cube_mm)
        # --fast on frames held in memory: one thread reads (a lookup) and estimates, with no hand-off
        # between two threads (whose wake-ups and GIL hand-overs the estimator would pay for).
        self.one_thread = not self.realtime and isinstance(self.source, PreloadedSource)
        self._spin_s = config.spin_ms / 1e3 if self.realtime else 0.0
        self._next_due_s: float | None = None   # when the next real-time frame should come
        self._producer = threading.Thread(target=self._guard, args=(self._produce,), name="hhpe-producer",
                                          daemon=True)
        self._consumer = threading.Thread(target=self._guard, args=(self._consume,), name="hhpe-estimator",
                                          daemon=True)

    # -- a first run --------------------------------------------------------------------------
    def _tell_first_run(self, what: str) -> None:
        """The one line a first run prints (once): what it does, and that it happens once."""
        if not self._first_run_told:
            self._first_run_told = True
            self.notify(f"first run: {what}: a one-time cost, later runs start in seconds")

    def _compiling(self, variant: str, also: str = ""):
        """``watch_compiles`` that tells the user (once) when a kernel of ``variant`` compiles."""
        from hhpe.models._numba import cache_location, watch_compiles

        return watch_compiles(on_first=lambda kernel: self._tell_first_run(
            f"compiling the numba kernels of {variant}{also} (cached in {cache_location()})"))

    def _prepare_bundled_clip(self, spec: Any) -> None:
        """``replay:nyu`` without a dataset plays hhpe's bundled clip, rendered on first use: a
        child process renders it while this one compiles the estimator's kernels (two cores, half
        the wait), and the stream then follows the rendering from its first frames; closing the
        stream waits for the rest of the clip (docs/benchmarks.md, "Cold start")."""
        if spec.scheme != "replay:nyu":
            return   # (importing the NYU reader costs a camera's one-line error a quarter second)
        from hhpe.replay.nyu import plays_bundled_clip

        if not plays_bundled_clip(spec):
            return
        from hhpe.replay.bundled import cache_root, start_rendering

        child = start_rendering()
        if child is None:
            return
        try:
            from hhpe.pipeline.estimator import ModelSet, create_estimator
            from hhpe.pipeline.warmup import warm_up

            variant, _ = choose_variant(self.config.variant, self.config.models)
            self._models = ModelSet(self.config.models)
            clip = f"hhpe's bundled clip into {cache_root()}"
            with self._compiling(variant, also=f" while a second process renders {clip}"):
                warm_up(create_estimator(variant, self._models, hand=self._models.hand))
            self._tell_first_run(f"rendering {clip}")
            self._closers.append(child.wait)   # closed last: the clip is whole for the next run
        except BaseException:
            child.send_signal(signal.SIGINT)   # it removes its half-rendered folder
            child.wait()
            raise

    # -- lifecycle ------------------------------------------------------------------------------
    def close(self) -> None:
        """Close the sinks and the source (ZeroMQ lingers at most 200 ms, Rerun flushes at most 2 s).
        Idempotent."""
        while self._closers:
            self._closers.pop()()

    def request_stop(self) -> None:
        """Stop soon (Ctrl-C, SIGTERM): the frame being estimated is published, the one waiting
        is dropped (``shutdown``), a camera wait ends. Safe from a signal handler."""
        if not self.stop_event.is_set():
            self.end_reason = "interrupted"
            self.stop_event.set()
            if not self.indexed:   # a camera or a depthai replay: ends a wait inside the source
                try:
                    self.source.close()
                except HhpeError:
                    pass

    @property
    def error(self) -> BaseException | None:
        """What ended the run early (a source that failed mid-way, a bug), else None."""
        return self._error

    def start(self) -> None:
        """Warm up the estimator, wait for a subscriber if asked, start both threads."""
        self._warm_up()
        if self.config.wait_subscriber_s > 0:
            end = time.monotonic() + self.config.wait_subscriber_s
            while not self.publisher.wait_for_subscriber(min(0.25, max(end - time.monotonic(), 0.0))):
                if self.stop_event.is_set():
                    break
                if time.monotonic() >= end:
                    self.notify(f"no subscriber within {self.config.wait_subscriber_s:g} s; streaming anyway")
                    break
        self._consumer.start()
        if not self.one_thread:
            self._producer.start()

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the run to finish; True when it has (or never started)."""
        end = time.monotonic() + timeout_s
        for thread in (self._consumer, self._producer):
            if thread.ident is not None:
                thread.join(max(end - time.monotonic(), 0.0))
        return not (self._consumer.is_alive() or self._producer.is_alive())

    def finish(self, timeout_s: float = 5.0) -> None:
        """Stop the threads (bounded), close everything, publish the end on ZeroMQ."""
        if self.stop_event.is_set() and not self.indexed:
            try:  # a thread waiting inside a camera's queue returns once the source closes
                self.source.close()
            except HhpeError:
                pass
        if not self.wait(timeout_s) and self._consumer.is_alive():
            # ZeroMQ and Rerun belong to the estimator thread: never closed under its feet. It is a
            # daemon thread, so the process still exits.
            self.notify(f"the estimator thread did not stop within {timeout_s:g} s; leaving its sinks open")
            self._closers = [c for c in self._closers if c == self.source.close]
        else:
            if not self.publisher.closed:
                self.publisher.publish_status(state="ended",
                                              message=f"hhpe-stream: {self.end_reason.replace('_', ' ')}")
            if self.rerun_worker is not None and not self.rerun_worker.close(timeout_s):
                self.notify(f"Rerun did not finish logging within {timeout_s:g} s; leaving it open")
                self._closers = [c for c in self._closers if c != self.rerun.close]
        self.close()

    def summary(self) -> dict[str, Any]:
        s = self.stats.summary()
        c = self.config
        return {"source": c.source, "variant": self.variant, "hand": self.hand, "fast": c.fast, "loop": c.loop,
                "smooth": None if c.smooth is None else c.smooth.__dict__, "end": self.end_reason,
                "zmq_endpoint": self.publisher.endpoint,
                "rerun": None if self.rerun is None else {"target": self.rerun.describe(),
                                                          "frames_logged": self.rerun.frames_logged,
                                                          "frames_skipped": self.rerun_worker.frames_skipped},
                "source_fps": self.fps, "budget_total_ms": round(self.budgets.total_ms, 3),
                "handoff_max_waiting": self.slot.max_waiting, **s}

    # -- threads --------------------------------------------------------------------------------
    def _guard(self, loop: Callable[[], None]) -> None:
        try:
            loop()
        except BaseException as e:   # reported by the caller's thread, once
            if self._error is None:
                self._error = e
                self.end_reason = "error"
            self.stop_event.set()
            self.slot.close()

    def _warm_up(self) -> None:
        """Untimed estimates before the clock starts: on a drawn hand (``hhpe.pipeline.warmup``:
        every kernel compiles, or loads from numba's cache, now), then on a replay's first frame."""
        from hhpe.pipeline.warmup import warm_up

        with self._compiling(self.variant):
            warm_up(self.estimator)
            if not (self.indexed and len(self.source)):
                return
            try:
                f = self.source[0]
            except (DatasetFormatError, DatasetNotFoundError):
                return
            try:
                self.estimator(f.depth_mm, f.intrinsics)
            except HhpeError:   # a frame the estimator refuses: the stream counts it when its turn comes
                pass

    def _frames(self) -> Iterator[Frame | _Unreadable]:
        """Frames of the source, again and again with ``loop``; unreadable ones as markers."""
        while True:
            n = 0
            if self.indexed:
                for i in range(len(self.source)):
                    try:
                        frame = self.source.read(i)
                    except (DatasetFormatError, DatasetNotFoundError) as e:
                        yield _Unreadable(i, str(e))
                    else:
                        yield frame
                    n += 1
            else:
                for frame in self.source:
                    yield frame
                    n += 1
            if not self.config.loop or n == 0 or self.stop_event.is_set():
                return

    def _produce(self, hand_over: Callable[[Arrival], None] | None = None) -> None:
        """Read the source, paced or not, and ``hand_over`` each frame (default: into the slot)."""
        hand_over = hand_over or self._put
        stop = self.stop_event
        limit = self.config.frames
        period_s = 1.0 / self.fps
        t_ref = c_ref = last_c = None   # pacing: perf_counter and capture_ns of the clock's reference
        t_target = 0.0
        read_s = 0.0                     # moving average of the time a read takes
        count = 0
        frames = self._frames()
        try:
            while not stop.is_set():
                if self.paced and t_ref is not None:
                    # Read just in time for the next frame's turn, as a camera would deliver it:
                    # reading early would compete with the estimator for the CPU (and the GIL).
                    lead = t_target + period_s - 1.5 * read_s - 1e-3 - time.perf_counter()
                    if lead > 0 and stop.wait(lead):
                        break
                t_read = time.perf_counter()
                item = next(frames, None)
                if item is None or stop.is_set():
                    break
                read_s = 0.9 * read_s + 0.1 * (time.perf_counter() - t_read) if count else time.perf_counter() - t_read
                read_ms = (time.perf_counter() - t_read) * 1e3
                self.stats.frame_in()
                count += 1
                if isinstance(item, _Unreadable):
                    self.stats.drop("unreadable")
                    if self.stats.warnings["unreadable"] < 3:
                        self.notify(f"dropped unreadable frame {item.index}: {item.error}")
                    self.stats.warnings["unreadable"] += 1
                else:
                    if self.paced:
                        c = item.capture_ns
                        if t_ref is None or last_c is None or c <= last_c:   # start, or a loop wrap
                            t_ref = time.perf_counter() if t_ref is None else t_target + period_s
                            c_ref = c
                        t_target = t_ref + (c - c_ref) / 1e9
                        last_c = c
                        delay = t_target - time.perf_counter()
                        if delay > 0 and stop.wait(delay):
                            self.stats.drop("shutdown")
                            break
                    hand_over(Arrival(item, time.perf_counter(), read_ms))
                if limit is not None and count >= limit:
                    self.end_reason = "frame_limit"
                    break
        finally:
            self.slot.close()

    def _put(self, arrival: Arrival) -> None:
        old = self.slot.put(arrival, self.stop_event)
        if old is arrival:
            self.stats.drop("shutdown")
        elif old is not None:
            self.stats.drop("superseded")
        time.sleep(0)   # let the estimator thread have the GIL now, not a switch interval later

    def _on_device_status(self, status: Any) -> None:
        """From the producer thread (a camera's reconnects): published by the estimator thread."""
        with self._status_lock:
            self._status_messages.append((status.state, status.message))

    def _flush_status(self) -> None:
        with self._status_lock:
            pending, self._status_messages = self._status_messages, []
        for state, message in pending:
            self.publisher.publish_status(state=state, message=message)
            if self.rerun_worker is not None:
                self.rerun_worker.message(message, "INFO" if state == "streaming" else "WARN")

    def _consume(self) -> None:
        if self.one_thread:
            def inline(arrival: Arrival) -> None:
                self._flush_status()
                self._take(arrival)

            self._produce(inline)
            self._flush_status()
        else:
            self.slot.serve(self._take, self._between)

    def _between(self) -> None:
        """Before the estimator thread waits for a frame: device statuses, then, in real time,
        awake from ``spin_ms`` before the next frame is due until it comes (at most as long again
        after it was due); asleep before that."""
        self._flush_status()
        due = self._next_due_s
        if not self._spin_s or due is None or self.slot.waiting:
            return
        self._next_due_s = None   # once per frame: a frame that is later still is waited for asleep

        def ready() -> bool:
            return self.slot.waiting or self.stop_event.is_set()

        awake = stay_awake(due - self._spin_s, due + self._spin_s, ready=ready, sleep=self.slot.wait_item)
        self.stats.spun(awake, awake > 0 and self.slot.waiting)

    def _take(self, arrival: Arrival) -> None:
        if self.stop_event.is_set() and self.end_reason == "interrupted":
            self.stats.drop("shutdown")
        else:
            self._process(arrival)

    def _estimate(self, depth: np.ndarray, k: Intrinsics, arrival: Arrival) -> Any:
        if self.takes_deadline:
            return self.estimator(depth, k, deadline=self.budgets.deadline_s(arrival.handed_over_s))
        return self.estimator(depth, k)

    def _process(self, arrival: Arrival) -> None:
        t0 = time.perf_counter()
        if self._spin_s:
            self._next_due_s = arrival.handed_over_s + 1.0 / self.fps
        frame = arrival.frame
        budget = self.budgets.total_ms
        wait_ms = (t0 - arrival.handed_over_s) * 1e3
        if self.realtime and wait_ms > budget:
            self.stats.drop("stale")
            return
        lat: dict[str, float] = {"wait": wait_ms}
        depth, k = frame.depth_mm, frame.intrinsics
        try:
            est = self._estimate(depth, k, arrival)
        except HhpeError as e:
            self.stats.drop("estimator")
            if self.stats.warnings["estimator"] < 3:
                self.notify(f"frame {frame.index}: the estimator refused it ({e})")
            self.stats.warnings["estimator"] += 1
            return
        for stage, ms in est.latency_ms.items():
            lat["estimate" if stage == "total" else stage] = ms
        status = est.status
        has_joints = status in ("ok", "degraded")
        joints = est.joints_mm
        centre = est.centre_mm
        raw = None
        if self.smoother is not None:
            t = time.perf_counter()
            if has_joints:
                raw = joints
                joints = self.smoother(joints, frame.capture_ns / 1e9)
            else:
                self.smoother.reset()
            lat["smooth"] = (time.perf_counter() - t) * 1e3
        truth = frame.joints_mm
        error = mean_joint_error(joints, truth) if truth is not None and has_joints else None
        raw_error = mean_joint_error(raw, truth) if truth is not None and raw is not None else None
        degraded = list(est.degraded)
        energy = tuple(est.pso_energy)
        lat["total"] = (time.perf_counter() - arrival.handed_over_s) * 1e3
        if lat["total"] > budget:
            degraded.append("over_budget")
            if status == "ok":
                status = "degraded"
        header: dict[str, Any] = {
            "frame_index": int(frame.index), "capture_ns": int(frame.capture_ns), "status": status,
            "source": self.config.source, "variant": est.variant or self.variant, "hand": self.hand,
            "latency_ms": {s: round(ms, 4) for s, ms in lat.items()},
        }
        if error is not None:
            header["error_mm"] = round(error, 3)
        if degraded:
            header["degraded"] = degraded
        if status == "no_pose" and est.reason:
            header["reason"] = est.reason[:500]
        if energy:   # per layer, in the order the estimator gives them; non-finite ones left out
            header["pso_energy"] = {f"layer{i}": float(e) for i, e in enumerate(energy) if math.isfinite(e)}
        t = time.perf_counter()
        sent = self.publisher.publish(header, joints, raw_joints_mm=raw)
        lat["publish"] = (time.perf_counter() - t) * 1e3
        lat["read"] = arrival.read_ms
        if not sent:
            self.stats.drop("sink_full")
        if self.rerun_worker is not None:
            self.rerun_worker.log(_RerunItem(frame, joints if has_joints else None, centre if has_joints else None,
                                             status, header["latency_ms"], header.get("pso_energy"), error),
                                  self.stop_event)
        self.stats.add_latency(lat)
        if sent:
            self.stats.published_one(status, degraded, error, raw_error)


def run_stream(stream: Stream, *, on_tick: Callable[[StreamStats], None] | None = None,
               tick_s: float = 0.5) -> dict[str, Any]:
    """Start ``stream``, wait for its end (end of source, ``frames``, :meth:`Stream.request_stop`),
    calling ``on_tick`` every ``tick_s``; finish it and return the summary. What ended a run early
    is ``stream.error`` (not raised here); a KeyboardInterrupt while waiting stops the run cleanly
    and is raised again."""
    try:
        stream.start()
        while not stream.wait(tick_s):
            if on_tick is not None:
                on_tick(stream.stats)
    except BaseException:
        stream.request_stop()
        raise
    finally:
        stream.finish()
    return stream.summary()
