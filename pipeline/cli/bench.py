"""``hhpe-bench``: the full benchmark (:mod:`hhpe.pipeline.bench`), and its subcommands
``hhpe-bench estimator`` (per-stage times of the estimator alone), ``hhpe-bench stream`` (the
stream alone, :func:`hhpe.pipeline.cli.stream.bench_stream_main`) and ``hhpe-bench sources`` (the
renderer and the readers). ``hhpe-bench-estimator``, ``hhpe-bench-stream`` and
``hhpe-bench-sources``, the names of this release's predecessors, still run them, after one line on
stderr that names what to type instead; they go in the next release.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hhpe.pipeline.bench import DEFAULT_SOURCE, DEFAULT_VARIANTS, BenchError, run_bench, soak, table_text
from hhpe.pipeline.bench_sources import run_benchmarks
from hhpe.pipeline.cli import run_cli
from hhpe.pipeline.measure import machine, machine_line, percentiles_ms

# -- hhpe-bench ---------------------------------------------------------------------------------

def _ints(text: str) -> list[int]:
    try:
        values = [int(t) for t in text.split(",") if t]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers separated by commas, got {text!r}")
    return values


def bench_main(argv: Sequence[str] | None = None) -> int:
    """``hhpe-bench``: stages, end to end, cold start, RSS and the peers' inference, measured;
    ``hhpe-bench SUBCOMMAND ...`` runs one of :data:`SUBCOMMANDS` instead."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in SUBCOMMANDS:
        return SUBCOMMANDS[argv[0]].main(argv[1:], prog=f"hhpe-bench {argv[0]}")
    p = argparse.ArgumentParser(prog="hhpe-bench", epilog=_SUBCOMMANDS_HELP, formatter_class=_WholeNames, description=(
        "Measure the estimator (per-stage p50/p90/p99), the stream end to end (hhpe-stream --fast on a "
        "replay: latency, sustained fps, publish), cold start with an empty and a warm numba cache, peak "
        "RSS, and - a SPEED comparison only, random weights - the inference of the A2J, V2V-PoseNet and "
        "DeepPrior++ architectures through onnxruntime on this CPU. One thread unless --threads."))
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                   help=f"comma-separated; the first is the headline (default {','.join(DEFAULT_VARIANTS)})")
    p.add_argument("--source", default=DEFAULT_SOURCE, help=f"replay to run on (default {DEFAULT_SOURCE})")
    p.add_argument("--models", default=None, help="model folder (default: the shipped models)")
    p.add_argument("--frames", type=int, default=300, help="frames for the per-stage latencies (default 300)")
    p.add_argument("--e2e-frames", type=int, default=1000, help="frames through the stream (default 1000)")
    p.add_argument("--peers", default=None, help="comma-separated peers (default: a2j,v2v,deepprior); '' for none")
    p.add_argument("--peer-repeats", type=int, default=10, help="timed runs per peer (default 10)")
    p.add_argument("--threads", type=_ints, default=[1], help="intra-op threads for the peers, e.g. 1,2 (default 1)")
    p.add_argument("--gap-frames", type=int, default=150,
                   help="frames timed at a 30 fps camera's pace, of each of back to back, asleep and awake for "
                        "--spin-ms (default 150; 0: skip)")
    p.add_argument("--spin-ms", type=float, default=None,
                   help="the paced frames' awake window, ms (default: the stream's default --spin-ms)")
    p.add_argument("--no-cold-start", action="store_true", help="skip the cold/warm start processes")
    p.add_argument("--cold-frames", type=int, default=240, help="frames the cold-start processes stream (default 240)")
    p.add_argument("--soak", type=int, default=None, metavar="N",
                   help="instead: N frames through the stream, RSS growth after warm-up and unaccounted frames")
    p.add_argument("--soak-warmup", type=int, default=2000, metavar="N", help="soak warm-up frames (default 2000)")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")

    def main(args: argparse.Namespace) -> int:
        for name in ("frames", "e2e_frames", "peer_repeats", "cold_frames"):
            if getattr(args, name) < 1:
                raise BenchError(f"--{name.replace('_', '-')} must be >= 1")
        if args.gap_frames < 0:
            raise BenchError("--gap-frames must be >= 0")
        if args.json and not Path(args.json).resolve().parent.is_dir():
            raise BenchError(f"--json {args.json}: directory {Path(args.json).resolve().parent} does not exist")
        variants = [v for v in args.variants.split(",") if v]
        if not variants:
            raise BenchError("--variants: none given")

        def log(text: str) -> None:
            if not args.quiet:
                print(f"hhpe-bench: {text}", file=sys.stderr, flush=True)

        if args.soak is not None:
            if args.soak < 1:
                raise BenchError("--soak must be >= 1")
            log(f"soak: {args.soak} frames of {args.source} with {variants[0]} (hhpe-stream --fast --loop)")
            result = {"soak": soak(args.soak, variant=variants[0], source=args.source, warmup_frames=args.soak_warmup,
                                   models=args.models), "variant": variants[0], "source": args.source,
                      "machine": machine()}
            s = result["soak"]
            print(f"soak: {s['frames']} frames in {s['seconds']} s ({s['fps']} fps): published {s['published']}, "
                  f"dropped {sum(s['dropped'].values())}, unaccounted {s['unaccounted']}; RSS "
                  f"{s['rss_after_warmup_mb']} MB after {s['warmup_frames']} frames -> {s['rss_end_mb']} MB at the end "
                  f"({s['rss_growth_pct']:+.2f} %)")
            code = 0 if s["unaccounted"] == 0 else 1
        else:
            peers = None if args.peers is None else [n for n in args.peers.split(",") if n]
            result = run_bench(variants=variants, source=args.source, frames=args.frames, e2e_frames=args.e2e_frames,
                               peers=peers, peer_repeats=args.peer_repeats, threads=args.threads,
                               cold_start=not args.no_cold_start, cold_frames=args.cold_frames, models=args.models,
                               gap_frames=args.gap_frames, spin_ms=args.spin_ms, log=log)
            print(table_text(result))
            code = 0
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        return code

    return run_cli(main, p, argv)


# -- hhpe-bench sources ------------------------------------------------------------------------

def sources_main(argv: Sequence[str] | None = None, *, prog: str = "hhpe-bench sources") -> int:
    """``hhpe-bench sources``: frames per second of the renderer and the readers."""
    p = argparse.ArgumentParser(prog=prog, description=(
        "Measure frames per second of the synthetic renderer (labelled 640x480 frames, one core) "
        "and of the dataset and recording readers."))
    p.add_argument("--frames", type=int, default=600, help="frames per measurement (each repeated 3 times)")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    p.add_argument("--nyu", metavar="ROOT", help="also time the NYU reader on a real dataset")
    p.add_argument("--icvl", metavar="ROOT", help="also time the ICVL reader on a real dataset")
    p.add_argument("--msra", metavar="ROOT", help="also time the MSRA reader on a real dataset")

    def main(args: argparse.Namespace) -> int:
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


# -- hhpe-bench estimator ----------------------------------------------------------------------

def estimator_main(argv: Sequence[str] | None = None, *, prog: str = "hhpe-bench estimator") -> int:
    """``hhpe-bench estimator``: per-stage inference time of a variant on rendered frames."""
    p = argparse.ArgumentParser(prog=prog, description=(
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


# -- the subcommands, and their names of the last release -----------------------------------------

class Subcommand(NamedTuple):
    main: Callable[..., int]   # (argv, *, prog) -> exit code
    what: str


def _stream_main(argv: Sequence[str] | None, *, prog: str) -> int:
    from hhpe.pipeline.cli.stream import bench_stream_main  # the stream's modules, only for this one

    return bench_stream_main(argv, prog=prog)


SUBCOMMANDS: dict[str, Subcommand] = {
    "estimator": Subcommand(estimator_main, "per-stage inference time of estimator variants on a source"),
    "stream": Subcommand(_stream_main, "the stream alone (hhpe-stream --fast): end-to-end latency, sustained fps"),
    "sources": Subcommand(sources_main, "frames per second of the renderer and the dataset and recording readers"),
}
_SUBCOMMANDS_HELP = ("Subcommands, each with its own options (hhpe-bench SUBCOMMAND --help): "
                     + "; ".join(f"'hhpe-bench {name}': {s.what}" for name, s in SUBCOMMANDS.items())
                     + ". Without one, hhpe-bench runs the full benchmark with the options above.")


class _WholeNames(argparse.HelpFormatter):
    """argparse's help, its paragraphs wrapped at spaces only: ``hhpe-bench`` stays one word."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return textwrap.fill(" ".join(text.split()), width, initial_indent=indent, subsequent_indent=indent,
                             break_on_hyphens=False)


def _deprecated(old: str, subcommand: str, argv: Sequence[str] | None) -> int:
    """The last release's ``old`` command: one line on stderr, then ``hhpe-bench subcommand`` under
    its old name (its output, flags and exit codes as they were)."""
    print(f"{old}: deprecated, and gone in the next release: type 'hhpe-bench {subcommand}' instead "
          "(the same options)", file=sys.stderr, flush=True)
    return SUBCOMMANDS[subcommand].main(argv, prog=old)


def bench_estimator_alias(argv: Sequence[str] | None = None) -> int:
    """``hhpe-bench-estimator``: the deprecated name of ``hhpe-bench estimator``."""
    return _deprecated("hhpe-bench-estimator", "estimator", argv)


def bench_stream_alias(argv: Sequence[str] | None = None) -> int:
    """``hhpe-bench-stream``: the deprecated name of ``hhpe-bench stream``."""
    return _deprecated("hhpe-bench-stream", "stream", argv)


def bench_sources_alias(argv: Sequence[str] | None = None) -> int:
    """``hhpe-bench-sources``: the deprecated name of ``hhpe-bench sources``."""
    return _deprecated("hhpe-bench-sources", "sources", argv)
