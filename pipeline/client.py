"""A small Python client of the ZeroMQ stream: subscribe and iterate over decoded messages.

    from hhpe.pipeline.client import subscribe

    with subscribe("tcp://127.0.0.1:5556", timeout_s=5.0) as messages:
        for msg in messages:                       # hhpe.pipeline.wire.Message
            print(msg.seq, msg.status, msg.joints[0])  # (21, 3) float32, mm, camera frame

Iteration ends when ``timeout_s`` seconds pass without a message (never, with ``None``) or when
the subscription is closed. ``latest_only=True`` skips to the newest message queued, for
consumers slower than the stream (the skipped ones are counted). Malformed messages are skipped
and counted, or raise :class:`~hhpe.pipeline.wire.WireFormatError` with ``strict=True``.

A publisher with CURVE (``hhpe-keys``): ``subscribe(endpoint, server_key="server.pub")``; the client
makes an ephemeral key pair of its own, and without the right server key receives nothing.
A frame larger than the largest valid one (``MAX_FRAME_BYTES``, the header limit) makes ZeroMQ
drop the connection to that publisher on the frame's size field, before allocating it (a real
hhpe-stream never sends one); iteration then times out.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path

import zmq

from hhpe.pipeline.keys import read_key
from hhpe.pipeline.wire import (
    MAX_HEADER_BYTES,
    TOPIC_JOINTS,
    TOPIC_STATUS,
    Message,
    StatusMessage,
    WireFormatError,
    decode_any,
)
from hhpe.pipeline.zmq_sink import DEFAULT_ENDPOINT
from hhpe.replay.errors import HhpeError

#: Longest single wait inside ZeroMQ, s: keeps Ctrl-C responsive whatever the timeout.
_POLL_SLICE_S = 0.25
#: Largest frame accepted from a publisher, bytes: the largest valid frame is a header.
MAX_FRAME_BYTES = MAX_HEADER_BYTES


class ClientError(HhpeError):
    """The client could not connect (malformed endpoint)."""


class Subscription(Iterator["Message | StatusMessage"]):
    """An open SUB socket; iterate for decoded messages. See :func:`subscribe`.

    Attributes:
        received: messages decoded and returned.
        skipped: messages discarded by ``latest_only`` in favour of a newer one.
        malformed: messages that failed to decode (``strict=False``).
        timed_out: True once iteration ended because ``timeout_s`` passed without a message.
    """

    def __init__(self, endpoint: str, *, timeout_s: float | None, latest_only: bool, include_status: bool,
                 strict: bool, rcvhwm: int, context: zmq.Context | None,
                 server_key: str | bytes | Path | None = None) -> None:
        if timeout_s is not None and timeout_s < 0:
            raise ValueError(f"timeout_s must be >= 0 or None, got {timeout_s}")
        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self.latest_only = latest_only
        self.strict = strict
        self.received = self.skipped = self.malformed = 0
        self.timed_out = False
        server = None if server_key is None else read_key(server_key)   # before any socket exists
        self._own_context = context is None
        self._context = zmq.Context() if context is None else context
        self._socket = self._context.socket(zmq.SUB)
        try:
            self._socket.setsockopt(zmq.LINGER, 0)
            self._socket.setsockopt(zmq.RCVHWM, rcvhwm)
            self._socket.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME_BYTES)
            if server_key is not None:
                public, secret = zmq.curve_keypair()   # ephemeral: the server authenticates, not us
                self._socket.curve_serverkey = server
                self._socket.curve_publickey = public
                self._socket.curve_secretkey = secret
            if endpoint.startswith("tcp://[") or endpoint.count(":") > 2:
                self._socket.setsockopt(zmq.IPV6, 1)
            self._socket.setsockopt(zmq.SUBSCRIBE, TOPIC_JOINTS)
            if include_status:
                self._socket.setsockopt(zmq.SUBSCRIBE, TOPIC_STATUS)
            self._socket.connect(endpoint)
        except zmq.ZMQError as e:
            self.close()
            raise ClientError(f"{endpoint}: cannot connect ({e})") from None

    def _wait(self) -> bool:
        """Wait for a message until the timeout; True if one is ready."""
        deadline = None if self.timeout_s is None else time.monotonic() + self.timeout_s
        while True:
            wait_s = _POLL_SLICE_S
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return bool(self._socket.poll(0, zmq.POLLIN))
                wait_s = min(wait_s, left)
            if self._socket.poll(max(1, math.ceil(wait_s * 1000)), zmq.POLLIN):
                return True

    def _decode(self, frames: list) -> Message | StatusMessage | None:
        try:
            return decode_any(frames)
        except WireFormatError:
            if self.strict:
                raise
            self.malformed += 1
            return None

    def __next__(self) -> Message | StatusMessage:
        """The next message (the newest queued with ``latest_only``).

        Raises:
            StopIteration: the timeout passed without a message, or the subscription is closed.
            WireFormatError: a malformed message with ``strict=True``.
        """
        while True:
            if self._socket.closed:
                raise StopIteration
            if not self._wait():
                self.timed_out = True
                raise StopIteration
            frames = self._socket.recv_multipart(copy=False)
            if self.latest_only:
                # CONFLATE would keep only the last *part* of multipart messages: drain instead.
                while True:
                    try:
                        newer = self._socket.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    self.skipped += 1
                    frames = newer
            msg = self._decode(frames)
            if msg is not None:
                self.received += 1
                return msg

    def close(self) -> None:
        """Close the socket (queued messages are discarded). Idempotent."""
        if not self._socket.closed:
            self._socket.close(linger=0)
        if self._own_context and not self._context.closed:
            self._context.term()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # A subscription dropped without close() must not leave its context (and I/O thread) behind.
        if getattr(self, "_socket", None) is not None:
            self.close()


def subscribe(endpoint: str = DEFAULT_ENDPOINT, *, timeout_s: float | None = None, latest_only: bool = False,
              include_status: bool = False, strict: bool = False, rcvhwm: int = 1000,
              context: zmq.Context | None = None, server_key: str | bytes | Path | None = None
              ) -> Subscription:
    """Subscribe to an ``hhpe-stream`` publisher.

    Args:
        endpoint: where the stream publishes (``--zmq-bind`` of hhpe-stream).
        timeout_s: end iteration after this many seconds without a message; None: wait forever.
        latest_only: return only the newest queued message each time (skipping older ones).
        include_status: also yield :class:`~hhpe.pipeline.wire.StatusMessage` (device reconnects).
        strict: raise :class:`~hhpe.pipeline.wire.WireFormatError` on a malformed message
            instead of skipping it.
        rcvhwm: messages ZeroMQ queues for this subscriber before dropping.
        context: a ZeroMQ context to use; by default the subscription owns one.
        server_key: the publisher's CURVE public key (an ``hhpe-keys`` ``.pub`` file or the
            40-character Z85 text) when it publishes with CURVE.

    Returns:
        A :class:`Subscription`: an iterator of :class:`~hhpe.pipeline.wire.Message`, and a
        context manager that closes the socket.

    Raises:
        ClientError: a malformed endpoint. (Connecting to an endpoint nobody binds is not an
            error: ZeroMQ reconnects in the background, and iteration times out.)
        CurveKeyError: a server key that cannot be read or is not a Z85 key.
    """
    return Subscription(endpoint, timeout_s=timeout_s, latest_only=latest_only, include_status=include_status,
                        strict=strict, rcvhwm=rcvhwm, context=context, server_key=server_key)
