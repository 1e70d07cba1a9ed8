"""Run-time estimators: the ONNX cascades of hhpe.models, driven by numba crops (no torch).

Variants (a registry, so ``--variant hier_sa`` is a lookup):

- ``hier_sa``     the paper's Hier_SA: layer 0 (initialiser + K0 = 1 spatial-attention
                  refinement on Λ), then layers 1–3 on rotated multi-resolution patches centred
                  on the previous layer's joints, the five fingers of a layer in one call.
- ``holi``        one CNN for the whole pose.
- ``holi_derot``  a CNN for the in-plane rotation, then a CNN on the de-rotated crop.
- ``holi_sa``     Holi's pose refined joint by joint with spatial attention on its Λ.

Every variant returns an :class:`Estimate` in the camera frame (mm, y down), or status
``no_hand`` when the localiser finds none. Model files are checked against the manifest's
sha256 before they are loaded.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.pipeline.attention import attention_matrix, from_attention, in_plane_angle, warp
from hhpe.pipeline.segment import DEFAULT_LOCATE, HandLocator, LocateConfig
from hhpe.replay.errors import HhpeError

MANIFEST = "manifest.json"


class ModelError(HhpeError):
    """A model file that is missing, altered (sha256 mismatch) or not loadable."""


def default_models_dir() -> Path:
    """The models shipped in the package (``hhpe/models/weights``)."""
    return Path(str(resources.files("hhpe.models") / "weights"))


class ModelSet:
    """The exported networks of one folder and its manifest; sessions are made on first use."""

    def __init__(self, directory: str | Path | None = None) -> None:
        self.directory = Path(directory) if directory is not None else default_models_dir()
        path = self.directory / MANIFEST
        try:
            self.manifest = json.loads(path.read_text())
        except FileNotFoundError:
            raise ModelError(f"{path}: no model manifest (train and export models with hhpe-train)") from None
        except (OSError, ValueError) as e:
            raise ModelError(f"{path}: unreadable manifest ({e})") from None
        if self.manifest.get("format") != "hhpe-models":
            raise ModelError(f"{path}: not an hhpe model manifest")
        self._sessions: dict = {}

    @property
    def b(self) -> dict[str, float]:
        return self.manifest["b"]

    def has(self, name: str) -> bool:
        return name in self.manifest["models"]

    def verify(self, name: str) -> Path:
        """The path of model ``name`` after checking its sha256 against the manifest."""
        entry = self.manifest["models"].get(name)
        if entry is None:
            raise ModelError(f"{self.directory / MANIFEST}: no model {name!r}")
        path = self.directory / entry["file"]
        try:
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError as e:
            raise ModelError(f"{path}: cannot read model ({e.strerror or e})") from None
        if digest != entry["sha256"]:
            raise ModelError(f"{path}: sha256 {digest[:12]}… does not match the manifest's "
                             f"{entry['sha256'][:12]}…; refusing to load it")
        return path

    def session(self, name: str):
        if name not in self._sessions:
            import onnxruntime as ort

            path = self.verify(name)
            o = ort.SessionOptions()
            o.intra_op_num_threads = 1
            o.inter_op_num_threads = 1
            o.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            try:
                s = ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime raises its own exception types
                raise ModelError(f"{path}: onnxruntime cannot load it ({e})") from None
            self._sessions[name] = s
        return self._sessions[name]


@dataclass(frozen=True)
class Estimate:
    """One frame's result. ``joints_mm`` (21, 3) float32 camera frame, NaN when ``no_hand``."""

    status: str
    joints_mm: np.ndarray
    variant: str
    latency_ms: dict[str, float] = field(default_factory=dict)
    centre_mm: np.ndarray | None = None
    degraded: tuple[str, ...] = ()


NO_JOINTS = np.full((21, 3), np.nan, dtype=np.float32)
NO_JOINTS.flags.writeable = False


def _diag(heads: np.ndarray) -> np.ndarray:
    """(K, K, 3) per-crop outputs of every head → (K, 3): head k for crop k."""
    k = np.arange(heads.shape[0])
    return heads[k, k % heads.shape[1]]


def _apply(A: np.ndarray, b: float, prev: np.ndarray, res: np.ndarray) -> np.ndarray:
    out = np.empty_like(prev)
    out[:, :2] = from_attention(A, np.column_stack([res[:, :2], np.zeros(len(res))])[:, None])[:, 0, :2]
    out[:, 2] = prev[:, 2] + b * res[:, 2]
    return out


class Estimator:
    """Base of the variants: localisation and crop, then ``_pose`` in crop coordinates."""

    name = "estimator"
    required: tuple[str, ...] = ()

    def __init__(self, models: ModelSet | None = None, locate: LocateConfig = DEFAULT_LOCATE) -> None:
        self.models = models or ModelSet()
        crop = self.models.manifest["crop"]
        if float(crop["cube_mm"]) != locate.cube_mm:
            locate = LocateConfig(**{**locate.__dict__, "cube_mm": float(crop["cube_mm"])})
        self.locator = HandLocator(locate, size=int(crop["size"]))
        self.size = int(crop["size"])
        for name in self.required:
            self.models.session(name)  # verify and load up front: errors at start, not mid-stream
        self._img = np.empty((self.size, self.size), dtype=np.float32)

    def __call__(self, depth_mm: np.ndarray, intrinsics: Intrinsics) -> Estimate:
        lat: dict[str, float] = {}
        t0 = t = time.perf_counter()
        centre = self.locator.locate(depth_mm, intrinsics)
        now = time.perf_counter()
        lat["segment"] = (now - t) * 1e3
        if centre is None:
            lat["total"] = (now - t0) * 1e3
            return Estimate("no_hand", NO_JOINTS, self.name, lat)
        t = now
        crop = self.locator.crop(depth_mm, intrinsics, centre, out=self._img)
        x = crop.image[None, None]
        now = time.perf_counter()
        lat["crops"] = (now - t) * 1e3
        joints_crop = self._pose(x, lat)
        joints = crop.to_camera(joints_crop).astype(np.float32)
        lat["total"] = (time.perf_counter() - t0) * 1e3
        return Estimate("ok", joints, self.name, lat, centre)

    def _run(self, name: str, x: np.ndarray) -> list[np.ndarray]:
        return self.models.session(name).run(None, {"input": np.ascontiguousarray(x, dtype=np.float32)})

    def _pose(self, x: np.ndarray, lat: dict[str, float]) -> np.ndarray:
        raise NotImplementedError


def _timed(lat: dict[str, float], key: str, t: float) -> float:
    now = time.perf_counter()
    lat[key] = lat.get(key, 0.0) + (now - t) * 1e3
    return now


class HierSA(Estimator):
    name = "hier_sa"
    required = ("hier_sa.init", "hier_sa.ref0", "hier_sa.l1", "hier_sa.l2", "hier_sa.l3")

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        m = self.models.manifest
        self._lam = np.empty((6, 48, m["lambda_crop"], m["lambda_crop"]), dtype=np.float32)
        self._patch = np.empty((3, 5, 1, m["patch"], m["patch"]), dtype=np.float32)

    def _layer0(self, x: np.ndarray, lat: dict[str, float]) -> tuple[np.ndarray, float]:
        t = time.perf_counter()
        j, lam = self._run("hier_sa.init", x)
        t = _timed(lat, "layer0.onnx", t)
        s0 = j.reshape(6, 3).astype(np.float64)
        theta = float(in_plane_angle(s0[0, :2], s0[3, :2]))
        b = self.models.b["hier_sa.ref0"]
        A = attention_matrix(np.full(6, theta), s0[:, :2], b)
        warp(lam, np.zeros(6, dtype=np.int64), A, 0.0, self._lam)
        t = _timed(lat, "layer0.crops", t)
        res = _diag(self._run("hier_sa.ref0", self._lam)[0])
        t = _timed(lat, "layer0.onnx", t)
        s0 = _apply(A, b, s0, res)
        return s0, theta

    def _pose(self, x: np.ndarray, lat: dict[str, float]) -> np.ndarray:
        s0, theta = self._layer0(x, lat)
        out = np.empty((21, 3))
        out[:6] = s0
        levels = [x, x.reshape(1, 1, 32, 2, 32, 2).mean(axis=(3, 5)),
                  x.reshape(1, 1, 16, 4, 16, 4).mean(axis=(3, 5))]
        prev = s0[1:6]
        zeros = np.zeros(5, dtype=np.int64)
        for layer in (1, 2, 3):
            t = time.perf_counter()
            b = self.models.b[f"hier_sa.l{layer}"]
            for level, src in enumerate(levels):
                A = attention_matrix(np.full(5, theta), prev[:, :2], b * 2**level)
                warp(np.ascontiguousarray(src, dtype=np.float32), zeros, A, 1.0, self._patch[level])
            A = attention_matrix(np.full(5, theta), prev[:, :2], b)
            p = np.concatenate([self._patch[0], self._patch[1], self._patch[2]], axis=1)
            t = _timed(lat, f"layer{layer}.crops", t)
            res = _diag(self._run(f"hier_sa.l{layer}", p)[0])
            t = _timed(lat, f"layer{layer}.onnx", t)
            prev = _apply(A, b, prev, res)
            out[5 * layer + 1: 5 * layer + 6] = prev
        return out


class Holi(Estimator):
    name = "holi"
    required = ("holi",)

    def _pose(self, x: np.ndarray, lat: dict[str, float]) -> np.ndarray:
        t = time.perf_counter()
        j = self._run("holi", x)[0].reshape(21, 3).astype(np.float64)
        _timed(lat, "holistic", t)
        return j


class HoliSA(Estimator):
    name = "holi_sa"
    required = ("holi", "holi_sa.ref")

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        c = self.models.manifest["lambda_crop"]
        self._lam = np.empty((21, 48, c, c), dtype=np.float32)

    def _pose(self, x: np.ndarray, lat: dict[str, float]) -> np.ndarray:
        t = time.perf_counter()
        j, lam = self._run("holi", x)
        s = j.reshape(21, 3).astype(np.float64)
        t = _timed(lat, "holistic", t)
        b = self.models.b["holi_sa.ref"]
        A = attention_matrix(np.full(21, float(in_plane_angle(s[0, :2], s[3, :2]))), s[:, :2], b)
        warp(lam, np.zeros(21, dtype=np.int64), A, 0.0, self._lam)
        res = _diag(self._run("holi_sa.ref", self._lam)[0])
        s = _apply(A, b, s, res)
        _timed(lat, "refine", t)
        return s


class HoliDerot(Estimator):
    name = "holi_derot"
    required = ("holi_derot.rot", "holi_derot.pose")

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._derot = np.empty((1, 1, self.size, self.size), dtype=np.float32)

    def _pose(self, x: np.ndarray, lat: dict[str, float]) -> np.ndarray:
        t = time.perf_counter()
        cs = self._run("holi_derot.rot", x)[0][0]
        A = attention_matrix(np.array([np.arctan2(cs[1], cs[0])]), np.zeros((1, 2)), 1.0)
        warp(np.ascontiguousarray(x, dtype=np.float32), np.zeros(1, dtype=np.int64), A, 1.0, self._derot)
        t = _timed(lat, "rotation", t)
        j = self._run("holi_derot.pose", self._derot)[0].reshape(21, 3).astype(np.float64)
        out = from_attention(A[0], j)
        _timed(lat, "holistic", t)
        return out


ESTIMATORS: dict[str, Callable[..., Estimator]] = {
    "hier_sa": HierSA, "holi": Holi, "holi_sa": HoliSA, "holi_derot": HoliDerot,
}


def register_estimator(name: str) -> Callable:
    def deco(factory):
        ESTIMATORS[name] = factory
        return factory
    return deco


def available_variants(models: ModelSet | None = None) -> list[str]:
    """The variants whose networks are all in ``models`` (default: the shipped ones)."""
    models = models or ModelSet()
    return [n for n, f in sorted(ESTIMATORS.items()) if all(models.has(r) for r in getattr(f, "required", ()))]


def create_estimator(name: str, models: ModelSet | None = None, **kwargs) -> Estimator:
    """An estimator variant by name (``hier_sa``, ``holi``, ``holi_derot``, ``holi_sa``, ...)."""
    if name not in ESTIMATORS:
        raise HhpeError(f"unknown variant {name!r}; known: {', '.join(sorted(ESTIMATORS))}")
    return ESTIMATORS[name](models, **kwargs)
