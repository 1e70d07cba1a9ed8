"""Checkpoints from exported models: ``hhpe-train --from-models DIR``.

The networks of a model folder (``manifest.json`` and its ONNX files: the shipped
``models/weights``, or an export's fp32 folder) become the checkpoints of a training workdir, so
that training continues from them: fine-tuning the shipped models on other data (NYU, ICVL, MSRA)
or more epochs of some stages, without the run that made them. An INT8 model's weights are
dequantised (``(q - zero_point) * scale``, per channel): the weights the INT8 model computes with,
which an export quantises again to the same grid. The optimiser's moments are not in a model
file; a stage trained on starts them at zero.

Each checkpoint records the epochs and losses the manifest gives (``training.epochs``,
``loss_epochs``: the order of the losses is not recorded there, squared error first), the Φ
scale b the stage was trained with and where it came from (``from_models``). ``cascade.json`` gets
the manifest's b and the widths of the sized stages' hidden layers, read from the weights.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from hhpe.models import nets
from hhpe.models.train import _files, save_state
from hhpe.pipeline.estimator import ModelError, ModelSet

log = logging.getLogger(__name__)


def onnx_weights(path: Path) -> dict[str, np.ndarray]:
    """The initialisers of ONNX file ``path`` as float32 arrays by name: fp32 ones as they are, the
    QDQ quantised ones (``<name>_quantized`` with ``_scale`` and ``_zero_point``, per channel on axis 0,
    the bias's scale named ``<name>_quantized_scale``) dequantised under ``<name>``."""
    import onnx
    from onnx import numpy_helper

    try:
        model = onnx.load(str(path))
    except Exception as e:  # onnx raises its own types (DecodeError …)
        raise ModelError(f"{path}: not a readable ONNX model ({e})") from None
    init = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    out: dict[str, np.ndarray] = {}
    for name, q in init.items():
        if not name.endswith("_quantized"):
            continue
        base = name[: -len("_quantized")]
        scale = init.get(f"{name}_scale", init.get(f"{base}_scale"))
        zero = init.get(f"{name}_zero_point", init.get(f"{base}_zero_point"))
        if scale is None or zero is None:
            raise ModelError(f"{path}: quantised initialiser {name!r} has no scale or zero point")
        shape = (-1,) + (1,) * (q.ndim - 1) if scale.ndim == 1 and q.ndim > 1 else scale.shape
        out[base] = ((q.astype(np.float64) - zero.astype(np.float64).reshape(shape))
                     * scale.astype(np.float64).reshape(shape)).astype(np.float32)
    for name, v in init.items():
        if name not in out and v.dtype == np.float32:
            out[name] = v
    return out


def _hidden(name: str, weights: dict[str, np.ndarray], path: Path) -> int | None:
    """The width of a sized stage's hidden layer (its head's first linear layer), else None."""
    if name not in nets.SIZED:
        return None
    probe = nets.build(name)
    first = next(k for k, v in probe.state_dict().items() if k.startswith("head.") and v.dim() == 2)
    if first not in weights:
        raise ModelError(f"{path}: no weight {first!r} for stage {name!r}")
    return int(weights[first].shape[0])


def _history(entry: dict) -> list[dict]:
    t = entry.get("training") or {}
    epochs = int(t.get("epochs") or 0)
    counts = dict(t.get("loss_epochs") or {"mse": epochs})
    losses = [loss for loss in ("mse", "distance") for _ in range(int(counts.pop(loss, 0)))]
    losses += [loss for loss, n in counts.items() for _ in range(int(n))]
    losses = (losses + ["mse"] * epochs)[:epochs]
    hist = [{"epoch": i, "loss": loss, "train_loss": None, "val_loss": None, "imported": True}
            for i, loss in enumerate(losses)]
    if hist:
        hist[-1]["val_loss"] = t.get("final_val_loss")
    return hist


def checkpoints_from_models(models_dir: Path, workdir: Path, widths: dict[int, int] | None = None) -> list[str]:
    """Write ``workdir/ckpt/<name>`` for every network of ``models_dir`` that has no checkpoint
    there yet, and ``workdir/cascade.json`` when it has none. Returns the
    names written. A network whose weights do not fit its stage's definition is a ``ModelError``
    naming the file and the weight. ``widths`` ({layer: H}, ``--refine L=K:H``): a layer's
    refinement stage of another hidden width in the folder is not imported (it trains from scratch
    at H), and says so."""
    import torch

    ms = ModelSet(models_dir)
    ckpt = workdir / "ckpt"
    ckpt.mkdir(parents=True, exist_ok=True)
    written, hidden, holi_hidden, context = [], {}, None, []
    for name, entry in ms.manifest["models"].items():
        if name not in nets.STAGES:
            raise ModelError(f"{ms.directory / 'manifest.json'}: unknown network {name!r}")
        path = ms.verify(name)
        weights = onnx_weights(path)
        width = _hidden(name, weights, path)
        with_context = "context" in {i.name for i in ms.session(name).get_inputs()}
        if with_context:
            context.append(name)
        if width is not None and name == "holi":
            holi_hidden = width
        elif width is not None and width != nets.HIDDEN:   # as training records them: the widths given
            hidden[name] = width
        if _files(ckpt / name)[1].is_file():
            continue
        lk = nets.refinement_of(name)
        if lk is not None and widths and lk[0] in widths and widths[lk[0]] != width:
            log.info(f"{name}: not imported ({path} has hidden width {width}, this run builds "
                     f"{widths[lk[0]]}): it trains from scratch")
            continue
        model = nets.build(name, hidden=width, context=with_context)
        state = {}
        for k, like in model.state_dict().items():
            w = weights.get(k)
            if w is None:
                raise ModelError(f"{path}: no weight {k!r} for stage {name!r}")
            if tuple(w.shape) != tuple(like.shape):
                raise ModelError(f"{path}: weight {k!r} has shape {tuple(w.shape)}, stage {name!r} "
                                 f"needs {tuple(like.shape)}")
            state[k] = torch.from_numpy(np.array(w, np.float32))
        model.load_state_dict(state)
        hist = _history(entry)
        meta = {"epoch": len(hist) - 1, "history": hist, "done": True, "context": with_context,
                "from_models": {"dir": str(ms.directory), "file": entry["file"], "sha256": entry["sha256"]}}
        if name in ms.b:
            meta["b"] = float(ms.b[name])
        save_state(ckpt / name, model, None, meta)
        written.append(name)
        log.info(f"{name}: checkpoint from {path} ({len(hist)} epochs)")
    cascade = workdir / "cascade.json"
    if not cascade.is_file():
        meta = {"b": dict(ms.b), "hidden": hidden, "context": context, "from_models": str(ms.directory)}
        if holi_hidden is not None:
            meta["holi_hidden"] = holi_hidden
        cascade.write_text(json.dumps(meta, indent=2) + "\n")
    return written
