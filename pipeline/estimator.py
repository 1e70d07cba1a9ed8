"""Run-time estimators: the ONNX cascades of hhpe.models, driven by numba crops (no torch).

Variants (a registry, so ``--variant hier_sa`` is a lookup):

- ``hier_sa``     the paper's Hier_SA: layer 0 (initialiser + K0 = 1 spatial-attention
                  refinement on Λ), then layers 1–3 on rotated multi-resolution patches centred
                  on the previous layer's joints, the five fingers of a layer in one call, and
                  the K_l refinement stages ``hier_sa.l<L>.ref<k>`` the models have (patches
                  around the layer's own estimate).
- ``holi``        one CNN for the whole pose.
- ``holi_derot``  a CNN for the in-plane rotation, then a CNN on the de-rotated crop.
- ``holi_sa``     Holi's pose refined joint by joint with spatial attention on its Λ.

- ``hybr_hier_sa`` the paper's Hybr_Hier_SA: Hier_SA with the partial PSO of
                  :mod:`hhpe.pipeline.pso` after every layer; the next layer crops around the
                  PSO's joints, and the output is a real hand (the model's bone lengths, every
                  angle within its limits).

Each variant declares the options its spec may carry (``Estimator.options``:
``hybr_hier_sa?generations=3``); :func:`create_estimator` parses them. The diagnostics of
``hhpe-eval`` (``?oracle=``, ``?skip=``) are not run-time options: they live in
:mod:`hhpe.pipeline.diagnostics`, which builds them on these classes through two hooks,
:meth:`HierSA._pass_on` and :meth:`HierSA._select_stages`.

The hand's size (``?cube_scale=``, ``hier_sa`` and ``hybr_hier_sa``): the networks were trained
on crops of a ``crop.cube_mm`` cube, so a hand much bigger or smaller than the model hand fills
its crop unlike anything they saw. ``cube_scale=S`` crops every frame with the cube × S;
``cube_scale=auto`` learns S from the hand. While it learns, each frame runs layer 0 alone on
the crop, takes the Umeyama scale of its palm against the model's palm (mm), and when it
differs by more than ``SCALE_TOLERANCE`` crops again with the cube scaled by it and looks
again: a palm within ``SCALE_CONSISTENT`` of the model's in the new crop confirms it (and
refines it); one still far from it means the first look was wrong (a big hand cut off by the
cube looks small), and the frame keeps its cube. The cascade runs on that crop; the palm of
the result joins a window. After ``SCALE_FRAMES`` posed frames the median is held
(``Estimate.cube_mm`` says what each frame used) until :meth:`Estimator.forget_hand` (or
``reset``, a new stream). ``hhpe-eval`` on independent frames forgets the hand before each
frame, so every frame is measured and cropped again.

Every variant returns an :class:`Estimate` in the camera frame (mm, y down): status ``ok``,
``degraded`` (a deadline cut work short; ``degraded`` says what), ``no_hand`` (the localiser
found none) or ``no_pose`` (the PSO found the CNN's palm unusable; ``reason`` says why). Model
files are checked against the manifest's sha256 before they are loaded.

Deadlines (``est(depth, K, deadline=t)``, ``t`` in ``time.perf_counter()`` seconds), the
degradation policy, checked before each stage of the hierarchy:

1. Hybr_Hier_SA runs as many PSO generations as the time left allows (measured per
   generation), down to none (the kinematic projection of the CNN's joints):
   ``"pso_generations:L=G"`` for layer L.
2. When the deadline has passed before a layer's CNN, that layer and the ones after it are
   not run: Hybr_Hier_SA holds them at the last good frame's joint angles
   (``"layers_from_last_pose:L-3"``; straight fingers before any good frame,
   ``"layers_neutral:L-3"``); Hier_SA keeps the last good frame's bone vectors
   (``"layers_from_last_pose:L-3"``), or runs them when it has no last frame.
3. The holistic variants are one network: nothing to cut.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import ClassVar

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import (
    DEFAULT_SHAPE,
    HAND_SIDES,
    JOINT_PARENT,
    LAYER_JOINTS,
    LAYER_ROWS,
    N_JOINTS,
    HandShape,
    layer_slice,
)
from hhpe.models.kinematic_fit import PoseFitter
from hhpe.pipeline.attention import (
    CONTEXT,
    attend,
    attention_matrix,
    from_attended,
    from_attention,
    in_plane_angle,
    kinematic_context,
    pyramid,
    warp,
)
from hhpe.pipeline.mirror import HandMirror
from hhpe.pipeline.pso import DEFAULT_PSO, NoValidPose, PartialPSO, PSOConfig, palm_scale
from hhpe.pipeline.segment import DEFAULT_LOCATE, HandCrop, HandLocator, LocateConfig, check_depth
from hhpe.replay.errors import HhpeError

MANIFEST = "manifest.json"


#: The crop cube's scale against the models' ``crop.cube_mm``: its range, the change a look must
#: find to crop again, the second look's agreement, and the frames whose median is held (module
#: docstring, *The hand's size*).
CUBE_SCALES = (0.7, 1.4)
SCALE_TOLERANCE = 0.04
SCALE_CONSISTENT = 0.12
SCALE_FRAMES = 30


class VariantOptionError(HhpeError, ValueError):
    """A variant option out of its range (``hier_sa?cube_scale=3``), or a hand that is neither
    right nor left."""


class UnknownVariantError(HhpeError):
    """A variant name the registry does not hold."""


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
        hand = self.manifest.get("hand")
        if hand not in HAND_SIDES:
            raise ModelError(f"{path}: the manifest does not say which hand its networks were trained on "
                             f"(\"hand\": \"right\" or \"left\"; it has {hand!r}); a run time that guesses "
                             "would estimate every hand as its mirror image")
        #: the hand the networks know (what the renderer drew in training): ``right`` or ``left``
        self.hand: str = hand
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


def _flag(v: str) -> bool:
    if v not in ("0", "1"):
        raise ValueError(v)
    return v == "1"


def _crops_option(v: str) -> str:
    if v not in CROPS_ON:
        raise ValueError(f"crops must be one of {', '.join(CROPS_ON)}")
    return v


#: What ``hybr_hier_sa``'s next layer crops around (``?crops=``): the midpoint of the layer's CNN
#: joints and the kinematic hand's (default: the best of the three on rendered and on real frames,
#: docs/architecture.md), the CNN's own joints, or the kinematic hand placed so far (the paper's
#: hierarchy).
CROPS_ON = ("mid", "cnn", "hand")


def _scale_option(v: str) -> float | str:
    return v if v == "auto" else float(v)


#: Levenberg-Marquardt steps of ``hybr_hier_sa``'s whole-hand fits (models/kinematic_fit.py),
#: the number every measurement in docs/architecture.md and the README was made with.
FIT_ITERS = 4

#: What ``hhpe.pipeline.diagnostics`` adds to a spec; create_estimator says so when given one.
DIAGNOSTIC_OPTIONS = ("oracle", "skip")
#: The partial PSO's options (fields of PSOConfig) of ``hybr_hier_sa``, parsed.
PSO_OPTIONS: dict[str, Callable[[str], object]] = {
    "particles": int, "generations": int, "seed": int,
    **{k: _flag for k in ("data", "surface", "collision", "temporal")},
    **{k: float for k in ("data_weight", "data_finger_weight", "data_sigma_mm", "data_tau_mm",
                          "collision_sigma_mm", "temporal_sigma")},
    "data_points": int,
}


@dataclass(frozen=True)
class Estimate:
    """One frame's result. ``joints_mm`` (21, 3) float32 camera frame, NaN when ``no_hand`` or
    ``no_pose``. The PSO variants also give ``pose`` (52,) φ of a hand of side ``hand``,
    ``pso_energy`` (E = P·Q of each layer's optimum) and the ``hand_scale`` their hand model used.
    ``hand``: the hand the estimator was told it sees (the networks' own, or mirrored to it)."""

    status: str
    joints_mm: np.ndarray
    variant: str
    latency_ms: dict[str, float] = field(default_factory=dict)
    centre_mm: np.ndarray | None = None
    degraded: tuple[str, ...] = ()
    pso_energy: tuple[float, ...] = ()
    pose: np.ndarray | None = None
    hand_scale: float | None = None
    reason: str | None = None
    hand: str = "right"
    cube_mm: float | None = None


NO_JOINTS = np.full((N_JOINTS, 3), np.nan, dtype=np.float32)
NO_JOINTS.flags.writeable = False


def _diag(heads: np.ndarray) -> np.ndarray:
    """(K, K, 3) per-crop outputs of every head → (K, 3): head k for crop k."""
    k = np.arange(heads.shape[0])
    return heads[k, k % heads.shape[1]]


class Estimator:
    """Base of the variants: localisation and crop, then ``_pose`` in crop coordinates.

    ``hand``: the hand in view, ``right`` or ``left``. When it is not the hand the networks were
    trained on (``ModelSet.hand``), every frame is mirrored in the camera's x before the
    networks see it and the result mirrored back (:mod:`hhpe.pipeline.mirror`; its cost is the
    ``mirror`` latency): everything in between (localiser, crops, networks, the PSO's hand
    model ``self.shape``) works in the networks' hand.
    """

    name = "estimator"
    required: tuple[str, ...] = ()
    uses_fine = False   # whether the variant's networks read the fine crop (when the models have one)
    #: the options a spec of this variant may carry (``name?key=value``): key → parser of the value
    options: ClassVar[dict[str, Callable[[str], object]]] = {}

    @classmethod
    def configure(cls, options: dict) -> dict:
        """Parsed ``options`` → keyword arguments of the constructor (ValueError: a bad combination)."""
        return options

    def __init__(self, models: ModelSet | None = None, locate: LocateConfig = DEFAULT_LOCATE, *,
                 hand: str = "right", cube_scale: float | str = 1.0) -> None:
        self.models = models or ModelSet()
        if hand not in HAND_SIDES:
            raise VariantOptionError(f"hand must be right or left, got {hand!r}")
        self.hand = hand
        #: the hand model of the networks' side (the PSO fits it)
        self.shape = DEFAULT_SHAPE.with_side(self.models.hand)
        self.mirror = HandMirror() if hand != self.models.hand else None
        crop = self.models.manifest["crop"]
        if float(crop["cube_mm"]) != locate.cube_mm:
            locate = LocateConfig(**{**locate.__dict__, "cube_mm": float(crop["cube_mm"])})
        self.locator = HandLocator(locate, size=int(crop["size"]))
        self.size = int(crop["size"])
        for name in self.required:
            self.models.session(name)  # verify and load up front: errors at start, not mid-stream
        self._img = np.empty((self.size, self.size), dtype=np.float32)
        fine = int(crop.get("fine", 0)) if self.uses_fine else 0
        self._fine = np.empty((fine, fine), dtype=np.float32) if fine else None
        self._init_cube_scale(cube_scale)

    def __call__(self, depth_mm: np.ndarray, intrinsics: Intrinsics, deadline: float | None = None) -> Estimate:
        """The hand pose in ``depth_mm``; ``deadline`` (``time.perf_counter()`` s) applies the
        degradation policy of the module docstring.

        Raises:
            DepthFrameError: ``depth_mm`` is not a uint16 image of the intrinsics' size.
        """
        if self.mirror is None:
            return self._estimate_frame(depth_mm, intrinsics, deadline, {}, time.perf_counter())
        t0 = time.perf_counter()
        check_depth(depth_mm, intrinsics)
        depth_mm, intrinsics = self.mirror.depth_in(depth_mm, intrinsics)
        lat = {"mirror": (time.perf_counter() - t0) * 1e3}
        est = self._estimate_frame(depth_mm, intrinsics, deadline, lat, t0)
        t = time.perf_counter()
        est = self.mirror.estimate_out(est)
        est.latency_ms["mirror"] += (time.perf_counter() - t) * 1e3
        est.latency_ms["total"] = (time.perf_counter() - t0) * 1e3
        return est

    def _estimate_frame(self, depth_mm: np.ndarray, intrinsics: Intrinsics, deadline: float | None,
                        lat: dict[str, float], t0: float) -> Estimate:
        """``__call__`` in the networks' hand: ``lat`` gets each stage's ms, from ``t0``."""
        t = time.perf_counter()
        centre = self.locator.locate(depth_mm, intrinsics)
        now = time.perf_counter()
        lat["segment"] = (now - t) * 1e3
        if centre is None:
            self.forget_motion()
            lat["total"] = (now - t0) * 1e3
            return Estimate("no_hand", NO_JOINTS, self.name, lat, hand=self.hand)
        t = now
        crop = self.locator.crop(depth_mm, intrinsics, centre, out=self._img, fine=self._fine,
                                 cube_mm=self.locator.config.cube_mm * self.cube_scale)
        now = time.perf_counter()
        lat["crops"] = (now - t) * 1e3
        if self._measuring_scale:
            # Learning the hand's size: layer 0's palm in this crop says how much bigger the cube
            # must be for the hand to fill it as the model hand fills the default cube.
            s = self._probe_scale(crop, lat)
            if s is not None and abs(s - 1.0) > SCALE_TOLERANCE:
                crop = self._crop_scaled(depth_mm, intrinsics, centre, self.cube_scale * s, lat)
                # Check in the new crop: a hand of the model's size there confirms it (and refines
                # it); one still far from it means the first look was wrong (a big hand cut off by
                # the cube looks small), and the frame keeps the cube it had.
                s2 = self._probe_scale(crop, lat)
                if s2 is not None and abs(s2 - 1.0) <= SCALE_CONSISTENT:
                    if abs(s2 - 1.0) > SCALE_TOLERANCE:
                        crop = self._crop_scaled(depth_mm, intrinsics, centre, self.cube_scale * s * s2, lat)
                else:
                    crop = self._crop_scaled(depth_mm, intrinsics, centre, self.cube_scale, lat)
        degraded: list[str] = []
        try:
            joints = self._estimate(crop, lat, deadline, degraded).astype(np.float32)
        except NoValidPose as e:
            self.forget_motion()
            lat["total"] = (time.perf_counter() - t0) * 1e3
            return Estimate("no_pose", NO_JOINTS, self.name, lat, centre, reason=str(e), hand=self.hand,
                            **self._extras(False))
        if self._measuring_scale:
            self._observe_cube(crop, joints)
        lat["total"] = (time.perf_counter() - t0) * 1e3
        return Estimate("degraded" if degraded else "ok", joints, self.name, lat, centre, tuple(degraded),
                        hand=self.hand, cube_mm=crop.cube_mm, **self._extras(True))

    def reset(self) -> None:
        """Forget what earlier frames taught (a new stream): where the hand was, and its size."""
        self.locator.reset()
        self.forget_hand()

    def forget_motion(self) -> None:
        """Forget the previous frame's pose (the hand was lost, or the next frame is unrelated:
        hhpe-eval on a source of independent frames); the variants with a temporal prior use it."""

    def forget_hand(self) -> None:
        """Forget the hand itself, its size too (the next frame may show another person's hand:
        hhpe-eval on a source of independent frames, a new stream); implies :meth:`forget_motion`."""
        self.forget_motion()
        self._cube_scales.clear()
        self.cube_scale = self._cube_fixed
        self._measuring_scale = self._cube_auto

    def _init_cube_scale(self, cube_scale: float | str) -> None:
        """``cube_scale``: a number (in CUBE_SCALES) scales the crop cube of every frame; ``auto``
        learns it from the hand (module docstring, *The hand's size*)."""
        if not (cube_scale == "auto" or (isinstance(cube_scale, (int, float))
                                         and CUBE_SCALES[0] <= cube_scale <= CUBE_SCALES[1])):
            raise VariantOptionError(f"cube_scale must be 'auto' or a number in [{CUBE_SCALES[0]}, "
                                     f"{CUBE_SCALES[1]}], got {cube_scale!r}")
        self._cube_auto = cube_scale == "auto"
        self._cube_fixed = 1.0 if self._cube_auto else float(cube_scale)
        self._cube_scales: list[float] = []
        self.forget_hand()

    def _probe_scale(self, crop: HandCrop, lat: dict[str, float]) -> float | None:
        """How much bigger than the model hand the hand in ``crop`` is, relative to the crop's
        cube (None: no cue); the base class has none."""
        return None

    def _crop_scaled(self, depth_mm: np.ndarray, intrinsics: Intrinsics, centre: np.ndarray, scale: float,
                     lat: dict[str, float]) -> HandCrop:
        t = time.perf_counter()
        cube = self.locator.config.cube_mm * float(np.clip(scale, *CUBE_SCALES))
        crop = self.locator.crop(depth_mm, intrinsics, centre, out=self._img, fine=self._fine, cube_mm=cube)
        lat["crops"] += (time.perf_counter() - t) * 1e3
        return crop

    def _observe_cube(self, crop: HandCrop, joints: np.ndarray) -> None:
        """A posed frame while learning the hand's size: its palm's scale (against the model's,
        in mm) joins the window; after ``SCALE_FRAMES`` of them their median is held."""
        palm = joints[:6].astype(np.float64)
        if not np.all(np.isfinite(palm)):
            return
        self._cube_scales.append(float(np.clip(palm_scale(self.shape.palm, palm), *CUBE_SCALES)))
        if len(self._cube_scales) >= SCALE_FRAMES:
            self.cube_scale = float(np.median(self._cube_scales))
            self._measuring_scale = False

    def _extras(self, posed: bool) -> dict:
        """Variant-specific fields of the Estimate (``posed``: the frame has joints)."""
        return {}

    def _estimate(self, crop: HandCrop, lat: dict[str, float], deadline: float | None,
                  degraded: list[str]) -> np.ndarray:
        """Camera-frame joints (21, 3) mm of the hand in ``crop``."""
        return crop.to_camera(self._pose(crop.image[None, None], lat))

    def _run(self, name: str, x: np.ndarray, context: np.ndarray | None = None) -> list[np.ndarray]:
        feeds = {"input": np.ascontiguousarray(x, dtype=np.float32)}
        if context is not None:
            feeds["context"] = context
        return self.models.session(name).run(None, feeds)

    def _pose(self, x: np.ndarray, lat: dict[str, float]) -> np.ndarray:
        """Joints (21, 3) in crop coordinates of crop image ``x`` (1, 1, S, S)."""
        raise NotImplementedError


def _timed(lat: dict[str, float], key: str, t: float) -> float:
    now = time.perf_counter()
    lat[key] = lat.get(key, 0.0) + (now - t) * 1e3
    return now


class HierSA(Estimator):
    name = "hier_sa"
    required = ("hier_sa.init", "hier_sa.ref0", "hier_sa.l1", "hier_sa.l2", "hier_sa.l3")
    uses_fine = True

    options: ClassVar[dict[str, Callable[[str], object]]] = {"cube_scale": _scale_option}

    def __init__(self, models: ModelSet | None = None, locate: LocateConfig = DEFAULT_LOCATE, *,
                 hand: str = "right", cube_scale: float | str = 1.0) -> None:
        super().__init__(models, locate, hand=hand, cube_scale=cube_scale)
        m = self.models.manifest
        n = self.size
        self._lam = np.empty((6, 48, m["lambda_crop"], m["lambda_crop"]), dtype=np.float32)
        # The layer patches' channels: the Φ scale (× b) each samples at; models from before the
        # fine crop have the paper's three. The scale-1 level goes last: it leaves A holding Φ at
        # scale b, the one the residuals are in.
        levels = [float(v) for v in m.get("patch_levels", (1.0, 2.0, 4.0))]
        usable = {1.0, 2.0, 4.0} | ({0.5} if self._fine is not None else set())
        if not set(levels) <= usable:
            raise ModelError(f"{self.models.directory / MANIFEST}: patch_levels {levels}: this run time has "
                             f"levels {sorted(usable)} (0.5 needs crop.fine)")
        self._levels = sorted(enumerate(levels), key=lambda cl: cl[1] == 1.0)
        self._patch = np.empty((5, len(levels), m["patch"], m["patch"]), dtype=np.float32)
        # Layer L's networks: its initialiser and the K_L refinement stages the models have.
        self._stages = {layer: [f"hier_sa.l{layer}"] for layer in (1, 2, 3)}
        for layer, names in self._stages.items():
            while self.models.has(f"hier_sa.l{layer}.ref{len(names)}"):
                names.append(f"hier_sa.l{layer}.ref{len(names)}")
        self._stages = self._select_stages(self._stages)
        for names in self._stages.values():
            for name in names[1:]:
                self.models.session(name)
        # The stages that take the kinematic context (a second input, "context"): models trained
        # with it; earlier ones take their patches alone.
        self._context_stages: set[str] = set()
        for names in self._stages.values():
            for name in names:
                inputs = {i.name: i.shape for i in self.models.session(name).get_inputs()}
                if "context" in inputs:
                    if inputs["context"][-1] != CONTEXT:
                        raise ModelError(f"{self.models.directory / MANIFEST}: {name}'s context input has "
                                         f"shape {inputs['context']}; this run time makes {CONTEXT} values")
                    self._context_stages.add(name)
        self._ctx = np.empty((5, CONTEXT), dtype=np.float32)
        self._half = np.empty((1, 1, n // 2, n // 2), dtype=np.float32)
        self._quarter = np.empty((1, 1, n // 4, n // 4), dtype=np.float32)
        self._A6 = np.empty((6, 2, 3))
        self._A5 = np.empty((5, 2, 3))
        self._last: np.ndarray | None = None

    def _layer0(self, x: np.ndarray, lat: dict[str, float]) -> tuple[np.ndarray, float]:
        t = time.perf_counter()
        j, lam = self._run("hier_sa.init", x)
        t = _timed(lat, "layer0.onnx", t)
        s0 = j.reshape(6, 3).astype(np.float64)
        theta = float(in_plane_angle(s0[0, :2], s0[3, :2]))
        b = self.models.b["hier_sa.ref0"]
        attend(lam, theta, s0, b, 0.0, self._A6, self._lam, 0)
        t = _timed(lat, "layer0.crops", t)
        res = _diag(self._run("hier_sa.ref0", self._lam)[0])
        t = _timed(lat, "layer0.onnx", t)
        out = np.empty_like(s0)
        from_attended(self._A6, b, s0, res, out)
        # The finger layers attend at the angle of the refined palm, as they were trained.
        return out, float(in_plane_angle(out[0, :2], out[3, :2]))

    def _probe_scale(self, crop: HandCrop, lat: dict[str, float]) -> float | None:
        """Layer 0 alone on ``crop``: the Umeyama scale of its palm against the model's (mm)."""
        t = time.perf_counter()
        palm, _ = self._layer0(crop.image[None, None], {})
        palm = crop.to_camera(palm)
        lat["scale"] = lat.get("scale", 0.0) + (time.perf_counter() - t) * 1e3
        if not np.all(np.isfinite(palm)):
            return None
        return palm_scale(self.shape.palm, palm) / (crop.cube_mm / self.locator.config.cube_mm)

    def _select_stages(self, stages: dict[int, list[str]]) -> dict[int, list[str]]:
        """The networks each finger layer runs, of those the models have (``{layer: [name, ...]}``,
        the initialiser first): all of them; a diagnostic leaves some out."""
        return stages

    def _pass_on(self, layer: int, joints_crop: np.ndarray, crop: HandCrop | None) -> np.ndarray:
        """What of layer ``layer``'s CNN joints (crop coordinates) goes on (to the PSO, the next
        layer): the joints themselves; a diagnostic passes on others (``crop`` None: the raw
        cascade of :meth:`_pose`)."""
        return joints_crop

    def _estimate(self, crop: HandCrop, lat: dict[str, float], deadline: float | None,
                  degraded: list[str]) -> np.ndarray:
        fine = None if crop.fine is None else crop.fine[None, None]
        out = self._layers(crop.image[None, None], fine, lat, crop, deadline, degraded)
        return self._finish(out, crop, any(d.startswith("layers_") for d in degraded), lat)

    def _pose(self, x: np.ndarray, lat: dict[str, float], fine: np.ndarray | None = None) -> np.ndarray:
        """The raw cascade on crop image ``x`` (and its ``fine`` crop), crop coordinates (what the
        torch reference gives)."""
        return self._layers(x, fine, lat, None, None, [])

    def _layers(self, x: np.ndarray, fine: np.ndarray | None, lat: dict[str, float], crop: HandCrop | None,
                deadline: float | None, degraded: list[str]) -> np.ndarray:
        s0, theta = self._layer0(x, lat)
        passed = self._pass_on(0, s0, crop)
        if passed is not s0:
            s0, theta = passed, float(in_plane_angle(passed[0, :2], passed[3, :2]))
        s0 = self._constrain(0, s0, crop, lat, deadline, degraded)
        out = np.empty((N_JOINTS, 3))
        out[LAYER_ROWS[0]] = s0
        t = time.perf_counter()
        x = np.ascontiguousarray(x, dtype=np.float32)
        pyramid(x, self._half, self._quarter)
        sources = {1.0: x, 2.0: self._half, 4.0: self._quarter, 0.5: fine}
        t = _timed(lat, "layer1.crops", t)
        prev = np.ascontiguousarray(s0[1:6])
        A = self._A5
        for layer in (1, 2, 3):
            if deadline is not None and time.perf_counter() > deadline and self._cut(layer, out, crop, degraded):
                break
            for name in self._stages[layer]:   # the initialiser, then its refinement stages
                t = time.perf_counter()
                b = self.models.b[name]
                for channel, level in self._levels:
                    attend(sources[level], theta, prev, level * b, 1.0, A, self._patch, channel)
                ctx = None
                if name in self._context_stages:
                    kinematic_context(A, b, prev, self._ctx)
                    ctx = self._ctx
                t = _timed(lat, f"layer{layer}.crops", t)
                res = _diag(self._run(name, self._patch, ctx)[0])
                t = _timed(lat, f"layer{layer}.onnx", t)
                nxt = np.empty((5, 3))
                from_attended(A, b, prev, res, nxt)
                prev = nxt
            prev = self._pass_on(layer, prev, crop)
            prev = np.ascontiguousarray(self._constrain(layer, prev, crop, lat, deadline, degraded))
            out[LAYER_ROWS[layer]] = prev
        return out

    def _constrain(self, layer: int, joints_crop: np.ndarray, crop: HandCrop, lat: dict[str, float],
                   deadline: float | None, degraded: list[str]) -> np.ndarray:
        """What passes a layer's joints (crop coordinates) on to the next layer: Hier_SA as is."""
        return joints_crop

    def _cut(self, layer: int, out: np.ndarray, crop: HandCrop, degraded: list[str]) -> bool:
        """Over the deadline before ``layer``: fill layers ``layer``..3 of ``out`` (crop
        coordinates) from the last good frame's bone vectors; False (run on) without one."""
        if self._last is None:
            return False
        cam = crop.to_camera(out)
        for rows in LAYER_ROWS[layer:]:   # each layer from the one before, already filled
            parents = JOINT_PARENT[rows]
            cam[rows] = cam[parents] + (self._last[rows] - self._last[parents])
        out[:] = crop.to_crop(cam)
        degraded.append(f"layers_from_last_pose:{layer}-3")
        return True

    def _finish(self, out_crop: np.ndarray, crop: HandCrop, cut: bool, lat: dict[str, float]) -> np.ndarray:
        """Camera-frame joints of the estimate; a frame not cut short becomes the last good one
        (``lat``: the frame's latencies, for what a subclass does here)."""
        joints = crop.to_camera(out_crop)
        if not cut:
            self._last = joints
        return joints

    def reset(self) -> None:
        super().reset()
        self._last = None


class Holi(Estimator):
    name = "holi"
    required = ("holi",)

    def _pose(self, x: np.ndarray, lat: dict[str, float]) -> np.ndarray:
        t = time.perf_counter()
        j = self._run("holi", x)[0].reshape(N_JOINTS, 3).astype(np.float64)
        _timed(lat, "holistic", t)
        return j


class HoliSA(Estimator):
    name = "holi_sa"
    required = ("holi", "holi_sa.ref")

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        c = self.models.manifest["lambda_crop"]
        self._lam = np.empty((N_JOINTS, 48, c, c), dtype=np.float32)
        self._A21 = np.empty((N_JOINTS, 2, 3))

    def _pose(self, x: np.ndarray, lat: dict[str, float]) -> np.ndarray:
        t = time.perf_counter()
        j, lam = self._run("holi", x)
        s = j.reshape(N_JOINTS, 3).astype(np.float64)
        t = _timed(lat, "holistic", t)
        b = self.models.b["holi_sa.ref"]
        attend(lam, float(in_plane_angle(s[0, :2], s[3, :2])), s, b, 0.0, self._A21, self._lam, 0)
        res = _diag(self._run("holi_sa.ref", self._lam)[0])
        out = np.empty_like(s)
        from_attended(self._A21, b, s, res, out)
        _timed(lat, "refine", t)
        return out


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
        j = self._run("holi_derot.pose", self._derot)[0].reshape(N_JOINTS, 3).astype(np.float64)
        out = from_attention(A[0], j)
        _timed(lat, "holistic", t)
        return out


class HybrHierSA(HierSA):
    """Hier_SA with the partial PSO between the layers (the paper's Hybr_Hier_SA, Sec. 6).

    After each layer's swarm the hand placed so far is fitted at once to every CNN joint of its
    layers (``fit``, on: :mod:`hhpe.models.kinematic_fit`); the last fit is the output, a hand
    with the model's bones and angles within their limits. ``crops``: the next layer crops
    around the midpoint of the CNN's joints and the kinematic hand's (``mid``, default: measured
    best, docs/architecture.md), the CNN's own joints (``cnn``) or the kinematic hand (``hand``,
    the paper's hierarchy; ``?fit=0&crops=hand`` is the partial PSO alone, as the paper has it).

    ``hand_scale``: a number fixes the hand model's global scale (1.0, the model hand, by
    default); ``"auto"`` estimates it over the first ``scale_frames`` frames with a pose (the
    median of the Umeyama scale of the CNN's palm joints against the model's) and then holds it.
    """

    name = "hybr_hier_sa"
    _built = False
    options: ClassVar[dict[str, Callable[[str], object]]] = {**HierSA.options, "hand_scale": _scale_option,
                                                             "fit": _flag, "crops": _crops_option,
                                                             **PSO_OPTIONS}

    @classmethod
    def configure(cls, options: dict) -> dict:
        """The PSO's options become one PSOConfig (``pso``)."""
        pso = {k: options.pop(k) for k in list(options) if k in PSO_OPTIONS}
        return {**options, **({"pso": PSOConfig(**pso)} if pso else {})}

    def __init__(self, models: ModelSet | None = None, locate: LocateConfig = DEFAULT_LOCATE, *,
                 pso: PSOConfig = DEFAULT_PSO, hand_scale: float | str = 1.0, scale_frames: int = 30,
                 hand: str = "right", cube_scale: float | str = 1.0, fit: bool = True,
                 crops: str = "mid") -> None:
        super().__init__(models, locate, hand=hand, cube_scale=cube_scale)
        if not (hand_scale == "auto" or (isinstance(hand_scale, (int, float)) and 0.5 <= hand_scale <= 2.0)):
            raise VariantOptionError(f"hand_scale must be 'auto' or a number in [0.5, 2], got {hand_scale!r}")
        if crops not in CROPS_ON:
            raise VariantOptionError(f"crops must be one of {', '.join(CROPS_ON)}, got {crops!r}")
        #: whether the next layer crops around the CNN's joints (else around the kinematic hand)
        self.crops_on_cnn = crops == "cnn"
        self.crops_mid = crops == "mid"
        self.pso = PartialPSO(pso, self.shape)
        #: the whole-hand fit to every layer's CNN joints after the last layer (None: off)
        self.fitter = PoseFitter(self.shape, iters=FIT_ITERS) if fit else None
        self._cnn_crop = np.zeros((N_JOINTS, 3))   # each layer's CNN joints, crop coordinates
        self._target = np.zeros((N_JOINTS, 3))
        #: the fit's joint weights when layers 0..l are placed: 1 for theirs, 0 for the rest
        self._fit_weights = np.zeros((4, N_JOINTS))
        for layer in range(4):
            self._fit_weights[layer, :LAYER_ROWS[layer].stop] = 1.0
        self._auto_scale = hand_scale == "auto"
        self._scale_frames = int(scale_frames)
        self._fixed_scale = 1.0 if self._auto_scale else float(hand_scale)
        self._gen_ms = np.full(4, 0.02)  # measured time per PSO generation, per layer
        #: the previous frame's pose, for the PSO's temporal prior (None: no previous frame)
        self._prev_pose: np.ndarray | None = None
        self.reset()
        self._built = True

    def reset(self) -> None:
        super().reset()
        self._last_pose: np.ndarray | None = None
        self._scales: list[float] = []
        self.hand_scale = self._fixed_scale
        self._set_hand_shape(self.shape.scaled(self.hand_scale))

    def _set_hand_shape(self, shape: HandShape) -> None:
        self.pso.set_shape(shape)
        if self.fitter is not None:
            self.fitter.set_shape(shape)

    def _extras(self, posed: bool) -> dict:
        if not posed:
            return {"hand_scale": self.hand_scale}
        return {"pso_energy": tuple(float(e) for e in self.pso.energy), "pose": self.pso.pose.copy(),
                "hand_scale": self.hand_scale}

    def _constrain(self, layer: int, joints_crop: np.ndarray, crop: HandCrop, lat: dict[str, float],
                   deadline: float | None, degraded: list[str]) -> np.ndarray:
        t = time.perf_counter()
        self._cnn_crop[LAYER_JOINTS[layer], :] = joints_crop
        if layer == 0:
            self.pso.set_previous(self._prev_pose)
            self.pso.observe(crop)
            lat["pso.observe"] = lat["pso"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
        g = self.pso.config.generations
        if deadline is not None:
            left_ms = (deadline - t) * 1e3
            fit = int(max(left_ms, 0.0) // self._gen_ms[layer])
            if fit < g:
                g = fit
                degraded.append(f"pso_generations:{layer}={g}")
        if layer == 0 and self._auto_scale and len(self._scales) < self._scale_frames:
            self._observe_scale(crop.to_camera(joints_crop))
        out = self.pso.layer_crop(layer, joints_crop, generations=g)
        took = (time.perf_counter() - t) * 1e3
        lat[f"pso.layer{layer}"] = took
        lat["pso"] += took
        if g > 0:
            self._gen_ms[layer] = 0.9 * self._gen_ms[layer] + 0.1 * took / g
        if self.fitter is not None and layer in (1, 2):
            out = self._fit_hand(layer, crop, lat)
        if self.crops_mid:
            return 0.5 * (joints_crop + out)
        return joints_crop if self.crops_on_cnn else out

    def _fit_hand(self, layer: int, crop: HandCrop, lat: dict[str, float]) -> np.ndarray:
        """Layers 0..``layer`` of the hand fitted at once to their CNN joints, from the PSO's pose
        (:mod:`hhpe.models.kinematic_fit`), and made the PSO's chain: placing each layer on the
        last carries a parent's errors into its children, the fit shares them out. Returns the
        fitted joints of ``layer`` in crop coordinates (what the next layer crops around)."""
        t = time.perf_counter()
        rows = LAYER_ROWS[layer]
        n = rows.stop
        target = crop.to_camera(self._cnn_crop[:n])
        if not np.all(np.isfinite(target)):
            return crop.to_crop(self.pso.joints[rows])
        self._target[:n] = target
        pose, _, _ = self.fitter.fit(self._target, self.pso.pose, self._fit_weights[layer])
        self.pso.sync(pose, layer)
        lat["fit"] = lat.get("fit", 0.0) + (time.perf_counter() - t) * 1e3
        return crop.to_crop(self.pso.joints[rows])

    def _observe_scale(self, palm_cnn: np.ndarray) -> None:
        if not np.all(np.isfinite(palm_cnn)):
            return
        self._scales.append(palm_scale(self.shape.palm, palm_cnn))
        if len(self._scales) == self._scale_frames:
            self.hand_scale = float(np.clip(np.median(self._scales), 0.7, 1.4))
            self._set_hand_shape(self.shape.scaled(self.hand_scale))

    def _cut(self, layer: int, out: np.ndarray, crop: HandCrop, degraded: list[str]) -> bool:
        for l in range(layer, len(LAYER_JOINTS)):
            if self._last_pose is not None:
                self.pso.hold(l, self._last_pose[layer_slice(l)].reshape(5, 3)[:, :2].reshape(10))
            else:
                self.pso.hold(l, np.zeros(10))
        degraded.append(f"layers_{'from_last_pose' if self._last_pose is not None else 'neutral'}:{layer}-3")
        return True

    def _finish(self, out_crop: np.ndarray, crop: HandCrop, cut: bool, lat: dict[str, float]) -> np.ndarray:
        if self.fitter is not None and not cut:
            self._fit_hand(3, crop, lat)
        joints = self.pso.joints.copy()
        if not cut:
            self._last = joints
            self._last_pose = self.pso.pose.copy()
        self._prev_pose = None if cut else self._last_pose
        return joints

    def forget_motion(self) -> None:
        self._prev_pose = None

    def forget_hand(self) -> None:
        """As Hier_SA's, and the hand model's scale too (``hand_scale=auto`` learns it again)."""
        super().forget_hand()
        # (Hier_SA's constructor forgets the hand before this one's is done; a scale not learnt
        # yet leaves nothing to forget)
        if self._built and (self._scales or self.hand_scale != self._fixed_scale):
            self._scales.clear()
            self.hand_scale = self._fixed_scale
            self._set_hand_shape(self.shape.scaled(self.hand_scale))


ESTIMATORS: dict[str, Callable[..., Estimator]] = {
    "hier_sa": HierSA, "holi": Holi, "holi_sa": HoliSA, "holi_derot": HoliDerot, "hybr_hier_sa": HybrHierSA,
}


def register_estimator(name: str) -> Callable:
    """A decorator that registers an :class:`Estimator` subclass as variant ``name``."""
    def deco(cls: type[Estimator]) -> type[Estimator]:
        if not (isinstance(cls, type) and issubclass(cls, Estimator)):
            raise TypeError(f"register_estimator({name!r}): {cls!r} is not an Estimator subclass")
        ESTIMATORS[name] = cls
        return cls
    return deco


def available_variants(models: ModelSet | None = None) -> list[str]:
    """The variants whose networks are all in ``models`` (default: the shipped ones)."""
    models = models or ModelSet()
    return [n for n, cls in sorted(ESTIMATORS.items()) if all(models.has(r) for r in cls.required)]


def parse_variant(spec: str) -> tuple[str, dict]:
    """``name?key=value&...`` → (name, keyword arguments of its class), from the options the
    variant's class declares (``options``, then ``configure``). Raises VariantOptionError, naming
    the option, or UnknownVariantError."""
    name, _, query = spec.partition("?")
    if name not in ESTIMATORS:
        raise UnknownVariantError(f"unknown variant {name!r}; known: {', '.join(sorted(ESTIMATORS))}")
    cls = ESTIMATORS[name]
    parsed: dict = {}
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        if not eq:
            raise VariantOptionError(f"variant {spec!r}: {item!r} is not key=value")
        if key not in cls.options:
            takes = ", ".join(cls.options) or "no options"
            diagnostic = (f"; {key}= is an hhpe-eval diagnostic (hhpe.pipeline.diagnostics), not a run-time "
                          "option" if key in DIAGNOSTIC_OPTIONS else "")
            raise VariantOptionError(f"variant {spec!r}: {name} does not take {key} (it takes {takes}){diagnostic}")
        try:
            parsed[key] = cls.options[key](value)
        except ValueError:
            raise VariantOptionError(f"variant {spec!r}: {key}={value!r} is not valid") from None
    try:
        return name, cls.configure(parsed)
    except ValueError as e:
        raise VariantOptionError(f"variant {spec!r}: {e}") from None


def create_estimator(name: str, models: ModelSet | None = None, **kwargs) -> Estimator:
    """An estimator variant by name (``hier_sa``, ``holi``, ``holi_derot``, ``holi_sa``,
    ``hybr_hier_sa``), optionally with options (``hybr_hier_sa?hand_scale=auto``)."""
    base, options = parse_variant(name)
    est = ESTIMATORS[base](models, **{**options, **kwargs})
    if options:
        est.name = name
    return est
