"""``hhpe-stream`` and ``hhpe-bench stream``. Typed errors are reported once, in one line, exit code 2.

    hhpe-stream --source replay:nyu                    # paced replay → ZeroMQ + Rerun, then a summary
    hhpe-stream --source oak --smooth                  # a camera, One-Euro smoothing
    hhpe-stream --source replay:nyu --fast --frames 240 --rerun off --summary-json s.json
    hhpe-bench stream                                  # the benchmark: the line above, printed as a table
    hhpe-bench stream --rerun save:/tmp/b.rrd          # the same, logging to Rerun: what a frame's logging costs

Exit codes: 0 at the end of the source (or ``--frames``), 130 after Ctrl-C or SIGTERM (the
summary is still printed and written), 2 for an error (one line; the summary too when the
stream had started), 1 when the benchmark published nothing.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TextIO

from hhpe.pipeline.cli import run_cli
from hhpe.pipeline.measure import machine_line
from hhpe.pipeline.smooth import OneEuroParams
from hhpe.pipeline.stream import (
    DEFAULT_SPIN_MS,
    DEFAULT_VARIANT,
    FALLBACK_VARIANT,
    HANDS,
    Stream,
    StreamConfig,
    StreamError,
    StreamStats,
    run_stream,
)
from hhpe.replay.errors import HhpeError

EXIT_INTERRUPTED = 130
_END_WORDS = {"end_of_source": "end of source", "frame_limit": "--frames reached",
              "interrupted": "interrupted (Ctrl-C or SIGTERM)", "error": "stopped by an error"}


@contextmanager
def _stop_on_signals(stop: Callable[[], bool]) -> Iterator[None]:
    """Ctrl-C and SIGTERM: the first calls ``stop`` (the stream ends cleanly after the frame in
    hand; ``stop`` returns False while there is no stream yet, and opening is interrupted), a
    second raises KeyboardInterrupt (the stream still closes, with bounded waits)."""
    state = {"n": 0}

    def handler(signum: int, frame: Any) -> None:
        state["n"] += 1
        if state["n"] > 1 or not stop():
            raise KeyboardInterrupt

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            break
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _stage_budget(text: str) -> tuple[str, float]:
    name, eq, ms = text.partition("=")
    try:
        value = float(ms)
    except ValueError:
        value = math.nan
    if not eq or not name or not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected STAGE=MS with MS > 0, got {text!r}")
    return name, value


class StatusLine:
    """The one-line live status on stderr: rewritten in place on a terminal, else a line every tick."""

    def __init__(self, out: TextIO, *, every_s: float) -> None:
        self.out = out
        self.every_s = every_s
        self.tty = out.isatty()
        self._shown = False
        self._next = time.monotonic() + every_s
        self.hand = ""   # the hand in view, once the stream knows it

    def tick(self, stats: StreamStats) -> None:
        if self.every_s <= 0 or time.monotonic() < self._next:
            return
        self._next = time.monotonic() + self.every_s
        live = stats.live()
        p50, p99 = (f"{live[k]:.2f}" if math.isfinite(live[k]) else "--" for k in ("p50", "p99"))
        text = (f"hhpe-stream: {self.hand + ' hand  ' if self.hand else ''}"
                f"{live['frames_in']} in, {live['published']} out  {live['fps']:5.1f} fps  "
                f"total p50 {p50} ms p99 {p99} ms  dropped {live['dropped']}  budget misses {live['misses']}")
        if self.tty:
            self.out.write("\r\x1b[2K" + text)
            self._shown = True
        else:
            self.out.write(text + "\n")
        self.out.flush()

    def clear(self) -> None:
        if self._shown:
            self.out.write("\r\x1b[2K")
            self.out.flush()
            self._shown = False


def _by_kind(reasons: dict[str, int]) -> dict[str, int]:
    """Degradation counts by kind (``pso_generations:1=2`` → ``pso_generations``), most first."""
    kinds: dict[str, int] = {}
    for reason, n in reasons.items():
        kind = reason.partition(":")[0]
        kinds[kind] = kinds.get(kind, 0) + n
    return dict(sorted(kinds.items(), key=lambda kv: -kv[1]))


def summary_text(s: dict[str, Any]) -> str:
    """The final summary, for people."""
    dropped = {k: v for k, v in s["dropped"].items() if v}
    lines = [
        f"hhpe-stream: {s['source']} with {s['variant']} ({s['hand']} hand): {_END_WORDS.get(s['end'], s['end'])}, "
        f"{s['seconds']:.2f} s",
        f"  frames in {s['frames_in']} = published {s['published']} + dropped {sum(dropped.values())}"
        + (f" ({', '.join(f'{k} {v}' for k, v in dropped.items())})" if dropped else ""),
        "  statuses: " + ", ".join(f"{k} {v}" for k, v in s["statuses"].items())
        + (f"; degraded because: {', '.join(f'{k} {v}' for k, v in _by_kind(s['degraded']).items())}"
           if s["degraded"] else ""),
        f"  sustained {s['fps']:.1f} fps (published)" if s["fps"] else "  sustained fps: n/a",
        f"  {'latency ms':<16}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}   budget (misses)",
    ]
    for stage, p in sorted(s["latency_ms"].items(), key=lambda kv: (kv[0] != "total", kv[0])):
        lines.append(f"    {stage:<14}{p['p50_ms']:8.2f}{p['p90_ms']:8.2f}{p['p99_ms']:8.2f}{p['max_ms']:8.2f}   "
                     f"{s['budget_ms'][stage]:.2f} ({s['budget_misses'][stage]})")
    spin = s.get("spin") or {}
    if spin.get("waits"):
        lines.append(f"  awake before each frame: {spin['ms_per_wait']:.2f} ms ({100 * spin['core_share']:.1f} % of "
                     f"one core; --spin-ms), {spin['caught']} of {spin['waits']} frames came while awake")
    if "mean_error_mm" in s:
        raw = f" (raw, before smoothing: {s['mean_error_raw_mm']:.2f} mm)" if "mean_error_raw_mm" in s else ""
        lines.append(f"  mean joint error {s['mean_error_mm']:.2f} mm over {s['error_frames']} frames{raw}")
    if s.get("rerun"):
        lines.append(f"  {s['rerun']['target']}: {s['rerun']['frames_logged']} frames")
    return "\n".join(lines)


def _config(args: argparse.Namespace, variant: str | None, rerun: str) -> StreamConfig:
    smooth = None
    if args.smooth:
        try:
            smooth = OneEuroParams(min_cutoff=args.smooth_min_cutoff, beta=args.smooth_beta,
                                   d_cutoff=args.smooth_d_cutoff)
        except ValueError as e:
            raise StreamError(str(e)) from None
    return StreamConfig(source=args.source, variant=variant, models=args.models, fast=args.fast, loop=args.loop,
                        preload=args.preload,
                        frames=args.frames, budget_ms=args.budget_ms, stage_budget_ms=dict(args.stage_budget or ()),
                        hand=args.hand, smooth=smooth, zmq_bind=args.zmq_bind, zmq_insecure=args.zmq_insecure,
                        zmq_curve_key=args.zmq_curve_key,
                        wait_subscriber_s=args.wait_subscriber, rerun=rerun, rerun_depth_every=args.rerun_depth_every,
                        spin_ms=args.spin_ms, summary_json=args.summary_json)


def run_and_report(args: argparse.Namespace, *, prog: str, rerun: str, status_every_s: float,
                   print_summary: bool) -> tuple[int, dict[str, Any] | None]:
    """Open, run and summarise a stream for a CLI: (exit code, summary)."""
    def notify(text: str) -> None:
        status.clear()
        print(f"{prog}: {text}", file=sys.stderr, flush=True)

    status = StatusLine(sys.stderr, every_s=status_every_s)
    holder: dict[str, Stream] = {}

    def stop() -> bool:
        if "stream" not in holder:
            return False
        holder["stream"].request_stop()
        return True

    with _stop_on_signals(stop):
        stream = holder["stream"] = Stream(_config(args, args.variant, rerun), notify=notify)
        status.hand = stream.hand
        if getattr(stream.estimator, "mirror", None) is not None:
            notify(f"{stream.hand} hand: mirrored for the networks, which were trained on "
                   f"{stream.estimator.models.hand} hands")
        try:
            summary = run_stream(stream, on_tick=status.tick, tick_s=0.1)
        except KeyboardInterrupt:
            summary = stream.final_summary()
        finally:
            status.clear()
    # --summary-json's file is written (SummaryJsonSink) before anything is printed: a closed
    # stdout (``| head``) must not cost the file.
    if print_summary:
        print(summary_text(summary), flush=True)
    error = stream.error
    if error is not None:
        if isinstance(error, HhpeError):
            print(f"{prog}: error: {error}", file=sys.stderr)
            return 2, summary
        raise error
    return (EXIT_INTERRUPTED if summary["end"] == "interrupted" else 0), summary


def _add_stream_options(p: argparse.ArgumentParser, *, bench: bool) -> None:
    from hhpe.pipeline.zmq_sink import DEFAULT_ENDPOINT

    p.add_argument("--source", default="replay:nyu", help="source URI (default: replay:nyu)")
    p.add_argument("--variant", default=None,
                   help=f"estimator variant (default {DEFAULT_VARIANT}; {FALLBACK_VARIANT} while it has no models)")
    p.add_argument("--models", default=None, help="model folder (default: the shipped models)")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames read")
    p.add_argument("--loop", action="store_true", help="play replays again from the start at their end")
    p.add_argument("--preload", action="store_true",
                   help="read (decode) every frame of a replay into memory before starting, so reading a frame "
                        "costs nothing during the run (refused above half the available memory)")
    p.add_argument("--budget-ms", type=float, default=None,
                   help="end-to-end latency budget (default: one frame period of the source)")
    p.add_argument("--stage-budget", type=_stage_budget, action="append", metavar="STAGE=MS",
                   help="a stage's budget (name or pattern such as 'layer*'; default: its share of --budget-ms)")
    p.add_argument("--hand", choices=HANDS, default=None,
                   help="the hand in view (default: the source's hand where it says, else right); when the "
                        "networks were trained on the other hand, frames are mirrored in and joints back out")
    p.add_argument("--smooth", action="store_true",
                   help="One-Euro smoothing of the published joints (raw joints stay in the message)")
    defaults = OneEuroParams()
    p.add_argument("--smooth-min-cutoff", type=float, default=defaults.min_cutoff,
                   help=f"One-Euro cutoff of a still joint, Hz (default {defaults.min_cutoff:g})")
    p.add_argument("--smooth-beta", type=float, default=defaults.beta,
                   help=f"One-Euro cutoff increase per mm/s of joint speed, Hz (default {defaults.beta:g})")
    p.add_argument("--smooth-d-cutoff", type=float, default=defaults.d_cutoff,
                   help=f"One-Euro cutoff of the speed estimate, Hz (default {defaults.d_cutoff:g})")
    p.add_argument("--zmq-bind", default="tcp://127.0.0.1:*" if bench else DEFAULT_ENDPOINT,
                   help="ZeroMQ endpoint to publish on" + ("" if bench else f" (default {DEFAULT_ENDPOINT})"))
    p.add_argument("--zmq-insecure", action="store_true",
                   help="allow a non-loopback address without CURVE (no authentication or encryption)")
    p.add_argument("--zmq-curve-key", metavar="KEY",
                   help="CURVE secret key (hhpe-keys --out STEM writes STEM.key): encrypted messages; "
                        "subscribers need STEM.pub")
    p.add_argument("--spin-ms", type=float, default=DEFAULT_SPIN_MS, metavar="MS",
                   help="in real time, keep the estimator thread awake this long before each frame is due: a CPU "
                        f"that sleeps between a camera's frames wakes slowly (default {DEFAULT_SPIN_MS:g}; 0: sleep; "
                        "the summary reports the CPU it costs)")
    p.add_argument("--wait-subscriber", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a subscriber before starting (default 0)")
    p.add_argument("--summary-json", metavar="PATH", help="also write the summary as JSON")


def stream_main(argv: Sequence[str] | None = None) -> int:
    """``hhpe-stream``: estimate hand poses from a source and publish them (ZeroMQ, Rerun)."""
    p = argparse.ArgumentParser(prog="hhpe-stream", description=(
        "Estimate 3D hand poses from a depth source and publish them on ZeroMQ (wire format v1) and to "
        "Rerun, within a latency budget; prints a live status line and a final summary."))
    _add_stream_options(p, bench=False)
    p.add_argument("--fast", action="store_true",
                   help="replays as fast as the estimator takes them (no pacing; nothing dropped)")
    p.add_argument("--rerun", default=None,
                   help="spawn[:PORT] | serve[:PORT] | save:PATH | connect[:URL] | off "
                        "(default: spawn with a display, else save:./hhpe-DATE-TIME.rrd)")
    p.add_argument("--rerun-depth-every", type=int, default=1, metavar="N",
                   help="log the depth image every N-th frame (default 1)")
    p.add_argument("--status-every", type=float, default=None, metavar="S",
                   help="status line period, s (default 0.5 on a terminal, 5 otherwise; 0: none)")

    def main(args: argparse.Namespace) -> int:
        from hhpe.pipeline.rerun_sink import default_rerun_spec

        every = args.status_every if args.status_every is not None else (0.5 if sys.stderr.isatty() else 5.0)
        code, _ = run_and_report(args, prog=p.prog, rerun=args.rerun or default_rerun_spec(),
                                 status_every_s=every, print_summary=True)
        return code

    return run_cli(main, p, argv)


def _percentile_text(p: dict[str, Any]) -> str:
    return f"p50 {p['p50_ms']:.2f}  p90 {p['p90_ms']:.2f}  p99 {p['p99_ms']:.2f}  max {p['max_ms']:.2f}"


def bench_stream_main(argv: Sequence[str] | None = None, *, prog: str = "hhpe-bench stream") -> int:
    """``hhpe-bench stream``: end-to-end latency and sustained fps of the stream on a replay with --fast."""
    p = argparse.ArgumentParser(prog=prog, description=(
        "The stream benchmark: runs hhpe-stream --fast on a replay (publishing on ZeroMQ, loopback, any free "
        "port; no Rerun unless --rerun) and reports end-to-end latency percentiles and the sustained fps."))
    _add_stream_options(p, bench=True)
    p.add_argument("--rerun", default="off", metavar="SPEC",
                   help="also log to Rerun (e.g. save:PATH) and report what logging a frame costs (default off)")

    def main(args: argparse.Namespace) -> int:
        args.fast = True
        args.rerun_depth_every = 1
        code, s = run_and_report(args, prog=p.prog, rerun=args.rerun, status_every_s=0.0, print_summary=False)
        if s is None or not s["published"]:
            print(f"{p.prog}: nothing was published", file=sys.stderr)
            return code or 1
        t = s["latency_ms"]["total"]
        e = s["latency_ms"].get("estimate")
        print(f"{s['source']}, {s['variant']}, --fast: {s['published']} of {s['frames_in']} frames published "
              f"in {s['seconds']:.2f} s")
        print(f"  sustained {s['fps']:.1f} fps")
        print(f"  end-to-end ms  {_percentile_text(t)}")
        if e:
            print(f"  estimator ms   {_percentile_text(e)}")
        r = s["latency_ms"].get("rerun")
        if r and s.get("rerun"):
            print(f"  Rerun ms       {_percentile_text(r)}  "
                  f"(logging a frame, in its own thread; {s['rerun']['frames_logged']} frames logged)")
        if "mean_error_mm" in s:
            print(f"  mean joint error {s['mean_error_mm']:.2f} mm")
        print(f"  machine: {machine_line()}")
        return code

    return run_cli(main, p, argv)
