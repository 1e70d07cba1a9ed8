"""Export the trained cascades to ONNX (fixed opset), quantise them statically to INT8 (QDQ,
calibrated on rendered frames), compare INT8 with fp32, and write the manifest.

Run time (``hhpe.pipeline.estimator``) only ever sees the ONNX files and the manifest.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections import Counter
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from hhpe.models import nets
from hhpe.models.data import Dataset, decode_image
from hhpe.models.train import Cascade, in_plane_angle, kinematic_context, lambda_crops, load_state, patches

log = logging.getLogger(__name__)

OPSET = 17
MANIFEST = "manifest.json"


def load_cascade(workdir: Path) -> Cascade:
    """The trained nets of ``workdir`` (checkpoints marked done) with their Φ scales."""
    meta = json.loads((workdir / "cascade.json").read_text())
    c = Cascade(b=dict(meta["b"]), hidden={k: int(v) for k, v in meta.get("hidden", {}).items()},
                context=set(meta.get("context", [])))
    widths = {**c.hidden, "holi": int(meta["holi_hidden"])}
    for name in nets.STAGES:
        ckpt = workdir / "ckpt" / name
        js = Path(f"{ckpt}.json")
        record = json.loads(js.read_text()) if js.is_file() else {}
        if record.get("done"):
            # The kinematic context as the stage was trained: its checkpoint's record says.
            with_context = bool(record.get("context", name in c.context))
            if with_context:
                c.context.add(name)
            m = nets.build(name, hidden=widths.get(name), context=with_context)
            load_state(ckpt, m, None)
            c.nets[name] = m.eval()
    return c


def stage_inputs(c: Cascade, val: Dataset, n: int = 256) -> dict[str, dict[str, np.ndarray]]:
    """Representative inputs of every network ({input name: array}), made by running the torch
    cascade on ``n`` frames."""
    idx = np.arange(min(n, len(val)))
    x = torch.from_numpy(decode_image(val.image[idx]))[:, None]
    fine = torch.from_numpy(decode_image(val.fine[idx]))[:, None]
    out: dict[str, np.ndarray] = {}
    with torch.no_grad():
        for name, m in c.nets.items():
            if isinstance(m, nets.Regressor):
                out[name] = {"input": x.numpy()}
        if "hier_sa.init" in c.nets:
            j, lam = c.nets["hier_sa.init"](x)
            s0 = j.view(-1, 6, 3)
            out["hier_sa.ref0"] = {"input": lambda_crops(lam, in_plane_angle(s0), s0, c.b["hier_sa.ref0"])[0].numpy()}
            truth = torch.from_numpy(val.joints[idx])
            th = in_plane_angle(s0)
            # Layers 1-3: patches around the true previous layer, and for a layer's refinement
            # stages around its own true joints (representative for calibration).
            for layer in (1, 2, 3):
                for name in (n for n in c.nets if n.startswith(f"hier_sa.l{layer}")):
                    j0 = 5 * layer - 4 if name == f"hier_sa.l{layer}" else 5 * layer + 1
                    anchors = truth[:, j0:j0 + 5]
                    p, A = patches(x, fine, th, anchors, c.b[name])
                    out[name] = {"input": p.numpy()}
                    if nets.uses_context(c.nets[name]):
                        out[name]["context"] = kinematic_context(A, anchors, c.b[name]).numpy()
        if "holi_sa.ref" in c.nets:
            j, lam = c.nets["holi"](x)
            s = j.view(-1, 21, 3)
            out["holi_sa.ref"] = {"input": lambda_crops(lam, in_plane_angle(s), s, c.b["holi_sa.ref"])[0].numpy()}
    return out


def export_onnx(model: torch.nn.Module, example: dict[str, np.ndarray], path: Path) -> None:
    """``model`` to ONNX with the inputs of ``example`` ({name: array}: "input", and "context" for
    a stage that takes the kinematic context), batch size free."""
    model.eval()
    regressor = isinstance(model, nets.Regressor)
    names_out = ["joints", "lambda"] if regressor else ["heads"]
    names_in = list(example)
    torch.onnx.export(model, tuple(torch.from_numpy(example[k][:1]) for k in names_in), str(path),
                      opset_version=OPSET, input_names=names_in, output_names=names_out, dynamo=False,
                      dynamic_axes={**{k: {0: "n"} for k in names_in}, **{k: {0: "n"} for k in names_out}})


class _Reader(CalibrationDataReader):
    def __init__(self, data: dict[str, np.ndarray], batch: int = 16) -> None:
        n = len(next(iter(data.values())))
        self.items = [{k: v[i:i + batch] for k, v in data.items()} for i in range(0, n, batch)]
        self.i = 0

    def get_next(self):
        if self.i >= len(self.items):
            return None
        self.i += 1
        return self.items[self.i - 1]


#: The weights' 8-bit format per kind of network, both free of int16 saturation on x86 without
#: VNNI (AVX2, AVX-512F/BW), where onnxruntime's U8S8 kernels add pairs of uint8 × int8 products
#: in int16 (VPMADDUBSW): with full-range int8 weights (127 × 255 × 2 > 32767) models that were
#: right on a VNNI machine gave a median error of 60 mm on one without it, where torch with the
#: same (dequantised) weights was right. ``uint8`` (U8U8, no saturation) for the networks on the
#: whole crop (one frame a call: as fast as int8 there, and 7-bit weights cost the initialiser the
#: most accuracy); ``int7`` (int8 on 7 bits, -64…64: 64 × 255 × 2 fits) for the crop networks,
#: whose batched calls U8S8 runs markedly faster than U8U8. Measured with hhpe-eval and
#: hhpe-bench; docs/training.md, "INT8 weights and the CPU".
WEIGHTS = {"whole_crop": "uint8", "crops": "int7"}


#: ``hhpe-train --weights``: the formats above, or one for every network.
WEIGHT_CHOICES = ("auto", "uint8", "int7")


def weight_format(model: torch.nn.Module, choice: str = "auto") -> str:
    if choice != "auto":
        return choice
    return WEIGHTS["whole_crop" if isinstance(model, nets.Regressor) else "crops"]


def quantize(fp32: Path, int8: Path, calib: dict[str, np.ndarray], weights: str = "int7") -> None:
    """Static QDQ, per channel, uint8 activations; ``weights`` ``uint8`` or ``int7`` (see WEIGHTS).
    With int8 activations (S8S8) the initialiser's first convolutions and poolings stayed fp32
    around QDQ pairs and ran markedly slower, for the same outputs."""
    if weights not in ("uint8", "int7"):
        raise ValueError(f"weights {weights!r}: uint8 or int7")
    pre = fp32.with_suffix(".pre.onnx")
    quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=True)
    quantize_static(str(pre), str(int8), _Reader(calib), quant_format=QuantFormat.QDQ, per_channel=True,
                    reduce_range=weights == "int7", activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QUInt8 if weights == "uint8" else QuantType.QInt8)
    pre.unlink()


def session(path: Path) -> ort.InferenceSession:
    o = ort.SessionOptions()
    o.intra_op_num_threads = 1
    o.inter_op_num_threads = 1
    o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _stage_history(workdir: Path, name: str) -> dict:
    """Epochs and losses of a stage's training, from its checkpoint's JSON."""
    js = workdir / "ckpt" / f"{name}.json"
    if not js.is_file():
        return {}
    h = json.loads(js.read_text()).get("history", [])
    losses = Counter(e.get("loss", "mse") for e in h)   # epochs recorded before --loss existed were mse
    return {"epochs": len(h), "final_val_loss": h[-1]["val_loss"] if h else None, "loss_epochs": dict(losses)}


def export_cascade(c: Cascade, val: Dataset, out_dir: Path, *, workdir: Path, keep_fp32: bool = False,
                   weights: str = "auto") -> dict:
    """Write ``<net>.int8.onnx`` for every trained net and ``manifest.json`` into ``out_dir``;
    ``weights``: a name in WEIGHT_CHOICES."""
    out_dir.mkdir(parents=True, exist_ok=True)
    fp32_dir = workdir / "fp32"
    fp32_dir.mkdir(parents=True, exist_ok=True)
    inputs = stage_inputs(c, val)
    meta = json.loads((workdir / "cascade.json").read_text()) if (workdir / "cascade.json").is_file() else {}
    models = {}
    for name, m in c.nets.items():
        x = {k: v.astype(np.float32) for k, v in inputs[name].items()}
        f32 = fp32_dir / f"{name}.onnx"
        i8 = out_dir / f"{name}.int8.onnx"
        export_onnx(m, x, f32)
        fmt = weight_format(m, weights)
        quantize(f32, i8, x, fmt)
        a, b = session(f32), session(i8)
        ya, yb = a.run(None, x)[0], b.run(None, x)[0]
        if keep_fp32:
            (out_dir / f"{name}.fp32.onnx").write_bytes(f32.read_bytes())
        models[name] = {
            "file": i8.name,
            "sha256": sha256(i8),
            "inputs": [{"name": i.name, "shape": i.shape, "type": i.type} for i in b.get_inputs()],
            "outputs": [{"name": o.name, "shape": o.shape, "type": o.type} for o in b.get_outputs()],
            "parameters": nets.parameter_count(m),
            "fp32_bytes": 4 * nets.parameter_count(m),
            "weights": fmt,
            "int8_vs_fp32_mean_abs_output": float(np.abs(ya - yb).mean()),
            "training": _stage_history(workdir, name),
        }
        log.info(f"export {name}: int8 vs fp32 mean |Δoutput| {models[name]['int8_vs_fp32_mean_abs_output']:.5f}")
    manifest = {
        "format": "hhpe-models", "version": 1, "opset": OPSET,
        # The hand the renderer drew in training: the run time mirrors the other one to it. A work
        # folder from before the hand was recorded was rendered with left hands.
        "hand": meta.get("hand", "left"),
        "quantisation": "static INT8 QDQ, per channel (uint8 activations; weights uint8, or int8 on 7 bits: "
                        "each model's 'weights')",
        "crop": {"size": nets.IMAGE, "fine": nets.FINE, "cube_mm": 300.0}, "lambda": nets.LAMBDA,
        "lambda_crop": nets.LAMBDA_CROP, "patch": nets.PATCH, "patch_levels": list(nets.PATCH_LEVELS), "b": c.b,
        "models": models,
        "training": {**{k: meta.get(k) for k in ("train_frames", "val_frames", "data")},
                     **({"continued_from": meta["continued_from"]} if "continued_from" in meta else {})},
        "evaluation": {},
    }
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    # The fp32 models with a manifest of their own, so hhpe-eval --models WORK/fp32 can compare.
    fp32 = json.loads(json.dumps(manifest))
    fp32["quantisation"] = "none (fp32)"
    for name, entry in fp32["models"].items():
        f = fp32_dir / f"{name}.onnx"
        entry["file"], entry["sha256"] = f.name, sha256(f)
    (fp32_dir / MANIFEST).write_text(json.dumps(fp32, indent=2) + "\n")
    return manifest
