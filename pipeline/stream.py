"""The stream: source → producer thread → latest-frame hand-off → estimator thread → sinks.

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
- **estimator** thread: takes the newest frame, estimates, smooths, builds one
  :class:`~hhpe.pipeline.sinks.PoseMessage` and hands it to every sink in order
  (:func:`~hhpe.pipeline.sinks.build_sinks`: the eval sink, ZeroMQ, whose socket belongs to this
  thread, and Rerun, which logs from a **rerun** thread of its own,
  :class:`~hhpe.pipeline.rerun_worker.RerunWorker`), then to the sinks given to :class:`Stream`.

The pieces live in their own modules: :mod:`~hhpe.pipeline.config` (``StreamConfig``),
:mod:`~hhpe.pipeline.budgets`, :mod:`~hhpe.pipeline.slot` (the hand-off),
:mod:`~hhpe.pipeline.stats`, :mod:`~hhpe.pipeline.sinks` (the protocol and the message),
:mod:`~hhpe.pipeline.first_run`; this module is the runner.

Every frame read is accounted for: ``frames_in = published + sum(dropped.values())``. Drop reasons:

    superseded   a newer frame arrived before the estimator took this one (real time only)
    stale        it had waited longer than the whole end-to-end budget when the estimator
                 became free (real time only): it could not be published in time
    unreadable   the source could not read it (a corrupt or missing file: a typed error, counted)
    estimator    the estimator refused it with a typed error
    sink_full    a sink refused the message (ZeroMQ: a transport pushing back)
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

import math
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.pipeline.budgets import STAGE_SHARES, Budgets
from hhpe.pipeline.config import (
    DEFAULT_VARIANT,
    FALLBACK_FPS,
    FALLBACK_VARIANT,
    HANDS,
    LIVE_SCHEMES,
    StreamConfig,
    StreamConfigError,
    StreamError,
    choose_variant,
)
from hhpe.pipeline.first_run import FirstRun
from hhpe.pipeline.sinks import SUMMARY_KEYS, PoseMessage, Scorer, Sink, SinkContext, build_sinks
from hhpe.pipeline.slot import DEFAULT_SPIN_MS, Arrival, LatestFrameSlot, stay_awake
from hhpe.pipeline.smooth import OneEuroFilter
from hhpe.pipeline.stats import DROP_REASONS, STATUS_NAMES, StreamStats
from hhpe.replay.errors import DatasetFormatError, DatasetNotFoundError, HhpeError
from hhpe.replay.frame import Frame

#: Names other modules and tests import from here (they live in the modules above).
__all__ = ["DEFAULT_SPIN_MS", "DEFAULT_VARIANT", "DROP_REASONS", "FALLBACK_FPS", "FALLBACK_VARIANT", "HANDS",
           "LIVE_SCHEMES", "STAGE_SHARES", "STATUS_NAMES", "Arrival", "Budgets", "LatestFrameSlot", "PoseMessage",
           "Sink", "Stream", "StreamConfig", "StreamConfigError", "StreamError", "StreamStats", "choose_variant",
           "run_stream", "stay_awake"]


@dataclass
class _Unreadable:
    """A frame the source could not read (counted as dropped, reason ``unreadable``)."""

    index: int
    error: str


# -- the runtime ------------------------------------------------------------------------------

class Stream:
    """One run of the stream (see the module docstring). Build it, then :meth:`run` it.

    Opening happens in the constructor, in this order so that a missing camera fails first and
    fast: the source, the estimator (models verified and loaded), the sinks ``config`` asks for
    (:func:`~hhpe.pipeline.sinks.build_sinks`: eval, ZeroMQ, Rerun).

    Args:
        config: what to run.
        notify: called with one-line notices for the user (source notices, Rerun target, ...).
        sinks: more sinks (:class:`~hhpe.pipeline.sinks.Sink`), after those of ``config``: each
            gets every frame's message; the stream closes them with its own.

    Raises:
        HhpeError (and subclasses: SourceError, DeviceNotFoundError, ModelError, ZmqSinkError,
        RerunSinkError, StreamError): anything that cannot be opened; nothing is left open.
    """

    def __init__(self, config: StreamConfig, *, notify: Callable[[str], None] = lambda s: None,
                 sinks: Sequence[Sink] = ()) -> None:
        # The source first, before the estimator's, ZeroMQ's and Rerun's imports (numba, onnxruntime,
        # rerun: most of a second): a camera that is not there says so at once.
        from hhpe.replay.sources import IndexedSource, PreloadedSource, open_source, parse_uri

        self.config = config
        self.notify = notify
        self._closers: list[Callable[[], None]] = []
        self.sinks: list[Sink] = list(sinks)   # the caller's: closed with the stream's, also if it cannot open
        # Sinks (ids) that finish() has dealt with: closed, or left open for a thread still in them.
        self._finished: set[int] = set()
        self.stop_event = threading.Event()
        self._status_lock = threading.Lock()
        self._status_messages: list[tuple[str, str]] = []
        self._error: BaseException | None = None
        self.end_reason = "end_of_source"
        self._summarised = False   # final_summary() has run
        self._first_run = FirstRun(notify)
        try:
            spec = parse_uri(config.source)
            live = spec.scheme in LIVE_SCHEMES
            models = self._first_run.prepare_bundled_clip(   # its ONNX sessions are made once
                spec, config, on_close=self._closers.append)   # (closed last: after the source)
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

            self.hand = hand_in_view(self.source, config.hand)
            # The variant is chosen once the source is open: a missing camera stays a one-line error.
            self.variant, notice = choose_variant(config.variant, config.models)
            if notice:
                notify(notice)
            self._models = models or ModelSet(config.models)
            # A PSO variant whose kernels were never compiled here: they compile in a second
            # process while the interim variant estimates (hhpe.pipeline.warmup).
            from hhpe.pipeline.warmup import interim_for, start_compiling

            self.interim = interim_for(self.variant)
            self.interim_frames = 0
            self._on_interim = self.interim is not None
            self._compiling: subprocess.Popen | None = None
            if self.interim is not None:
                self._compiling = start_compiling(self.variant, config.models, self.hand)
                self._closers.append(self._stop_compiling)
                notify(f"first run: {self.variant}'s PSO kernels compile in a second process (about a minute on two "
                       f"cores, once); until they are ready, poses come from {self.interim}")
            self.estimator = create_estimator(self.interim or self.variant, self._models, hand=self.hand)
            self.stats = StreamStats(self.budgets)
            context = SinkContext(realtime=self.realtime, budget_ms=self.budgets.total_ms,
                                  cube_mm=self.estimator.locator.config.cube_mm, stats=self.stats, notify=notify)
            self.sinks = [*build_sinks(config, context), *self.sinks]
        except BaseException:
            self.close()
            raise
        # The sinks a frame's message goes to, with the latency stage each is timed as; the scorer
        # (the eval sink) fills in the message's error_mm.
        self._publish_to = [(sink, sink.stage) for sink in self.sinks]
        self._scorer = next((sink for sink in self.sinks if isinstance(sink, Scorer)), None)
        self.slot = LatestFrameSlot(lossless=not self.realtime)
        self.smoother = OneEuroFilter(config.smooth) if config.smooth is not None else None
        # --fast on frames held in memory: one thread reads (a lookup) and estimates, with no hand-off
        # between two threads (whose wake-ups and GIL hand-overs the estimator would pay for).
        self.one_thread = not self.realtime and isinstance(self.source, PreloadedSource)
        self._spin_s = config.spin_ms / 1e3 if self.realtime else 0.0
        self._next_due_s: float | None = None   # when the next real-time frame should come
        self._producer = threading.Thread(target=self._guard, args=(self._produce,), name="hhpe-producer",
                                          daemon=True)
        self._consumer = threading.Thread(target=self._guard, args=(self._consume,), name="hhpe-estimator",
                                          daemon=True)

    # -- lifecycle ------------------------------------------------------------------------------
    def close(self) -> None:
        """Close the sinks (last first; not those :meth:`finish` closed or left open) and the
        source (ZeroMQ lingers at most 200 ms, Rerun flushes at most 2 s). Idempotent."""
        while self.sinks:
            sink = self.sinks.pop()
            if id(sink) not in self._finished:
                sink.close()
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
        """Warm up the estimator, start the sinks (wait for a subscriber if asked), start both threads."""
        self._warm_up()
        for sink in self.sinks:   # a ZeroMQ sink waits for a subscriber when asked to
            sink.start(self.stop_event)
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
        """Stop the threads (bounded), finish every sink (ZeroMQ publishes the end), close everything."""
        if self.stop_event.is_set() and not self.indexed:
            try:  # a thread waiting inside a camera's queue returns once the source closes
                self.source.close()
            except HhpeError:
                pass
        if not self.wait(timeout_s) and self._consumer.is_alive():
            # The sinks belong to the estimator thread: never closed under its feet. It is a
            # daemon thread, so the process still exits.
            self.notify(f"the estimator thread did not stop within {timeout_s:g} s; leaving its sinks open")
            self._finished.update(id(sink) for sink in self.sinks)
        else:
            end = f"hhpe-stream: {self.end_reason.replace('_', ' ')}"
            for sink in self.sinks:
                self._finished.add(id(sink))
                if not sink.finish(end, timeout_s):
                    self.notify(f"{sink.name} did not finish within {timeout_s:g} s; leaving it open")
        self.close()

    def summary(self) -> dict[str, Any]:
        """The run's summary: its settings, what each sink reports (the built-in sinks' keys, None
        where one is off, then the stream's statistics, then any other sink's keys)."""
        parts: dict[str, Any] = {}
        for sink in self._publish_to_sinks():
            parts.update(sink.summary())
        c = self.config
        interim = ({} if self.interim is None else
                   {"interim_variant": self.interim, "interim_frames": self.interim_frames})
        return {"source": c.source, "variant": self.variant, **interim, "hand": self.hand, "fast": c.fast,
                "loop": c.loop,
                "smooth": None if c.smooth is None else c.smooth.__dict__, "end": self.end_reason,
                **{key: parts.pop(key, None) for key in SUMMARY_KEYS},
                "source_fps": self.fps, "budget_total_ms": round(self.budgets.total_ms, 3),
                "handoff_max_waiting": self.slot.max_waiting, **self.stats.summary(), **parts}

    def final_summary(self) -> dict[str, Any]:
        """:meth:`summary`, handed once to every sink's ``final_summary`` (a summary writer
        writes it) after the run; the first error of a sink that could not keep it is raised once
        all have had it."""
        summary = self.summary()
        if self._summarised:
            return summary
        self._summarised = True
        error: HhpeError | None = None
        for sink in self._publish_to_sinks():
            try:
                sink.final_summary(summary)
            except HhpeError as e:
                error = error or e
        if error is not None:
            raise error
        return summary

    def _publish_to_sinks(self) -> list[Sink]:
        """Every sink, also once :meth:`close` has emptied ``sinks``."""
        return [sink for sink, _ in self._publish_to]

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
        from hhpe.pipeline.warmup import mark_compiled, warm_up

        running = self.interim or self.variant
        with self._first_run.compiling(running):
            warm_up(self.estimator)
            mark_compiled(running)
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
            for sink, _ in self._publish_to:
                sink.status(state, message)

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

    def _stop_compiling(self) -> None:
        """At close: a second process still compiling goes on by itself (for the next run)."""
        if self._compiling is not None:
            if self._compiling.poll() is None:
                self.notify(f"{self.variant}'s PSO kernels go on compiling in a second process (pid "
                            f"{self._compiling.pid}) for the next run")
            self._compiling = None

    def _adopt_compiled(self) -> None:
        """Between frames: once the variant asked for is compiled (the second process is done and
        the marker is there), load its kernels from the cache and estimate with it from this
        frame on. A second process that found another one compiling exits at once: the marker
        is then looked for every 30 frames."""
        from hhpe.pipeline.estimator import create_estimator
        from hhpe.pipeline.warmup import compiled_marker, compiling_log, warm_up

        rc = self._compiling.poll()
        if rc is None:
            return
        if rc != 0:
            self._compiling = None
            self.notify(f"compiling {self.variant}'s kernels failed (exit {rc}; its messages: {compiling_log()}); "
                        f"staying with {self.interim}")
            return
        if not compiled_marker().is_file():
            return
        self._compiling = None
        estimator = create_estimator(self.variant, self._models, hand=self.hand)
        warm_up(estimator)
        self.estimator = estimator
        self._on_interim = False
        self.notify(f"{self.variant}'s kernels are compiled: its poses from here on (the "
                    f"{self.interim_frames} frames before came from {self.interim})")

    def _estimate(self, depth: np.ndarray, k: Intrinsics, arrival: Arrival) -> Any:
        if self._compiling is not None:
            self._adopt_compiled()
        if self._on_interim:
            self.interim_frames += 1
        # Every estimator takes a deadline (hhpe.pipeline.estimator.Estimator.__call__).
        return self.estimator(depth, k, deadline=self.budgets.deadline_s(arrival.handed_over_s))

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
        error = self._scorer.error_mm(frame, joints) if self._scorer is not None and has_joints else None
        degraded = est.degraded
        lat["total"] = (time.perf_counter() - arrival.handed_over_s) * 1e3
        if lat["total"] > budget:
            degraded = (*degraded, "over_budget")
            if status == "ok":
                status = "degraded"
        energy = est.pso_energy   # per layer, in the order the estimator gives them; non-finite ones left out
        msg = PoseMessage(
            frame=frame, status=status, joints_mm=joints, raw_joints_mm=raw, centre_mm=centre if has_joints else None,
            latency_ms={s: round(ms, 4) for s, ms in lat.items()}, source=self.config.source,
            variant=est.variant or self.variant, hand=self.hand, degraded=tuple(degraded),
            reason=est.reason[:500] if status == "no_pose" and est.reason else None,
            pso_energy=({f"layer{i}": float(e) for i, e in enumerate(energy) if math.isfinite(e)}
                        if len(energy) else None),
            error_mm=error)
        sent = True
        for sink, stage in self._publish_to:
            if stage is None:
                sent = sink.publish(msg) and sent
            else:
                t = time.perf_counter()
                sent = sink.publish(msg) and sent
                lat[stage] = (time.perf_counter() - t) * 1e3
        lat["read"] = arrival.read_ms
        if not sent:
            self.stats.drop("sink_full")
        self.stats.add_latency(lat)
        if sent:
            self.stats.published_one(status, msg.degraded)


def run_stream(stream: Stream, *, on_tick: Callable[[StreamStats], None] | None = None,
               tick_s: float = 0.5) -> dict[str, Any]:
    """Start ``stream``, wait for its end (end of source, ``frames``, :meth:`Stream.request_stop`),
    calling ``on_tick`` every ``tick_s``; finish it and return the summary
    (:meth:`Stream.final_summary`: the sinks have had it). What ended a run early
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
    return stream.final_summary()
