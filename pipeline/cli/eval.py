"""``hhpe-eval``: estimator variants over sources (:mod:`hhpe.pipeline.eval`), their tables
printed, their results written as JSON, a plot, overlay pictures or a manifest entry."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from hhpe.models.hand import HAND_SIDES
from hhpe.pipeline.cli import configure_logging, error_text
from hhpe.pipeline.cli.recipe import add_config_option, parse_command_line
from hhpe.pipeline.eval import (
    evaluate,
    fit_table,
    joint_tables,
    plot,
    pooled_fit,
    record_in_manifest,
    without_per_frame,
)
from hhpe.replay.errors import HhpeError


def build_parser() -> argparse.ArgumentParser:
    """hhpe-eval's options (``--config FILE.toml`` reads them from a recipe: hhpe.pipeline.cli.recipe)."""
    p = argparse.ArgumentParser(
        prog="hhpe-eval",
        description="Evaluate estimator variants: joint errors on sources with labels, and on every source the fit "
                    "of the estimated hand to the observed depth (IoU, depth residual, share explained; "
                    "docs/fit-measure.md), all there is on a source without labels (e.g. replay:png:DIR).")
    p.add_argument("--source", action="append", required=True,
                   help="source URI, with ground truth (e.g. synthetic:nyu-test: joint errors and fit) or without "
                        "(e.g. replay:png:DIR: the fit); repeat for several")
    p.add_argument("--variants", default=None,
                   help="comma-separated (default: every variant the model folder has, e.g. holi,holi_sa,hier_sa)")
    p.add_argument("--frames", type=int, default=None, help="evaluate the first N frames only")
    p.add_argument("--models", default=None, help="model folder (default: the shipped models)")
    p.add_argument("--json", help="write the results as JSON (one object, or a list for several sources)")
    p.add_argument("--per-frame", action="store_true",
                   help="with --json, keep each frame's fit measures (the fit's per_frame lists; by default only "
                        "the summaries are written)")
    p.add_argument("--plot", help="write the frames-within-D curves as PNG")
    p.add_argument("--record", metavar="KEY", default=None,
                   help="also write a summary into the model folder's manifest.json, as evaluation.KEY: "
                        "this command, and per source and variant the mean error, the frames within "
                        "20/30/40 mm, the bone-length error, the frames with no hand and the fit (IoU, depth "
                        "residual, share explained, frames fitted)")
    p.add_argument("--overlay", metavar="DIR", default=None,
                   help="also write overlay pictures (depth, estimated and true skeletons, a zoom on the hand) "
                        "as DIR/<source>/<variant>/<frame:06d>.png, and of the fit (observed depth, rendered model, "
                        "the two compared) as <frame:06d>.fit.png; see docs/overlays.md and docs/fit-measure.md")
    p.add_argument("--hand", choices=HAND_SIDES, default=None,
                   help="the hand in view (default: each source's, else right; mirrored to the networks' hand)")
    p.add_argument("--overlay-every", metavar="K", type=int, default=1,
                   help="with --overlay, a picture of every K-th frame (default 1: every frame)")
    p.add_argument("--fit-scale", choices=("model", "palm"), default="model",  # hhpe.pipeline.fit.SCALES
                   help="the fit's hand model for variants that estimate no hand scale: the model hand's "
                        "(default, the PSO's too) or the scale their palm joints imply")
    add_config_option(p)
    return p


def eval_main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = parse_command_line(p, argv)
    if args.record is not None and not args.record.replace("_", "").isalnum():
        p.error(f"--record {args.record!r}: a key of letters, digits and _")
    configure_logging()

    def progress_of(source: str) -> Callable[[int, int, float], None]:
        def show(done: int, n: int, seconds: float) -> None:
            print(f"\rhhpe-eval {source}: {done}/{n} frames, {seconds:.0f} s", end="" if done < n else "\n",
                  file=sys.stderr, flush=True)
        return show

    try:
        from hhpe.pipeline.estimator import ModelSet, available_variants

        variants = args.variants.split(",") if args.variants else available_variants(ModelSet(args.models))
        results = [evaluate(s, variants, frames=args.frames, models_dir=args.models, progress=progress_of(s),
                            overlay=args.overlay, overlay_every=args.overlay_every, hand=args.hand,
                            fit_scale=args.fit_scale)
                   for s in args.source]
        for r in results:
            print(f"{r['source']} ({r['frames']} frames{'' if r['labelled'] else ', no labels'})")
            if "overlays" in r:
                print(f"  {r['overlays']} overlay and {r['fit_overlays']} fit pictures in {r['overlay_dir']}")
            if r["labelled"]:
                print(joint_tables(r))
            print(fit_table([(v, m["fit"]) for v, m in r["variants"].items()]
                             + ([("(truth)", r["truth_fit"])] if "truth_fit" in r else [])))
        if len(results) > 1:
            print(f"all {len(results)} sources ({sum(r['frames'] for r in results)} frames)")
            print(fit_table(list(pooled_fit(results).items())))
        if args.json:
            out = results if args.per_frame else [without_per_frame(r) for r in results]
            Path(args.json).write_text(json.dumps(out[0] if len(out) == 1 else out, indent=2) + "\n")
        if args.plot:
            plot(results, args.plot)
        if args.record is not None:
            command = "hhpe-eval " + shlex.join(sys.argv[1:] if argv is None else list(argv))
            path = record_in_manifest(ModelSet(args.models), args.record, command, results)
            print(f"recorded as evaluation.{args.record} in {path}")
    except HhpeError as e:
        print(f"hhpe-eval: error: {error_text(e, p)}", file=sys.stderr)
        return 2
    return 0
