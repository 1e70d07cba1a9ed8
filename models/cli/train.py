"""``hhpe-train``: its options (``--config FILE.toml`` reads them from a recipe) and its run, from
rendering the data to the exported INT8 models (the training itself: :mod:`hhpe.models.train`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from hhpe.models import nets, train
from hhpe.models.data import Dataset, render_chunks
from hhpe.models.hand import HAND_SIDES
from hhpe.models.train import (
    LOSSES,
    Cascade,
    Progress,
    Trainer,
    _files,
    data_specs,
    log,
    parse_domains,
    refine_of,
    resumed_refine,
    resumed_widths,
    stage_names,
    train_hier_sa,
    train_holi,
    train_holi_derot,
    train_holi_sa,
)
from hhpe.pipeline.cli import configure_logging
from hhpe.pipeline.cli.recipe import add_config_option, parse_command_line
from hhpe.replay.synthetic import EMITTERS


def _domain_arg(spec: str) -> str:
    try:
        return ",".join(parse_domains(spec))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def parse_refine(spec: str, parser: argparse.ArgumentParser) -> tuple[dict[int, int], dict[int, int]]:
    """``"1=1:64,3=1"`` → ({1: 1, 3: 1}, {1: 64}): each layer's K_l, and the hidden width of the
    layers whose refinement stages are given one; anything else is a usage error naming the item."""
    out: dict[int, int] = {}
    widths: dict[int, int] = {}
    for item in filter(None, spec.split(",")):
        layer, _, rest = item.partition("=")
        k, colon, h = rest.partition(":")
        if (layer not in ("1", "2", "3") or not k.isdigit() or not 0 <= int(k) <= nets.MAX_REFINE
                or (colon and not (h.isdigit() and 8 <= int(h) <= 4096))):
            parser.error(f"--refine: {item!r} is not L=K or L=K:H with L in 1-3, K in 0-{nets.MAX_REFINE} "
                         "and H (the stages' hidden width) in 8-4096")
        out[int(layer)] = int(k)
        if colon:
            widths[int(layer)] = int(h)
    return out, widths


def build_parser() -> argparse.ArgumentParser:
    """hhpe-train's options (``--config FILE.toml`` reads them from a recipe: hhpe.pipeline.cli.recipe)."""
    p = argparse.ArgumentParser(prog="hhpe-train", description=train.__doc__.split("\n\n")[0])
    p.add_argument("--workdir", type=Path, required=True, help="data, checkpoints and exports go here")
    p.add_argument("--frames", type=int, default=60000,
                   help="training frames to render; 0: none, only export (every stage of --variants "
                        "must be trained already, e.g. with --from-models)")
    p.add_argument("--val-frames", type=int, default=2000)
    p.add_argument("--variants", default="hier_sa,holi,holi_sa,holi_derot")
    p.add_argument("--epochs", default="default=4", help="e.g. default=4,hier_sa.init=6")
    p.add_argument("--samples-per-epoch", type=int, default=40000)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--workers", type=int, default=2, help="processes that render the data")
    p.add_argument("--refine", default="", metavar="L=K[:H],...",
                   help=f"refinement stages K_l (at most {nets.MAX_REFINE}) of finger layers L, e.g. 3=1; "
                        f"L=K:H gives them a hidden layer of H (default {nets.HIDDEN}), e.g. 1=1:64; "
                        "none by default")
    p.add_argument("--no-context", dest="context", action="store_false",
                   help="the finger layers' stages that start from scratch in this run take their patches "
                        "alone, as in the paper; by default they also take the kinematic context (their "
                        "anchor's depth, the five anchors around it); a stage with a checkpoint keeps what "
                        "it was trained with")
    p.add_argument("--loss", choices=sorted(LOSSES), default="mse",
                   help="the loss of the joint regressions trained in this run: mse (the mean squared "
                        "error), distance (the mean Euclidean distance, the evaluation's metric) or worst "
                        "(half the mean distance, half each frame's largest distance of the joints the "
                        "stage predicts: the frames-within-D curve counts a frame by its worst joint); "
                        "default mse")
    p.add_argument("--restart-lr", type=float, default=None, metavar="LR",
                   help="a trained stage asked for more epochs starts a new cosine schedule at LR over "
                        "those epochs (after a short warm-up); default: it continues its schedule "
                        "stretched to the new total, from where that is")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoints in --workdir")
    p.add_argument("--hand", choices=HAND_SIDES, default=None,
                   help="the hand the renderer draws for training, recorded in the manifest (default: the "
                        "hand of the networks --from-models or --resume continue, else right)")
    p.add_argument("--emitter", choices=EMITTERS, default="both",
                   help="the rendered sensor's emitter (projector, second camera) on either side at random "
                        "(both, the default: a hand mirrored at run time then sees the shadows it trained on), "
                        "on each preset's side (fixed), or on the other side (other: a left hand drawn so is "
                        "the exact mirror image of a right hand as the preset's sensor sees it, the data for "
                        "left-hand networks that run mirrored on right hands)")
    p.add_argument("--domain", type=_domain_arg, default="classic", metavar="DOMAIN[,DOMAIN]",
                   help="what the training data is drawn from: classic (the default: the presets' sensors, "
                        "scenes and distances, hands scaled 0.9-1.1) or wide (a new hand, arm, sensor and scene "
                        "per frame, wider poses and distances; hhpe.replay.domain, docs/renderer.md), or a comma "
                        "list (classic,wide: the frames shared equally among them); recorded with each chunk in "
                        "cascade.json's data")
    p.add_argument("--from-models", type=Path, default=None, metavar="DIR",
                   help="start from the networks of a model folder (its manifest.json and ONNX files, "
                        "e.g. the shipped models/weights): each becomes a checkpoint in --workdir, "
                        "trained for the epochs its manifest gives, unless one is there already; "
                        "implies --resume, and --refine defaults to the folder's refinement stages")
    p.add_argument("--export", type=Path, default=None, help="export ONNX + INT8 models to this folder")
    p.add_argument("--weights", choices=("auto", "uint8", "int7"), default="auto",
                   help="the INT8 models' weights: auto (uint8 for the networks on the whole crop, int8 on "
                        "7 bits for the crop networks), or one format for all; both are free of int16 "
                        "saturation on x86 CPUs without VNNI")
    add_config_option(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """``hhpe-train``."""
    p = build_parser()
    args = parse_command_line(p, argv)
    configure_logging()
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    epochs = {k: int(v) for k, v in (item.split("=") for item in args.epochs.split(","))}
    refine, widths = parse_refine(args.refine, p)
    if args.frames < 0 or args.val_frames < 2:
        p.error(f"--frames {args.frames} --val-frames {args.val_frames}: at least 0 and 2")
    if args.restart_lr is not None and not 0 < args.restart_lr <= 1:
        p.error(f"--restart-lr {args.restart_lr}: a learning rate in (0, 1]")
    source_training = None
    if args.from_models is not None:
        from hhpe.models.from_onnx import checkpoints_from_models
        from hhpe.pipeline.estimator import ModelError, ModelSet

        try:
            source = ModelSet(args.from_models)
            checkpoints_from_models(args.from_models, args.workdir, widths)
            manifest = source.manifest
            names, source_training = manifest["models"], {**manifest.get("training", {}), "hand": source.hand}
        except ModelError as e:
            p.error(f"--from-models: {e}")
        refine = {**refine_of(names), **refine}
        args.resume = True
    previous = args.workdir / "cascade.json"
    earlier = json.loads(previous.read_text()) if args.resume and previous.is_file() else {}
    refine = resumed_refine(refine, earlier)
    widths = resumed_widths(widths, earlier)
    # Networks trained on one hand continue on that hand: the other is a mirror image they never saw.
    # (A work folder from before the hand was recorded was rendered with left hands: the renderer's
    # hand model was a left hand's then.)
    known = (source_training or {}).get("hand") or (earlier.get("hand", "left") if earlier else None)
    if known is not None and args.hand not in (None, known):
        p.error(f"--hand {args.hand}: the networks this run continues were trained on {known} hands")
    hand = args.hand or known or "right"
    variants = args.variants.split(",")
    if args.frames == 0:
        probe = Trainer(args.workdir, None, None, epochs=epochs)
        pending = [n for n in stage_names(variants, refine) if probe.trained(n, args.resume) is None]
        if pending:
            p.error(f"--frames 0: nothing to train on, and {', '.join(pending)} not trained to the epochs "
                    "asked in --workdir (--resume, --from-models)")
    train_specs, val_specs = data_specs(args.frames, args.val_frames, hand=hand, emitter=args.emitter,
                                        domain=args.domain)
    data_dir = args.workdir / "data"
    bar = Progress("render data", len(train_specs) + len(val_specs))
    paths = render_chunks(train_specs + val_specs, data_dir, workers=args.workers,
                          progress=lambda a, b: bar.update(a))
    names = {s.name for s in val_specs}
    val = Dataset.load([q for q in paths if q.name in names])
    # --frames 0: nothing trains (checked above); the stages' predictions are keyed on val alone.
    train = Dataset.load([q for q in paths if q.name not in names]) if train_specs else val
    log.info(f"data: {len(train)} training and {len(val)} validation frames with a located hand")
    t = Trainer(args.workdir, train, val, batch=args.batch, epochs=epochs,
                samples_per_epoch=args.samples_per_epoch, previous_b=earlier.get("b", {}),
                loss=args.loss, restart_lr=args.restart_lr)
    cascade = Cascade()
    if "hier_sa" in variants:
        train_hier_sa(t, args.resume, cascade, refine, widths, context=args.context)
    hier_params = nets.parameter_count(*[m for k, m in cascade.nets.items() if k.startswith("hier_sa")])
    # Baselines with about Hier_SA's parameter budget: widen Holi's hidden layer to match.
    hidden = nets.HIDDEN
    resumed_holi = args.resume and _files(args.workdir / "ckpt" / "holi")[1].is_file() and previous.is_file()
    if hier_params and not resumed_holi:
        base = nets.parameter_count(nets.Regressor(63, hidden=1)) - 64
        hidden = max(256, int((hier_params - base) / (nets.MultiRes().features + 64)))
    elif previous.is_file():
        # Baselines trained on their own, or resumed: keep the width the earlier run matched to
        # Hier_SA (a checkpoint fixes it).
        hidden = int(json.loads(previous.read_text()).get("holi_hidden", hidden))
    if "holi" in variants or "holi_sa" in variants:
        train_holi(t, args.resume, cascade, hidden)
    if "holi_sa" in variants:
        train_holi_sa(t, args.resume, cascade)
    if "holi_derot" in variants:
        train_holi_derot(t, args.resume, cascade)
    record = {"train_frames": len(train), "val_frames": len(val), "data": [s.__dict__ for s in train_specs + val_specs],
              "hand": hand, "domain": args.domain}
    held = source_training or (earlier if "data" in earlier else None)
    if not train_specs and held:
        # Nothing trained here: the models' training record is that of the folder they came from
        # (or of the run that trained this work folder), what came before it included.
        record = {"train_frames": held.get("train_frames"), "val_frames": len(val), "data": held.get("data"),
                  "hand": hand, **({"continued_from": held["continued_from"]} if "continued_from" in held else {})}
    elif source_training:
        # Trained here, from a folder's networks: what those had been trained on, too.
        record["continued_from"] = {"models": str(args.from_models), **source_training}
    elif "continued_from" in earlier:
        # Resumed in a work folder that a --from-models run began.
        record["continued_from"] = earlier["continued_from"]
    (args.workdir / "cascade.json").write_text(json.dumps(
        {"b": cascade.b, "holi_hidden": hidden, "hidden": cascade.hidden, "context": sorted(cascade.context),
         "params": {k: nets.parameter_count(m) for k, m in cascade.nets.items()}, **record},
        indent=2, default=list) + "\n")
    if args.export:
        from hhpe.models.export import export_cascade

        export_cascade(cascade, val, args.export, workdir=args.workdir, weights=args.weights)
    return 0




