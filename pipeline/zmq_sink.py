"""The ZeroMQ sink: publishes wire-format-v1 messages (``hhpe.pipeline.wire``) on an XPUB socket.

XPUB behaves as PUB for subscribers and also tells us when they subscribe, so a caller can wait
for a subscriber (tests, ``--wait-subscriber``) and count them. A slow or stalled subscriber
never blocks the pipeline: sends are non-blocking, and once a subscriber's queue holds
``sndhwm`` messages ZeroMQ drops further messages for that subscriber (PUB semantics); the
subscriber sees the gap in ``seq``.

Binding is loopback-only unless asked otherwise: a non-loopback ``tcp://`` address (or any other
network transport) needs either CURVE (``curve_secret_key=``: the socket is a CURVE server, every
message is encrypted and only clients that hold the server's public key can complete the
handshake; make a key pair with ``hhpe-keys``) or ``insecure=True``, which warns: plain wire
format v1 has no authentication or encryption. ``ipc://`` and ``inproc://`` are local and always
allowed. CURVE here authenticates the server to its clients; it does not restrict which clients
may subscribe (anyone given the public key can).

Inbound sizes are bounded: the only messages a publisher receives are subscriptions, and ZeroMQ
disconnects a peer that sends a frame over ``MAX_INBOUND_BYTES`` before allocating it.

A publisher belongs to one thread (ZeroMQ sockets are not thread-safe). :class:`ZmqSink` is the
stream's sink around one: it turns each :class:`~hhpe.pipeline.sinks.PoseMessage` into a v1 header
(:func:`pose_header`) and publishes it from the estimator thread.
"""

from __future__ import annotations

import ipaddress
import math
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from hhpe.pipeline.keys import read_key
from hhpe.pipeline.sinks import PoseMessage, Sink
from hhpe.pipeline.wire import TOPIC_JOINTS, encode, encode_status
from hhpe.replay.errors import HhpeError

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5556"
#: Messages queued per subscriber before ZeroMQ drops for it: about one second at 30 fps.
DEFAULT_SNDHWM = 32
#: How long close() may wait to deliver messages still queued, ms.
DEFAULT_LINGER_MS = 200
_LOOPBACK_NAMES = {"localhost", "lo"}
#: Largest frame a publisher accepts from a peer (subscriptions are a byte and a topic), bytes.
MAX_INBOUND_BYTES = 1024


class ZmqSinkError(HhpeError):
    """The publisher could not bind (address in use, malformed endpoint, ...)."""


class InsecureBindError(ZmqSinkError):
    """A bind address reachable from other machines without ``insecure=True``."""


class InsecureBindWarning(UserWarning):
    """Publishing on a network address without authentication or encryption."""


def is_local_endpoint(endpoint: str) -> bool:
    """True for ``ipc://``, ``inproc://`` and ``tcp://`` on a loopback address (127.0.0.0/8, ::1,
    ``localhost``, the ``lo`` interface); False for every other address or transport."""
    transport, sep, address = endpoint.partition("://")
    if not sep:
        return False
    if transport in ("ipc", "inproc"):
        return True
    if transport != "tcp":
        return False
    host, colon, _port = address.rpartition(":")
    if not colon:
        return False
    host = host.strip("[]")
    if host in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ZmqPublisher:
    """Publishes joints and status messages (wire format v1) on an XPUB socket.

    Args:
        bind: ZeroMQ endpoint to bind, e.g. ``tcp://127.0.0.1:5556``, ``tcp://127.0.0.1:*`` (a free
            port; see :attr:`endpoint`) or ``ipc:///tmp/hhpe.sock`` (at most 107 characters of path).
        insecure: allow a non-loopback address without CURVE (warns with :class:`InsecureBindWarning`).
        curve_secret_key: the server's CURVE secret key (a ``hhpe-keys`` ``.key`` file or the
            40-character Z85 text): encrypt and authenticate with CURVE; clients need the public key.
        sndhwm: messages queued per subscriber before ZeroMQ drops messages for it.
        linger_ms: how long :meth:`close` waits to flush queued messages.
        context: a ZeroMQ context to use; by default the publisher owns one.

    Attributes:
        endpoint: the bound endpoint (with the port ZeroMQ chose for ``:*``).
        seq: ``seq`` of the next joints message (+1 per :meth:`publish` call).
        sent: joints messages handed to ZeroMQ.
        dropped: joints messages refused by a full queue (PUB semantics drop silently inside
            ZeroMQ instead, so this stays 0 unless a transport pushes back).
        subscriptions: live subscriptions that receive joints messages (from XPUB notifications).

    Raises:
        InsecureBindError: a non-loopback address without CURVE or ``insecure=True``.
        CurveKeyError: a secret key file that cannot be read or is not a Z85 key.
        ZmqSinkError: the address cannot be bound.
    """

    def __init__(self, bind: str = DEFAULT_ENDPOINT, *, insecure: bool = False, sndhwm: int = DEFAULT_SNDHWM,
                 linger_ms: int = DEFAULT_LINGER_MS, context: zmq.Context | None = None,
                 curve_secret_key: str | bytes | Path | None = None) -> None:
        secret = None if curve_secret_key is None else read_key(curve_secret_key)
        self.curve = secret is not None
        if not is_local_endpoint(bind) and not self.curve:
            if not insecure:
                raise InsecureBindError(
                    f"{bind}: refusing to publish on a non-loopback address without authentication; "
                    f"use tcp://127.0.0.1:PORT or ipc://PATH, a CURVE key (hhpe-keys; curve_secret_key=), "
                    "or pass insecure=True")
            warnings.warn(f"publishing hand poses on {bind} without authentication or encryption: "
                          f"anyone who can reach it can read them", InsecureBindWarning, stacklevel=2)
        if sndhwm < 1:
            raise ValueError(f"sndhwm must be >= 1, got {sndhwm}")
        self._own_context = context is None
        self._context = zmq.Context() if context is None else context
        self._socket = self._context.socket(zmq.XPUB)
        try:
            self._socket.setsockopt(zmq.SNDHWM, sndhwm)
            self._socket.setsockopt(zmq.LINGER, linger_ms)
            self._socket.setsockopt(zmq.XPUB_VERBOSER, 1)  # every subscribe and unsubscribe: a count
            self._socket.setsockopt(zmq.MAXMSGSIZE, MAX_INBOUND_BYTES)
            if secret is not None:
                self._socket.curve_server = True
                self._socket.curve_secretkey = secret
            if bind.startswith("tcp://[") or bind.count(":") > 2:
                self._socket.setsockopt(zmq.IPV6, 1)
            self._socket.bind(bind)
            self.endpoint: str = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
        except zmq.ZMQError as e:
            self._close_socket(0)
            raise ZmqSinkError(f"{bind}: cannot bind the ZeroMQ publisher ({e})") from None
        self.seq = 0
        self.sent = 0
        self.dropped = 0
        self.status_sent = 0
        self.subscriptions = 0

    # -- subscriptions ------------------------------------------------------------------------
    def _poll_subscriptions(self) -> int:
        """Read pending subscribe/unsubscribe notifications; returns how many were read."""
        n = 0
        while True:
            try:
                note = self._socket.recv(zmq.NOBLOCK)
            except zmq.Again:
                return n
            n += 1
            if note and TOPIC_JOINTS.startswith(note[1:]):
                self.subscriptions += 1 if note[0] == 1 else -1 if note[0] == 0 else 0

    def wait_for_subscriber(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` seconds until someone subscribes to joints; True if someone has.

        A subscription ZeroMQ has reported is in effect: the next message reaches that subscriber.
        """
        deadline = time.monotonic() + timeout_s
        self._poll_subscriptions()
        while self.subscriptions <= 0:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if self._socket.poll(max(1, math.ceil(min(left, 0.25) * 1000)), zmq.POLLIN):
                self._poll_subscriptions()
        return True

    # -- publishing ---------------------------------------------------------------------------
    def publish(self, header_fields: Mapping[str, Any], joints_mm: np.ndarray, *,
                raw_joints_mm: np.ndarray | None = None) -> bool:
        """Publish one joints message without blocking; ``seq`` is assigned here.

        Args:
            header_fields: as :func:`hhpe.pipeline.wire.encode`, without ``seq``.
            joints_mm: (21, 3) joints, mm, camera frame (NaN for no estimate).
            raw_joints_mm: the unsmoothed joints when ``joints_mm`` are smoothed.

        Returns:
            True if ZeroMQ took the message, False if it was dropped (counted in ``dropped``).

        Raises:
            WireFormatError: ``header_fields`` that do not make a v1 header (``seq`` included).
            ValueError: the publisher is closed.
        """
        if self._socket.closed:
            raise ValueError("the ZeroMQ publisher is closed")
        if "seq" in header_fields:
            raise ValueError("seq is assigned by the publisher")
        frames = encode({"seq": self.seq, **header_fields}, joints_mm, raw_joints=raw_joints_mm)
        self.seq += 1
        self._poll_subscriptions()
        try:
            self._socket.send_multipart(frames, flags=zmq.NOBLOCK)
        except zmq.Again:
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def publish_status(self, *, state: str, message: str, **fields: Any) -> bool:
        """Publish a status message (e.g. ``state="reconnecting"``); non-blocking like :meth:`publish`."""
        if self._socket.closed:
            raise ValueError("the ZeroMQ publisher is closed")
        frames = encode_status(state=state, message=message, **fields)
        try:
            self._socket.send_multipart(frames, flags=zmq.NOBLOCK)
        except zmq.Again:
            return False
        self.status_sent += 1
        return True

    @property
    def closed(self) -> bool:
        return self._socket.closed

    def _close_socket(self, linger_ms: int | None) -> None:
        if not self._socket.closed:
            self._socket.close(linger=linger_ms)
        if self._own_context and not self._context.closed:
            self._context.term()

    def close(self) -> None:
        """Close the socket (waiting at most ``linger_ms`` for queued messages). Idempotent."""
        self._close_socket(None)

    def __enter__(self) -> ZmqPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def pose_header(msg: PoseMessage) -> dict[str, Any]:
    """The v1 header fields of ``msg`` (without ``seq``, which the publisher assigns), in the
    order the wire has always had them: optional keys only where they have a value."""
    header: dict[str, Any] = {
        "frame_index": msg.frame_index, "capture_ns": msg.capture_ns, "status": msg.status,
        "source": msg.source, "variant": msg.variant, "hand": msg.hand, "latency_ms": dict(msg.latency_ms),
    }
    if msg.error_mm is not None:
        header["error_mm"] = round(msg.error_mm, 3)
    if msg.degraded:
        header["degraded"] = list(msg.degraded)
    if msg.reason is not None:
        header["reason"] = msg.reason
    if msg.pso_energy is not None:
        header["pso_energy"] = dict(msg.pso_energy)
    return header


class ZmqSink(Sink):
    """The stream's ZeroMQ sink: every message on ``publisher`` (wire format v1), device statuses
    and the end as status messages. Never blocks: a full queue is a refused message.

    Args:
        publisher: an open publisher; the sink owns it from now on.
        wait_subscriber_s: :meth:`start` waits up to this long for a subscriber, s (0: no wait).
        notify: one-line notices (nobody subscribed in time).
    """

    name = "ZeroMQ"
    stage = "publish"

    def __init__(self, publisher: ZmqPublisher, *, wait_subscriber_s: float = 0.0,
                 notify: Callable[[str], None] = lambda s: None) -> None:
        self.publisher = publisher
        self.wait_subscriber_s = wait_subscriber_s
        self.notify = notify

    def start(self, stop: threading.Event) -> None:
        if self.wait_subscriber_s <= 0:
            return
        end = time.monotonic() + self.wait_subscriber_s
        while not self.publisher.wait_for_subscriber(min(0.25, max(end - time.monotonic(), 0.0))):
            if stop.is_set():
                break
            if time.monotonic() >= end:
                self.notify(f"no subscriber within {self.wait_subscriber_s:g} s; streaming anyway")
                break

    def publish(self, msg: PoseMessage) -> bool:
        return self.publisher.publish(pose_header(msg), msg.joints_mm, raw_joints_mm=msg.raw_joints_mm)

    def status(self, state: str, message: str) -> None:
        self.publisher.publish_status(state=state, message=message)

    def finish(self, message: str, timeout_s: float) -> bool:
        if not self.publisher.closed:
            self.publisher.publish_status(state="ended", message=message)
        self.publisher.close()
        return True

    def close(self) -> None:
        self.publisher.close()

    def summary(self) -> dict[str, Any]:
        return {"zmq_endpoint": self.publisher.endpoint}
