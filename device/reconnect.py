"""What every live camera source shares: typed errors, the reconnect policy, device statuses, and
:class:`ReconnectingSource`, the loop that reads a device session and reopens it after an unplug.

A camera module (``hhpe.device.oak``, ``hhpe.device.realsense``) subclasses
:class:`ReconnectingSource` and supplies four things: how to check that its device is present
(raising :class:`DeviceNotFoundError`), how to open a session (an object with ``get(timeout_s)``
that returns the next device message or raises :class:`DeviceGone`, ``close()`` and a
JSON-serialisable ``device_info``), how to turn a message into a :class:`Frame`, and a label for
status lines. The loop, the backoff and the statuses are here, once.
"""

from __future__ import annotations

import abc
import threading
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, Protocol

from hhpe.replay.errors import SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.sources import Source, SourceSpec

#: Statuses a ReconnectingSource keeps in ``status_history``.
STATUS_HISTORY = 256


class DeviceNotFoundError(SourceError):
    """No camera is connected (or not the one asked for), or its SDK is not installed."""


class DeviceLostError(SourceError):
    """The camera went away and did not come back within the reconnect policy."""


class DeviceGone(Exception):
    """Raised by a session's ``get`` when the device stops delivering (internal to the device sources)."""


@dataclass(frozen=True)
class ReconnectPolicy:
    """Exponential backoff between reconnect attempts.

    Attempt ``k`` (from 1) waits ``min(initial_delay_s * factor**(k-1), max_delay_s)`` seconds
    first; after ``max_attempts`` failed attempts (None: never) the source gives up.
    """

    initial_delay_s: float = 0.5
    factor: float = 2.0
    max_delay_s: float = 5.0
    max_attempts: int | None = 30

    def __post_init__(self) -> None:
        if self.initial_delay_s < 0 or self.max_delay_s < 0 or self.factor < 1:
            raise ValueError(f"bad reconnect policy {self}: delays must be >= 0 and factor >= 1")
        if self.max_attempts is not None and self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1 or None, got {self.max_attempts}")

    def delay_s(self, attempt: int) -> float:
        """Seconds to wait before attempt ``attempt`` (1-based)."""
        if attempt < 1:
            raise ValueError(f"attempts count from 1, got {attempt}")
        # Bounded exponent: a policy that runs forever must not overflow the float.
        return min(self.initial_delay_s * self.factor ** min(attempt - 1, 64), self.max_delay_s)


#: The policy a camera source uses unless told otherwise.
DEFAULT_RECONNECT = ReconnectPolicy()

DeviceState = Literal["connecting", "streaming", "reconnecting", "lost", "closed"]


@dataclass(frozen=True)
class DeviceStatus:
    """Where the device connection stands, for the stream to publish.

    ``attempt`` and ``retry_in_s`` are set while reconnecting; ``message`` is one line.
    """

    state: DeviceState
    message: str
    device_id: str | None = None
    attempt: int = 0
    retry_in_s: float | None = None


@dataclass(frozen=True)
class DeviceDescription:
    """One camera as its SDK lists it."""

    device_id: str
    name: str = ""
    state: str = ""
    protocol: str = ""
    platform: str = ""


#: The URI options of :func:`policy_from_spec`, which every camera source takes.
RECONNECT_OPTIONS = frozenset({"attempts", "backoff", "max_backoff"})


def float_option(spec: SourceSpec, key: str, default: float, *, minimum: float) -> float:
    """A numeric URI option (``default`` when absent); raises ``SourceError`` if malformed or < ``minimum``."""
    raw = spec.option(key)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        raise SourceError(f"{spec.uri}: option {key}={raw!r} is not a number") from None
    if not value >= minimum:
        raise SourceError(f"{spec.uri}: option {key} must be >= {minimum:g}, got {raw}")
    return value


def policy_from_spec(spec: SourceSpec) -> ReconnectPolicy:
    """The reconnect policy of a camera URI: ``attempts`` (before giving up, default 30; 0 = forever),
    ``backoff`` (first delay, s, default 0.5), ``max_backoff`` (s, default 5).

    Raises ``SourceError`` for malformed values.
    """
    attempts = spec.int_option("attempts", 30)
    if attempts < 0:
        raise SourceError(f"{spec.uri}: attempts must be >= 0 (0 = forever), got {attempts}")
    return ReconnectPolicy(initial_delay_s=float_option(spec, "backoff", 0.5, minimum=0.0),
                           max_delay_s=float_option(spec, "max_backoff", 5.0, minimum=0.0),
                           max_attempts=attempts or None)


def session_file(path: Path, session: int) -> Path:
    """Where a device's own recording of session ``session`` (0 = the first) goes, given the first's
    ``path``: ``NAME.EXT``, then ``NAME.1.EXT``, ``NAME.2.EXT``... after each reconnect (a new session
    must not overwrite what the SDK recorded before the unplug)."""
    return path if session == 0 else path.with_suffix(f".{session}{path.suffix}")


class DeviceSession(Protocol):
    """An open device: ``get`` returns the next message or raises :class:`DeviceGone`."""

    device_info: dict

    def get(self, timeout_s: float) -> Any: ...

    def close(self) -> None: ...


class ReconnectingSource(Source):
    """Frames from a device session, reopened with backoff after an unplug (see the module docstring).

    Subclasses set their own attributes (``_find`` among them: the devices their SDK sees now),
    then call ``super().__init__``, which checks that the device is present and opens the first
    session. Their class attributes name the camera in statuses and errors: ``kind`` ("OAK"),
    ``kind_long`` ("OAK device"), ``id_name`` ("id") and ``connect_hint``.

    Attributes:
        status: the latest :class:`DeviceStatus`.
        device_info: what the open session says about the device (JSON-serialisable).
        reconnects: how many times the device came back.
        on_status: called with every :class:`DeviceStatus` (from the iterating thread).
    """

    def __init__(self, device_id: str | None, *, reconnect: ReconnectPolicy, frame_timeout_s: float,
                 first_frame_timeout_s: float, on_status: Callable[[DeviceStatus], None] | None = None) -> None:
        self.device_id = device_id
        self.policy = reconnect
        self.frame_timeout_s = frame_timeout_s
        self.first_frame_timeout_s = first_frame_timeout_s
        self.live = True
        self.on_status = on_status
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sessions = 0
        self._session: DeviceSession | None = None
        self._history: deque[DeviceStatus] = deque(maxlen=STATUS_HISTORY)
        self.reconnects = 0
        self.status = DeviceStatus("connecting", f"{self._label()} opening", device_id)
        self._check_present()
        self.device_info = self._open_session().device_info
        self._set_status(DeviceStatus("streaming", f"{self._label()} streaming", self.device_id))

    kind: ClassVar[str] = "camera"
    kind_long: ClassVar[str] = "camera"
    id_name: ClassVar[str] = "id"
    connect_hint: ClassVar[str] = "connect one"
    _find: Callable[[], list[DeviceDescription]]

    def _label(self) -> str:
        """The device in a status line, e.g. ``"OAK 1444..."``."""
        return f"{self.kind} {self.device_id}" if self.device_id else self.kind

    def _check_present(self) -> None:
        """Raise :class:`DeviceNotFoundError` unless the device can be opened now (quickly):
        none found, or none with the id asked for (the error lists those found)."""
        devices = self._find()
        if not devices:
            raise DeviceNotFoundError(f"{self.name}: no {self.kind_long} found ({self.connect_hint}; on Linux "
                                      f"check the udev rules)")
        if self.device_id and self.device_id not in {d.device_id for d in devices}:
            raise DeviceNotFoundError(f"{self.name}: no {self.kind} with {self.id_name} {self.device_id}; found "
                                      f"{', '.join(d.device_id for d in devices)}")

    # -- what a camera supplies ------------------------------------------------------------------

    @abc.abstractmethod
    def _start_session(self) -> DeviceSession:
        """Open the device; raise ``SourceError`` when its SDK cannot."""

    @abc.abstractmethod
    def _frame(self, session: DeviceSession, msg: Any, index: int) -> Frame:
        """Our :class:`Frame` from a message of ``session``; raise ``SourceError`` for a bad one."""

    # -- the loop ----------------------------------------------------------------------------------

    @property
    def status_history(self) -> list[DeviceStatus]:
        """The last ``STATUS_HISTORY`` statuses reported, oldest first."""
        return list(self._history)

    def _open_session(self) -> DeviceSession:
        """Open a session and make it current; DeviceGone if the source was closed meanwhile."""
        session = self._start_session()
        self._sessions += 1
        with self._lock:
            closed = self._stop.is_set()
            if not closed:
                self._session = session
        if closed:
            session.close()
            raise DeviceGone("closed")
        return session

    def _set_status(self, status: DeviceStatus) -> None:
        self.status = status
        self._history.append(status)
        if self.on_status is not None:
            self.on_status(status)

    def _reconnect(self, reason: str) -> bool:
        """Open a new session after a loss; False when the source was closed meanwhile.

        Raises DeviceLostError when the policy's attempts run out.
        """
        attempt = 0
        last_error = reason
        while True:
            attempt += 1
            if self.policy.max_attempts is not None and attempt > self.policy.max_attempts:
                msg = (f"{self._label()} lost ({reason}) and not back after {self.policy.max_attempts} "
                       f"attempts (last: {last_error})")
                self._set_status(DeviceStatus("lost", msg, self.device_id, attempt - 1))
                raise DeviceLostError(f"{self.name}: {msg}")
            delay = self.policy.delay_s(attempt)
            self._set_status(DeviceStatus("reconnecting", f"{self._label()} lost ({reason}); attempt {attempt} "
                                          f"in {delay:g} s", self.device_id, attempt, delay))
            if self._stop.wait(delay):
                return False
            try:
                self._check_present()
                session = self._open_session()
            except DeviceGone:
                return False
            except SourceError as e:  # DeviceNotFoundError included: not back yet
                last_error = str(e)
                continue
            self.reconnects += 1
            self.device_info = session.device_info
            self._set_status(DeviceStatus("streaming", f"{self._label()} back after {attempt} attempt"
                                          f"{'s' if attempt > 1 else ''}", self.device_id, attempt))
            return True

    def __iter__(self) -> Iterator[Frame]:
        """Frames until :meth:`close`; raises :class:`DeviceLostError` if the device does not come back."""
        index = 0
        fresh: DeviceSession | None = None   # the last session that delivered a frame
        while not self._stop.is_set():
            session = self._session
            if session is None:
                return
            timeout = self.frame_timeout_s if session is fresh else self.first_frame_timeout_s
            try:
                msg = session.get(timeout)
            except DeviceGone as e:
                if self._stop.is_set():
                    return
                with self._lock:
                    if self._session is session:
                        self._session = None
                session.close()
                if not self._reconnect(str(e)):
                    return
                continue
            fresh = session
            yield self._frame(session, msg, index)
            index += 1

    def close(self) -> None:
        """Stop the device; an iteration in another thread ends. Idempotent."""
        with self._lock:
            first = not self._stop.is_set()
            self._stop.set()
            session, self._session = self._session, None
        if session is not None:
            session.close()
        if first:
            self._set_status(DeviceStatus("closed", f"{self._label()} closed", self.device_id))
