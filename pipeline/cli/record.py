"""``hhpe-record`` and ``hhpe-listen``. Each reports hhpe's typed errors once, in one line, exit code 2.

- ``hhpe-record --source URI --out DIR [--frames N] [--mcap | --no-mcap] [--keep-sdk-recording]``
  records any source to hhpe's recording format (``replay:DIR`` plays it back). From an OAK it
  also records depthai's own ``DIR.mcap`` next to it, with its sidecar ``DIR.mcap.json``
  (``replay:DIR.mcap`` plays that); ``--mcap`` does the same for any other source, through a
  host-only depthai pipeline. From a RealSense, ``--keep-sdk-recording`` also has the SDK record
  its own ``DIR/realsense.db3`` (``replay:bag:DIR/realsense.db3`` plays it), named in meta.json.
- ``hhpe-listen [--endpoint E] [--count N] [--out FILE.jsonl] [--timeout S] [--server-key PUB]``
  subscribes to ``hhpe-stream``'s ZeroMQ messages and prints one line per message, or records
  them as JSON lines; ``--server-key`` for a publisher with CURVE (``hhpe-keys``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from hhpe.pipeline.cli import run_cli as _run
from hhpe.replay.errors import HhpeError
from hhpe.replay.sources import SOURCE_HANDS

#: The RealSense SDK's own recording inside the recording directory (``--keep-sdk-recording``):
#: ``DIR/realsense.db3``, after a reconnect ``DIR/realsense.1.db3``, ...
SDK_RECORDING_STEM = "realsense"
#: meta.json's ``device`` key that lists them (names relative to the directory).
SDK_RECORDINGS_KEY = "sdk_recordings"


def mcap_path_for(out: Path) -> Path:
    """Where the .mcap of a recording directory goes: ``DIR.mcap`` next to ``DIR``."""
    return out.with_name(out.name + ".mcap")


class RecordError(HhpeError):
    """What was asked cannot be recorded: a bad option, or a frame that cannot join the recording
    (e.g. the intrinsics changed mid-way)."""


class _Terminated(Exception):
    """SIGTERM, turned into an exception so that a listener's files are closed properly."""


@contextmanager
def _sigterm_as_exception() -> Iterator[None]:
    """While inside, SIGTERM raises :class:`_Terminated` in the main thread (where it is handled)."""
    def handler(signum: int, frame: Any) -> None:
        raise _Terminated

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class _StopRequest:
    """Ctrl-C and SIGTERM while recording: the first asks the loop to stop after the frame it is
    writing (and closes the source, which ends a wait for a device); a second one aborts."""

    def __init__(self) -> None:
        self.requested = False
        self.source: Any = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        if self.source is not None:
            self.source.close()

    def __enter__(self) -> _StopRequest:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread: leave signals alone
                break
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)


# -- hhpe-record ------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Opened:
    source: Any
    mcap_path: Path | None         # where the .mcap goes, or None
    device_records_mcap: bool      # the source (an OAK) records the .mcap itself
    sdk_recordings: list[Path] | None   # the RealSense SDK's files (the source's live list), or None


def _report_status(status: Any) -> None:
    if status.state in ("reconnecting", "lost"):
        print(f"hhpe-record: {status.message}", file=sys.stderr)


def _open_realsense(spec: Any, out: Path, *, keep_sdk: bool) -> Any:
    """A RealSenseSource; with ``keep_sdk`` the SDK records to ``out/realsense.db3`` (``out`` is created,
    and removed again when the camera cannot be opened)."""
    from hhpe.device.realsense import RealSenseSource, config_from_spec, import_realsense, sdk_recording_suffix

    config, policy, hand = config_from_spec(spec)
    record_sdk = None
    created = False
    if keep_sdk:
        record_sdk = out / (SDK_RECORDING_STEM + sdk_recording_suffix(getattr(import_realsense(), "__version__", "")))
        created = not out.exists()
        out.mkdir(parents=True, exist_ok=True)
    try:
        return RealSenseSource(spec.path, config=config, reconnect=policy, hand=hand, on_status=_report_status,
                               record_sdk=record_sdk)
    except BaseException:
        if created and not any(out.iterdir()):
            out.rmdir()
        raise


def _open_for_recording(uri: str, out: Path, *, mcap: bool | None, keep_sdk: bool) -> _Opened:
    from hhpe.replay.sources import open_source, parse_uri

    spec = parse_uri(uri)
    if keep_sdk and spec.scheme != "realsense":
        raise RecordError(f"--keep-sdk-recording needs a live RealSense source (realsense or realsense:SERIAL), "
                          f"got {uri}")
    is_oak = spec.scheme == "oak"
    path = mcap_path_for(out) if mcap or (is_oak and mcap is None) else None
    if path is not None and path.exists():
        from hhpe.device.mcap import McapExistsError

        raise McapExistsError(f"{path}: exists; refusing to overwrite a recording")
    if is_oak:
        from hhpe.device.oak import OakSource, config_from_spec

        config, policy = config_from_spec(spec)
        source = OakSource(spec.path, config=config, reconnect=policy, record_mcap=path, on_status=_report_status)
        return _Opened(source, path, True, None)
    if spec.scheme == "realsense":
        source = _open_realsense(spec, out, keep_sdk=keep_sdk)
        return _Opened(source, path, False, source.sdk_recordings if keep_sdk else None)
    return _Opened(open_source(uri), path, False, None)


def _record(args: argparse.Namespace) -> int:
    from hhpe.replay.recording import RecordingWriter

    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        from hhpe.replay.recording import RecordingExistsError

        raise RecordingExistsError(f"{out}: exists and is not an empty directory; refusing to overwrite a recording")
    if args.frames is not None and args.frames < 1:
        raise RecordError(f"--frames must be >= 1, got {args.frames}")
    n = 0
    t0 = time.monotonic()
    with ExitStack() as stack, _StopRequest() as stop:
        opened = _open_for_recording(args.source, out, mcap=args.mcap, keep_sdk=args.keep_sdk_recording)
        source, mcap_path, sdk_files = opened.source, opened.mcap_path, opened.sdk_recordings
        stack.callback(source.close)
        stop.source = source
        writer = mcap_writer = None
        first = None
        listed = 0   # SDK recordings named in meta.json so far (a reconnect starts another)
        for frame in source:
            if writer is None:
                first = frame
                device = dict(getattr(source, "device_info", None) or getattr(source, "device", None) or {})
                device.setdefault("source", args.source)
                hand = args.hand or getattr(source, "hand", "unknown")
                names = [p.name for p in sdk_files or ()]
                if sdk_files is not None:
                    device[SDK_RECORDINGS_KEY] = names
                    listed = len(names)
                writer = stack.enter_context(RecordingWriter(out, intrinsics=frame.intrinsics, fps=source.fps,
                                                             device=device, hand=hand, beside=names))
                if mcap_path is not None and not opened.device_records_mcap:
                    from hhpe.device.mcap import McapWriter

                    mcap_writer = stack.enter_context(McapWriter(mcap_path, fps=source.fps, device=device,
                                                                 hand=hand))
            elif sdk_files is not None and len(sdk_files) != listed:
                listed = len(sdk_files)
                writer.update_device(**{SDK_RECORDINGS_KEY: [p.name for p in sdk_files]})
            try:
                writer.write(frame)
            except ValueError as e:
                raise RecordError(f"{args.source}: frame {frame.index}: {e}") from None
            if mcap_writer is not None:
                mcap_writer.write(frame)
            n += 1
            if not args.quiet and n % 30 == 0:
                print(f"\rrecorded {n} frames", end="", file=sys.stderr, flush=True)
            if stop.requested or (args.frames is not None and n >= args.frames):
                break
        interrupted = stop.requested
        # Leaving the stack closes the writers, then the source (an OAK's .mcap gets its footer
        # when its pipeline stops).
    if mcap_path is not None and opened.device_records_mcap and first is not None and mcap_path.exists():
        from hhpe.device.mcap import write_sidecar

        write_sidecar(mcap_path, intrinsics=first.intrinsics, fps=source.fps,
                      device=getattr(source, "device_info", None), frames=None)
    dt = time.monotonic() - t0
    if not args.quiet and n >= 30:
        print(file=sys.stderr)
    extra = f" and {mcap_path}" if mcap_path is not None and mcap_path.exists() else ""
    if sdk_files:
        extra += f" and the SDK's {', '.join(map(str, sdk_files))}"
    print(f"recorded {n} frames from {args.source} to {out}{extra} in {dt:.1f} s"
          f"{' (interrupted)' if interrupted else ''}")
    if n == 0:
        print(f"hhpe-record: error: {args.source} delivered no frame", file=sys.stderr)
        return 2
    return 130 if interrupted else 0


def record_main(argv: Sequence[str] | None = None) -> int:
    """``hhpe-record --source URI --out DIR``: record a source to hhpe's recording format."""
    p = argparse.ArgumentParser(prog="hhpe-record", description=(
        "Record any source (oak, oak:MXID, realsense, realsense:SERIAL, replay:..., synthetic:...) to hhpe's "
        "recording format, which replay:DIR plays back. From an OAK, depthai's own DIR.mcap is recorded next "
        "to it; from a RealSense, --keep-sdk-recording keeps the SDK's own file too."))
    p.add_argument("--source", required=True, help="source URI, e.g. oak or synthetic:oak?frames=300")
    p.add_argument("--out", required=True, help="directory to create (must not exist or be empty)")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames (default: end of source or Ctrl-C)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--mcap", dest="mcap", action="store_true", default=None,
                   help="also record DIR.mcap through depthai (default for OAK sources)")
    g.add_argument("--no-mcap", dest="mcap", action="store_false", help="do not record the .mcap")
    p.add_argument("--keep-sdk-recording", action="store_true",
                   help="realsense sources only: the RealSense SDK also records the camera to its own file, "
                        "DIR/realsense.db3 (a ROS 2 bag; .bag with SDKs before 2.57), which "
                        "replay:bag:DIR/realsense.db3 plays; after a reconnect DIR/realsense.1.db3, and so on; "
                        "meta.json's device.sdk_recordings names them")
    p.add_argument("--hand", choices=SOURCE_HANDS, default=None,
                   help="the hand in view, recorded in meta.json (replays then default to it; default: what "
                        "the source says, else unknown)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return _run(_record, p, argv)


# -- hhpe-listen ------------------------------------------------------------------------------

def message_line(msg: Any) -> str:
    """One human line for a joints or status message."""
    from hhpe.pipeline.wire import StatusMessage

    if isinstance(msg, StatusMessage):
        return f"status {msg.state}: {msg.message}"
    total = msg.latency_ms.get("total")
    err = msg.error_mm
    degraded = msg.header.get("degraded")
    return (f"seq {msg.seq:6d}  frame {msg.frame_index:6d}  {msg.status:<8s}  total {total:7.2f} ms"
            + (f"  error {err:6.1f} mm" if err is not None else "")
            + (f"  degraded: {', '.join(degraded)}" if degraded else ""))


def message_record(msg: Any) -> dict:
    """A JSON-ready record of a message: ``{"header": ..., "joints_mm": 21 x [x, y, z] (null for NaN),
    "raw_joints_mm": ... (with raw joints)}`` or ``{"status": header}``."""
    from hhpe.pipeline.wire import StatusMessage
    from hhpe.replay.recording import joints_to_json

    if isinstance(msg, StatusMessage):
        return {"status": msg.header}
    record = {"header": msg.header, "joints_mm": joints_to_json(msg.joints)}
    if msg.raw_joints is not None:
        record["raw_joints_mm"] = joints_to_json(msg.raw_joints)
    return record


def _listen(args: argparse.Namespace) -> int:
    from hhpe.pipeline.client import subscribe

    if args.count is not None and args.count < 1:
        raise HhpeError(f"--count must be >= 1, got {args.count}")
    if args.timeout is not None and args.timeout <= 0:
        raise HhpeError(f"--timeout must be > 0, got {args.timeout}")
    n = 0
    with ExitStack() as stack, _sigterm_as_exception():
        out: TextIO | None = None
        if args.out:
            try:
                out = stack.enter_context(open(args.out, "w", encoding="utf-8"))
            except OSError as e:
                raise HhpeError(f"{args.out}: cannot write ({e.strerror})") from None
        sub = stack.enter_context(subscribe(args.endpoint, timeout_s=args.timeout, latest_only=args.latest,
                                            include_status=args.status, server_key=args.server_key))
        try:
            for msg in sub:
                if out is not None:
                    out.write(json.dumps(message_record(msg), separators=(",", ":"), allow_nan=False) + "\n")
                    out.flush()
                if not args.quiet:
                    print(message_line(msg), flush=True)
                n += 1
                if args.count is not None and n >= args.count:
                    break
        except _Terminated:
            pass
        malformed, skipped = sub.malformed, sub.skipped
    note = f" ({malformed} malformed, {skipped} skipped as stale)" if malformed or skipped else ""
    print(f"hhpe-listen: {n} messages from {args.endpoint}{note}"
          + (f" to {args.out}" if args.out else ""), file=sys.stderr)
    if n == 0 or (args.count is not None and n < args.count):
        got = "no message" if n == 0 else f"only {n} of {args.count} messages"
        print(f"hhpe-listen: {got} within {args.timeout:g} s" if args.timeout else f"hhpe-listen: {got}",
              file=sys.stderr)
        return 1
    return 0


def listen_main(argv: Sequence[str] | None = None) -> int:
    """``hhpe-listen``: print or record what ``hhpe-stream`` publishes."""
    from hhpe.pipeline.zmq_sink import DEFAULT_ENDPOINT

    p = argparse.ArgumentParser(prog="hhpe-listen", description=(
        "Subscribe to hhpe-stream's ZeroMQ messages (wire format v1) and print one line per message "
        "(seq, frame, status, total latency, error), or record them as JSON lines."))
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT,
                   help=f"where the stream publishes (default {DEFAULT_ENDPOINT})")
    p.add_argument("--count", type=int, default=None, help="stop after N messages")
    p.add_argument("--out", metavar="FILE.jsonl", help="record the messages (header and joints) as JSON lines")
    p.add_argument("--timeout", type=float, default=None, help="stop after S seconds without a message")
    p.add_argument("--latest", action="store_true", help="skip to the newest message when behind")
    p.add_argument("--status", action="store_true", help="also show status messages (device reconnects)")
    p.add_argument("--quiet", action="store_true", help="do not print a line per message")
    p.add_argument("--server-key", metavar="PUB", default=None,
                   help="the publisher's CURVE public key (a hhpe-keys .pub file) when it publishes with CURVE")
    return _run(_listen, p, argv)
