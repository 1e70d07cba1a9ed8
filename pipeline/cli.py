"""Command-line entry points. Each reports hhpe's typed errors once, in one line, exit code 2,
and shows the library's progress (the ``hhpe`` logger) on stderr."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from hhpe.replay.errors import HhpeError, SettingError


class _StderrHandler(logging.Handler):
    """Each record's message, as it is, on the current ``sys.stderr`` (looked up at each record),
    ended by the record's ``end`` (default a newline: ``""`` for a progress bar's ``\r`` line)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(record.getMessage() + getattr(record, "end", "\n"))
            sys.stderr.flush()
        except Exception:   # a closed stderr: logging's own way to report it
            self.handleError(record)


def configure_logging() -> None:
    """Show what the library logs (``logging.getLogger("hhpe")``, INFO and above) on stderr,
    one message per line as the commands always printed it. Idempotent."""
    log = logging.getLogger("hhpe")
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):
        log.addHandler(_StderrHandler())
    log.setLevel(logging.INFO)


#: Unit suffixes a flag may leave out of the setting it sets (``--wait-subscriber``: ``wait_subscriber_s``).
_UNITS = ("_s", "_ms", "_mm")


def error_text(e: HhpeError, parser: argparse.ArgumentParser) -> str:
    """``e`` for a user of ``parser``'s command: a :class:`SettingError` names the flag that sets it."""
    if isinstance(e, SettingError):
        names = {e.setting} | {e.setting[: -len(u)] for u in _UNITS if e.setting.endswith(u)}
        for action in parser._actions:
            longs = [o for o in action.option_strings if o.startswith("--")]
            if action.dest in names and longs:
                return e.with_name(longs[0])
    return str(e)


def run_cli(main: Callable[[argparse.Namespace], int], parser: argparse.ArgumentParser,
            argv: Sequence[str] | None) -> int:
    """Parse ``argv``, run ``main`` with the library's progress shown; an HhpeError is reported
    once, in one line (exit code 2)."""
    args = parser.parse_args(argv)
    configure_logging()
    try:
        return main(args)
    except HhpeError as e:
        print(f"{parser.prog}: error: {error_text(e, parser)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


# -- hhpe-replay ------------------------------------------------------------------------------

def _replay_overlays(args: argparse.Namespace):
    """With ``--overlay``: (variant, folder) for the overlay pictures, the folder created (an
    OverlayError when it cannot be, before the source is played); else (None, None)."""
    if args.overlay is None:
        return None, None
    from hhpe.pipeline.overlay import overlay_dir
    from hhpe.pipeline.stream import choose_variant

    directory = overlay_dir(args.overlay)
    variant, notice = choose_variant(args.variant, args.models)
    if notice:
        print(f"hhpe-replay: {notice}", file=sys.stderr)
    return variant, directory


def _replay(args: argparse.Namespace) -> int:
    from hhpe.pipeline.overlay import frame_overlay, write_overlay
    from hhpe.replay.sources import open_source

    if args.overlay_every < 1:
        raise SettingError("overlay_every", f"{{setting}} {args.overlay_every}: must be at least 1")
    variant, directory = _replay_overlays(args)
    estimator = None
    overlays = 0
    with open_source(args.source) as src:
        if getattr(src, "notice", None):
            print(src.notice, file=sys.stderr)
        if variant is not None:
            from hhpe.pipeline.estimator import ModelSet, create_estimator
            from hhpe.pipeline.mirror import hand_in_view

            estimator = create_estimator(variant, ModelSet(args.models), hand=hand_in_view(src, args.hand))
        total = len(src) if hasattr(src, "__len__") else None
        print(f"{args.source}: {src.name}, "
              f"{total if total is not None else 'unknown number of'} frames"
              f"{f' at {src.fps:g} fps' if src.fps else ''}")
        t0 = time.perf_counter()
        n = labelled = 0
        for frame in src:
            if args.frames is not None and n >= args.frames:
                break
            valid = frame.depth_mm > 0
            if frame.joints_mm is not None:
                labelled += 1
            if args.every and n % args.every == 0:
                d = frame.depth_mm[valid]
                depth = f"{d.min()}..{d.max()} mm" if d.size else "empty"
                wrist = ("wrist " + " ".join(f"{v:.1f}" for v in frame.joints_mm[0]) + " mm"
                         if frame.joints_mm is not None and np.all(np.isfinite(frame.joints_mm[0]))
                         else "no wrist label")
                print(f"  frame {frame.index:6d}  t={frame.capture_ns / 1e9:8.3f} s  "
                      f"{frame.intrinsics.width}x{frame.intrinsics.height}  valid "
                      f"{valid.mean() * 100:5.1f} %  depth {depth}  {wrist}")
            if estimator is not None:
                # Every frame goes through the estimator, as in a stream (the variants keep state
                # from frame to frame); every K-th is drawn.
                e = estimator(frame.depth_mm, frame.intrinsics)
                if n % args.overlay_every == 0:
                    write_overlay(directory / f"{frame.index:06d}.png", frame_overlay(frame, e))
                    overlays += 1
            n += 1
        dt = time.perf_counter() - t0
    summary = {"source": args.source, "frames": n, "labelled": labelled, "seconds": round(dt, 3),
               "fps": round(n / dt, 1) if dt > 0 else None}
    if directory is not None:
        summary.update(overlays=overlays, overlay_dir=str(directory), variant=estimator.name)
        print(f"wrote {overlays} overlay pictures ({estimator.name}) to {directory}")
    print(json.dumps(summary) if args.json else
          f"read {n} frames ({labelled} labelled) in {dt:.2f} s: {summary['fps']} frames/s")
    return 0


def replay_main(argv: Sequence[str] | None = None) -> int:
    """``hhpe-replay --source URI``: play a source and show what it holds."""
    from hhpe.models.hand import HAND_SIDES
    from hhpe.pipeline.stream import DEFAULT_VARIANT, FALLBACK_VARIANT

    p = argparse.ArgumentParser(prog="hhpe-replay", description=(
        "Play a source of depth frames (datasets, recordings, the renderer) and print what it "
        "holds. Without a dataset, replay:nyu plays hhpe's bundled synthetic clip."))
    p.add_argument("--source", default="replay:nyu", help="source URI (default: replay:nyu)")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--every", type=int, default=30, help="print one line every K frames (0: none)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--overlay", metavar="DIR", default=None,
                   help="also run the estimator on every frame and write overlay pictures (depth, estimated "
                        "skeleton, the truth when the source has labels, a zoom on the hand) as "
                        "DIR/<frame:06d>.png; see docs/overlays.md")
    p.add_argument("--overlay-every", metavar="K", type=int, default=1,
                   help="with --overlay, a picture of every K-th frame (default 1: every frame)")
    p.add_argument("--variant", default=None,
                   help=f"with --overlay, the estimator variant (default, as hhpe-stream's: {DEFAULT_VARIANT}; "
                        f"{FALLBACK_VARIANT} while it has no models)")
    p.add_argument("--models", default=None, help="with --overlay, the model folder (default: the shipped models)")
    p.add_argument("--hand", choices=HAND_SIDES, default=None,
                   help="with --overlay, the hand in view (default: the source's, else right)")
    return run_cli(_replay, p, argv)


# -- hhpe-bench-sources -----------------------------------------------------------------------

def bench_sources_main(argv: Sequence[str] | None = None) -> int:
    """``hhpe-bench-sources``: frames per second of the renderer and the readers."""
    p = argparse.ArgumentParser(prog="hhpe-bench-sources", description=(
        "Measure frames per second of the synthetic renderer (labelled 640x480 frames, one core) "
        "and of the dataset and recording readers."))
    p.add_argument("--frames", type=int, default=600, help="frames per measurement (each repeated 3 times)")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    p.add_argument("--nyu", metavar="ROOT", help="also time the NYU reader on a real dataset")
    p.add_argument("--icvl", metavar="ROOT", help="also time the ICVL reader on a real dataset")
    p.add_argument("--msra", metavar="ROOT", help="also time the MSRA reader on a real dataset")

    def main(args: argparse.Namespace) -> int:
        from hhpe.pipeline.bench_sources import run_benchmarks
        from hhpe.pipeline.measure import machine_line

        results = run_benchmarks(frames=args.frames, nyu=args.nyu, icvl=args.icvl, msra=args.msra)
        width = max(len(k) for k in results["results"])
        print(f"{'what':<{width}}  frames/s   ms/frame    p50 ms    p90 ms  (frames)")
        for name, r in results["results"].items():
            print(f"{name:<{width}}  {r['fps']:8.1f}  {r['ms_per_frame']:9.3f}  {r['p50_ms']:8.3f}  "
                  f"{r['p90_ms']:8.3f}  ({r['frames']})")
        print(f"machine: {machine_line(results['machine'])}")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=2)
        return 0

    return run_cli(main, p, argv)


# -- hhpe-bench-estimator ---------------------------------------------------------------------

def bench_estimator_main(argv: Sequence[str] | None = None) -> int:
    """``hhpe-bench-estimator``: per-stage inference time of a variant on rendered frames."""
    p = argparse.ArgumentParser(prog="hhpe-bench-estimator", description=(
        "Per-stage inference time (segmentation, crops, each layer's ONNX calls) of estimator "
        "variants on a source, one thread, after a warm-up."))
    p.add_argument("--source", default="synthetic:nyu-test?frames=300")
    p.add_argument("--variants", default=None, help="comma-separated (default: every variant with models)")
    p.add_argument("--models", default=None, help="model folder (default: the shipped models)")
    p.add_argument("--gap-ms", type=float, default=0.0, metavar="MS",
                   help="sleep this long before each frame, as between a camera's frames (default 0: back to back)")
    p.add_argument("--json", metavar="PATH")

    def main(args: argparse.Namespace) -> int:
        from hhpe.pipeline.bench import BenchError, stage_latencies
        from hhpe.pipeline.estimator import ModelSet, available_variants, create_estimator
        from hhpe.pipeline.measure import percentiles_ms
        from hhpe.replay.sources import open_source

        if not (np.isfinite(args.gap_ms) and 0 <= args.gap_ms <= 10_000):
            raise BenchError(f"--gap-ms must be between 0 and 10000, got {args.gap_ms}")

        src = open_source(args.source)
        frames = [src[i] for i in range(len(src))]
        models = ModelSet(args.models)
        results = {}
        for v in args.variants.split(",") if args.variants else available_variants(models):
            lat = stage_latencies(create_estimator(v, models), frames, warmup=10, gap_ms=args.gap_ms)
            results[v] = {k: percentiles_ms(x) for k, x in lat.items()}
            print(f"{v}:")
            for k, r in results[v].items():
                print(f"  {k:<14} p50 {r['p50_ms']:7.3f} ms   p90 {r['p90_ms']:7.3f} ms   ({r['n']} frames)")
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"source": args.source, "gap_ms": args.gap_ms, "results": results}, fh, indent=2)
        return 0

    return run_cli(main, p, argv)
