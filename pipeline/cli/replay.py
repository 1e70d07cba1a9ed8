"""``hhpe-replay --source URI [--overlay DIR]``: play a source and show what it holds."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

import numpy as np

from hhpe.pipeline.cli import run_cli
from hhpe.replay.errors import SettingError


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

