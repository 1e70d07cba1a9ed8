"""The hand-off between two threads: room for one frame (:class:`LatestFrameSlot`), and how the
estimator thread stays awake just before a real-time frame is due (:func:`stay_awake`)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from hhpe.replay.frame import Frame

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

