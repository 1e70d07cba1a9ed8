"""ONNX graphs of three peer architectures, for a speed comparison only (``hhpe-bench``).

    python -m hhpe.models.peers [--out models/peers]      # needs the train extra (onnx)

writes ``a2j.onnx``, ``v2v.onnx``, ``deepprior.onnx`` and ``peers.json``. The graphs are the
published architectures at their published input sizes; they are **not** trained models and
compute nothing useful. Their weights are not in the files: every weight and bias is an
initializer whose data is marked *external* (``peers.weights``, a file that is never written),
so the shipped graphs stay a few tens of KB. At run time ``hhpe.pipeline.bench`` makes
deterministic random weights (numpy, fixed seed, He-scaled) of the shapes in ``peers.json``
and hands them to onnxruntime with ``SessionOptions.add_external_initializers``: they are then
ordinary constant initializers, so onnxruntime's graph optimisations (conv + activation fusion,
the NCHWc blocked layout) apply as they would to a trained model. Weights passed as graph
*inputs* instead lose the NCHWc layout (checked with onnxruntime 1.32), which would slow the
peers down unfairly.

Batch normalisation is folded: each convolution carries a bias and no BatchNorm node, which is
what constant folding does to a trained network at inference. Joints J = 14 (NYU's evaluation
set) for all three.

- **A2J** (Xiong et al., ICCV 2019): a ResNet-50 backbone on a 1 × 176 × 176 depth crop, layer4
  at stride 1 (output stride 16: 11 × 11 features); the anchor classification head on layer3
  (1024 channels) and the offset and depth heads on layer4 (2048 channels), each four 3 × 3
  convolutions of 256 channels and an output convolution; 16 anchors per feature position
  (11 · 11 · 16 = 1936, one every 4 pixels); the joints are the softmax-weighted sums over the
  anchors → (1, 14, 3).
- **V2V-PoseNet** (Moon et al., CVPR 2018): its 3D encoder–decoder on 1 × 88³ voxels, as in
  the authors' PyTorch code: a 7³ convolution (16), pooling, three residual blocks (32), an
  encoder–decoder with two poolings (64, 128 channels), skip connections and transposed 3D
  convolutions back to 44³, two 1³ convolutions and the output layer → (1, 14, 44, 44, 44) heatmaps.
- **DeepPrior++** (Oberweger & Lepetit, ICCVW 2017): a ResNet on a 1 × 128 × 128 crop: a 5 × 5
  convolution (32), 2 × 2 max-pooling, four residual stages of 64, 128, 256 and 256 filters, each
  halving the resolution (two basic residual blocks, the first with a strided 1 × 1 projection),
  two fully connected layers of 1024, the 30-dimensional linear prior and the output → (1, 14, 3).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

N_JOINTS = 14
OPSET = 17
WEIGHTS_FILE = "peers.weights"


class Graph:
    """A tiny ONNX graph builder: every weight an external-data initializer, recorded in ``params``."""

    def __init__(self, name: str) -> None:
        from onnx import TensorProto, helper

        self.helper, self.tp = helper, TensorProto
        self.name = name
        self.nodes: list = []
        self.inits: list = []
        self.params: list[dict] = []   # name, shape, fan_in (0: a bias, initialised to zero)
        self._offset = 0
        self._n = 0

    def _fresh(self, stem: str) -> str:
        self._n += 1
        return f"{stem}_{self._n}"

    def param(self, stem: str, shape: tuple[int, ...], fan_in: int) -> str:
        name = self._fresh(stem)
        t = self.tp(name=name, data_type=self.tp.FLOAT, dims=list(shape))
        nbytes = int(np.prod(shape)) * 4
        t.data_location = self.tp.EXTERNAL
        for key, value in (("location", WEIGHTS_FILE), ("offset", str(self._offset)), ("length", str(nbytes))):
            entry = t.external_data.add()
            entry.key, entry.value = key, value
        self._offset += nbytes
        self.inits.append(t)
        self.params.append({"name": name, "shape": list(shape), "fan_in": fan_in})
        return name

    def const(self, stem: str, value: np.ndarray) -> str:
        """A small constant embedded in the graph (shapes, anchor grids)."""
        from onnx import numpy_helper

        name = self._fresh(stem)
        self.inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def op(self, op_type: str, inputs: list[str], **attrs) -> str:
        out = self._fresh(op_type.lower())
        self.nodes.append(self.helper.make_node(op_type, inputs, [out], **attrs))
        return out

    def conv(self, x: str, cin: int, cout: int, k: int, *, stride: int = 1, dims: int = 2, relu: bool = True,
             pad: int | None = None) -> str:
        """Convolution with bias (BN folded), optionally followed by ReLU."""
        p = k // 2 if pad is None else pad
        w = self.param("w", (cout, cin) + (k,) * dims, cin * k**dims)
        b = self.param("b", (cout,), 0)
        y = self.op("Conv", [x, w, b], kernel_shape=[k] * dims, strides=[stride] * dims, pads=[p] * (2 * dims))
        return self.op("Relu", [y]) if relu else y

    def deconv(self, x: str, cin: int, cout: int, *, dims: int = 3) -> str:
        """Transposed convolution, kernel 2 stride 2, with bias, then ReLU."""
        w = self.param("w", (cin, cout) + (2,) * dims, cin * 2**dims)
        b = self.param("b", (cout,), 0)
        return self.op("Relu", [self.op("ConvTranspose", [x, w, b], kernel_shape=[2] * dims, strides=[2] * dims)])

    def maxpool(self, x: str, k: int, *, stride: int | None = None, pad: int = 0, dims: int = 2) -> str:
        return self.op("MaxPool", [x], kernel_shape=[k] * dims, strides=[stride or k] * dims, pads=[pad] * (2 * dims))

    def add_relu(self, a: str, b: str) -> str:
        return self.op("Relu", [self.op("Add", [a, b])])

    def dense(self, x: str, cin: int, cout: int, *, relu: bool = True) -> str:
        w = self.param("w", (cout, cin), cin)
        b = self.param("b", (cout,), 0)
        y = self.op("Gemm", [x, w, b], transB=1)
        return self.op("Relu", [y]) if relu else y

    def model(self, input_shape: tuple[int, ...], output: str, output_shape: tuple[int, ...]):
        h = self.helper
        self.nodes.append(h.make_node("Identity", [output], ["output"]))
        g = h.make_graph(self.nodes, self.name,
                         [h.make_tensor_value_info("input", self.tp.FLOAT, list(input_shape))],
                         [h.make_tensor_value_info("output", self.tp.FLOAT, list(output_shape))],
                         initializer=self.inits)
        m = h.make_model(g, opset_imports=[h.make_opsetid("", OPSET)], producer_name="hhpe.models.peers")
        m.ir_version = 9
        return m


# -- A2J -----------------------------------------------------------------------------------------

def _bottleneck(g: Graph, x: str, cin: int, width: int, stride: int) -> str:
    out = width * 4
    y = g.conv(x, cin, width, 1)
    y = g.conv(y, width, width, 3, stride=stride)
    y = g.conv(y, width, out, 1, relu=False)
    skip = g.conv(x, cin, out, 1, stride=stride, relu=False) if (stride != 1 or cin != out) else x
    return g.add_relu(y, skip)


def _head(g: Graph, x: str, cin: int, cout: int) -> str:
    y = x
    for i in range(4):
        y = g.conv(y, cin if i == 0 else 256, 256, 3)
    return g.conv(y, 256, cout, 3, relu=False)


def a2j() -> tuple[Graph, object, dict]:
    size, stride, per_side = 176, 16, 4
    g = Graph("a2j_resnet50_176")
    x = g.conv("input", 1, 64, 7, stride=2)
    x = g.maxpool(x, 3, stride=2, pad=1)
    cin = 64
    layer3 = None
    for width, blocks, s in ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 1)):   # layer4 at stride 1
        for i in range(blocks):
            x = _bottleneck(g, x, cin, width, s if i == 0 else 1)
            cin = width * 4
        if width == 256:
            layer3 = x
    fh = size // stride
    anchors = fh * fh * per_side**2
    J = N_JOINTS
    cls = _head(g, layer3, 1024, per_side**2 * J)
    reg = _head(g, x, 2048, per_side**2 * J * 2)
    dep = _head(g, x, 2048, per_side**2 * J)

    def flat(t: str, shape: tuple[int, ...]) -> str:
        return g.op("Reshape", [g.op("Transpose", [t], perm=[0, 2, 3, 1]), g.const("shape", np.array(shape, np.int64))])

    w = g.op("Softmax", [flat(cls, (1, anchors, J))], axis=1)                         # (1, A, J)
    # Anchor positions, pixels of the 176 × 176 crop: 4 × 4 per 16-pixel cell, every 4 pixels.
    cell = (np.arange(per_side) * (stride // per_side) + stride // per_side / 2 - 0.5)
    ay, ax = np.meshgrid(np.arange(fh) * stride, np.arange(fh) * stride, indexing="ij")
    oy, ox = np.meshgrid(cell, cell, indexing="ij")
    grid = np.stack([(ax[..., None, None] + ox).reshape(-1), (ay[..., None, None] + oy).reshape(-1)], axis=-1)
    grid = grid.reshape(fh, fh, per_side * per_side, 2).reshape(anchors, 1, 2).astype(np.float32)
    xy = g.op("Add", [flat(reg, (1, anchors, J, 2)), g.const("anchors", grid)])      # (1, A, J, 2)
    xy = g.op("ReduceSum", [g.op("Mul", [xy, g.op("Unsqueeze", [w, g.const("axis", np.array([3], np.int64))])]),
                            g.const("axis", np.array([1], np.int64))], keepdims=0)     # (1, J, 2)
    d = g.op("ReduceSum", [g.op("Mul", [flat(dep, (1, anchors, J)), w]), g.const("axis", np.array([1], np.int64))],
             keepdims=1)                                                               # (1, 1, J)
    d = g.op("Transpose", [d], perm=[0, 2, 1])                                         # (1, J, 1)
    out = g.op("Concat", [xy, d], axis=2)
    return g, g.model((1, 1, size, size), out, (1, J, 3)), {
        "title": "A2J (ResNet-50 backbone, 176×176)", "input": [1, 1, size, size], "output": [1, J, 3],
        "cite": "Xiong et al., A2J: Anchor-to-Joint Regression Network, ICCV 2019"}


# -- V2V-PoseNet -----------------------------------------------------------------------------------

def _res3d(g: Graph, x: str, cin: int, cout: int) -> str:
    y = g.conv(x, cin, cout, 3, dims=3)
    y = g.conv(y, cout, cout, 3, dims=3, relu=False)
    skip = x if cin == cout else g.conv(x, cin, cout, 1, dims=3, relu=False)
    return g.add_relu(y, skip)


def v2v() -> tuple[Graph, object, dict]:
    size = 88
    g = Graph("v2v_posenet_88")
    x = g.conv("input", 1, 16, 7, dims=3)                 # front layers
    x = g.maxpool(x, 2, dims=3)
    x = _res3d(g, x, 16, 32)
    x = _res3d(g, x, 32, 32)
    x = _res3d(g, x, 32, 32)                               # 44³ × 32
    skip1 = _res3d(g, x, 32, 32)                           # encoder–decoder
    e = _res3d(g, g.maxpool(x, 2, dims=3), 32, 64)         # 22³ × 64
    skip2 = _res3d(g, e, 64, 64)
    e = _res3d(g, g.maxpool(e, 2, dims=3), 64, 128)        # 11³ × 128
    e = _res3d(g, e, 128, 128)                             # mid
    d = _res3d(g, e, 128, 128)
    d = g.op("Add", [g.deconv(d, 128, 64), skip2])         # 22³
    d = _res3d(g, d, 64, 64)
    d = g.op("Add", [g.deconv(d, 64, 32), skip1])          # 44³
    x = _res3d(g, d, 32, 32)                               # back layers
    x = g.conv(x, 32, 32, 1, dims=3)
    x = g.conv(x, 32, 32, 1, dims=3)
    out = g.conv(x, 32, N_JOINTS, 1, dims=3, relu=False)
    half = size // 2
    return g, g.model((1, 1, size, size, size), out, (1, N_JOINTS, half, half, half)), {
        "title": "V2V-PoseNet (3D encoder–decoder, 88³ voxels)", "input": [1, 1, size, size, size],
        "output": [1, N_JOINTS, half, half, half],
        "cite": "Moon, Chang, Lee, V2V-PoseNet, CVPR 2018"}


# -- DeepPrior++ -----------------------------------------------------------------------------------

def _basic(g: Graph, x: str, cin: int, cout: int, stride: int) -> str:
    y = g.conv(x, cin, cout, 3, stride=stride)
    y = g.conv(y, cout, cout, 3, relu=False)
    skip = g.conv(x, cin, cout, 1, stride=stride, relu=False) if (stride != 1 or cin != cout) else x
    return g.add_relu(y, skip)


def deepprior() -> tuple[Graph, object, dict]:
    size = 128
    g = Graph("deepprior_pp_128")
    x = g.conv("input", 1, 32, 5)
    x = g.maxpool(x, 2)                                    # 64²
    cin = 32
    for cout in (64, 128, 256, 256):                       # 32², 16², 8², 4²
        x = _basic(g, x, cin, cout, 2)
        x = _basic(g, x, cout, cout, 1)
        cin = cout
    side = size // 2 // 16
    x = g.op("Flatten", [x], axis=1)
    x = g.dense(x, 256 * side * side, 1024)
    x = g.dense(x, 1024, 1024)
    x = g.dense(x, 1024, 30, relu=False)                   # the pose prior (a linear bottleneck)
    x = g.dense(x, 30, N_JOINTS * 3, relu=False)
    out = g.op("Reshape", [x, g.const("shape", np.array([1, N_JOINTS, 3], np.int64))])
    return g, g.model((1, 1, size, size), out, (1, N_JOINTS, 3)), {
        "title": "DeepPrior++ (ResNet, 128×128)", "input": [1, 1, size, size], "output": [1, N_JOINTS, 3],
        "cite": "Oberweger, Lepetit, DeepPrior++, ICCV Workshops 2017"}


PEERS = {"a2j": a2j, "v2v": v2v, "deepprior": deepprior}


def write_peers(out: Path) -> dict:
    """Write every peer graph and ``peers.json`` into ``out``; returns the JSON written."""
    import onnx

    out.mkdir(parents=True, exist_ok=True)
    meta: dict = {"format": "hhpe-peers", "version": 1, "opset": OPSET, "joints": N_JOINTS,
                  "note": "speed comparison only: published architectures with random weights (BN folded)",
                  "peers": {}}
    for name, build in PEERS.items():
        graph, model, info = build()
        onnx.checker.check_model(_without_external_data(model))
        data = model.SerializeToString()
        path = out / f"{name}.onnx"
        path.write_bytes(data)
        meta["peers"][name] = {**info, "file": path.name, "sha256": hashlib.sha256(data).hexdigest(),
                               "parameters": int(sum(np.prod(p["shape"]) for p in graph.params)),
                               "weights": graph.params}
    (out / "peers.json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta


def _without_external_data(model):
    """A copy of ``model`` whose external weights are empty inline tensors, for onnx.checker
    (which insists that the external file exists)."""
    import onnx

    m = onnx.ModelProto()
    m.CopyFrom(model)
    for t in m.graph.initializer:
        if t.data_location == onnx.TensorProto.EXTERNAL:
            t.data_location = onnx.TensorProto.DEFAULT
            del t.external_data[:]
            t.raw_data = bytes(4 * int(np.prod(t.dims)))
    return m


if __name__ == "__main__":   # the command lives in hhpe.models.cli.peers
    from hhpe.models.cli.peers import main

    raise SystemExit(main())
