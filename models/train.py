"""``hhpe-train``: render data, train the cascades layer by layer, export ONNX, quantise INT8.

The command's options and its run: :mod:`hhpe.models.cli.train`; the torch reference of the
whole cascade that the tests hold the ONNX run time to: :mod:`hhpe.models.reference`.

Stages, in order (each trained on the previous stage's *predicted* outputs, as the paper does):

- ``hier_sa.init``  f_0^0: the six layer-0 joints from the multi-resolution crop, and Λ.
- ``hier_sa.ref0``  K0 = 1 refinement: per layer-0 joint, Φ crops Λ around the estimate, rotated
                    upright, and a regressor predicts the residual in that space (Eq. 5–6).
- ``hier_sa.l1..l3`` initialisers of layers 1–3 on rotated multi-resolution patches centred on
                    the previous layer's joints; offsets in the rotated space (Sec. 4.3).
- ``holi``          Holi: one CNN for the whole pose.
- ``holi_sa.ref``   Holi_SA: Holi's pose refined joint by joint with spatial attention on its Λ.
- ``holi_derot.rot``, ``holi_derot.pose``  Holi_Derot: in-plane rotation, then a CNN on the
                    de-rotated crop.

The scale b of every Φ comes from training statistics (Sec. 4.3): twice the mean absolute offset
(or residual) in the rotated space, and never below what the feature-map resolution allows.
Checkpoints (``.npz`` state, no pickle) after every epoch; ``--resume`` continues. Each Hier_SA
stage's predictions on the training and validation frames are kept beside its checkpoint
(``<stage>.pred.npz``), keyed by a digest of the data, that stage's and every earlier stage's
weights and b, so a resumed run loads them instead of predicting again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hhpe.models import nets
from hhpe.models import torch_attention as TA
from hhpe.models.data import ChunkSpec, Dataset, decode_image
from hhpe.models.hand import LAYER_JOINTS

WRIST, MIDDLE_MCP = 0, 3
TRAIN_SEEDS = {"nyu": 100, "full": 200}
#: The domains training data can be drawn from (``hhpe.replay.domain``; ``shift`` is the test set's).
TRAIN_DOMAINS = ("classic", "wide")
VAL_SEEDS = {"nyu": 900, "full": 901}
#: Progress goes here (hhpe-train shows it on stderr: hhpe.pipeline.cli.configure_logging).
log = logging.getLogger(__name__)


# -- progress and checkpoints ---------------------------------------------------------------------

class Progress:
    """A one-line progress bar, logged (``\r`` lines ended by ``end``; hhpe-train shows them on stderr)."""

    def __init__(self, label: str, total: int) -> None:
        self.label, self.total, self.t0, self.last = label, max(total, 1), time.time(), 0.0

    def update(self, done: int, **info: float) -> None:
        now = time.time()
        if now - self.last < 0.5 and done < self.total:
            return
        self.last = now
        frac = done / self.total
        bar = "#" * int(frac * 30)
        eta = (now - self.t0) / max(frac, 1e-9) * (1 - frac)
        extra = " ".join(f"{k} {v:.4g}" for k, v in info.items())
        log.info(f"\r{self.label:<16} [{bar:<30}] {frac * 100:5.1f}% eta {eta:5.0f}s {extra}   ",
                 extra={"end": "" if done < self.total else "\n"})


def _files(path: Path) -> tuple[Path, Path]:
    # Stage names contain dots ("hier_sa.init"): append suffixes, never replace them.
    return Path(f"{path}.npz"), Path(f"{path}.json")


def digest(*parts: object) -> str:
    """A sha256 of ``parts``: modules by their weights and buffers, arrays by their bytes, the rest
    by ``repr``; the key of cached predictions."""
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, nn.Module):
            for k, v in sorted(p.state_dict().items()):
                h.update(k.encode())
                h.update(v.detach().cpu().contiguous().numpy().tobytes())
        elif isinstance(p, np.ndarray):
            h.update(repr((p.dtype.str, p.shape)).encode())
            h.update(np.ascontiguousarray(p).tobytes())
        else:
            h.update(repr(p).encode())
        h.update(b"|")
    return h.hexdigest()


def data_digest(d: Dataset) -> str:
    """What identifies a dataset's frames for cached predictions: every frame's joints and centre,
    and every 97th crop (sampled: hashing every crop of 358 k frames costs seconds)."""
    return digest(len(d), d.joints, d.centre, d.image[::97], d.fine[::97])


#: bumped when what a stage's cached predictions mean changes
PREDICTIONS_VERSION = 1


def save_state(path: Path, model: nn.Module, opt: torch.optim.Optimizer | None, meta: dict) -> None:
    arrays = {f"model/{k}": v.detach().cpu().numpy() for k, v in model.state_dict().items()}
    if opt is not None:
        for i, st in opt.state_dict()["state"].items():
            for k, v in st.items():
                arrays[f"opt/{i}/{k}"] = np.asarray(v.cpu().numpy() if torch.is_tensor(v) else v)
    npz, js = _files(path)
    tmp = Path(f"{path}.tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(npz)
    js.write_text(json.dumps(meta, indent=2) + "\n")


def _grown(saved: torch.Tensor, like: torch.Tensor, what: str) -> torch.Tensor:
    """``saved`` for a parameter of shape ``like``: as it is, or, where the network's input gained
    channels since (dimension 1 larger, the rest equal: a convolution's input), zero-padded so the
    new channels start with no weight and the network computes what it did."""
    if saved.shape == like.shape:
        return saved
    if (saved.dim() == like.dim() >= 2 and saved.shape[0] == like.shape[0] and saved.shape[2:] == like.shape[2:]
            and saved.shape[1] < like.shape[1]):
        out = torch.zeros(like.shape, dtype=saved.dtype)
        out[:, :saved.shape[1]] = saved
        return out
    raise ValueError(f"{what}: saved shape {tuple(saved.shape)}, the network's is {tuple(like.shape)}")


def load_state(path: Path, model: nn.Module, opt: torch.optim.Optimizer | None) -> dict:
    npz, js = _files(path)
    with np.load(npz, allow_pickle=False) as z:
        target = model.state_dict()
        saved = {k[6:] for k in z.files if k.startswith("model/")}
        if saved != set(target):
            extra, missing = sorted(saved - set(target)), sorted(set(target) - saved)
            raise ValueError(f"{npz}: not this network's checkpoint (it has {extra or 'no more weights'}, "
                             f"lacks {missing or 'none'}; the kinematic context (context.*) or another "
                             "architecture)")
        model.load_state_dict({k[6:]: _grown(torch.from_numpy(z[k]), target[k[6:]], f"{npz} {k}")
                               for k in z.files if k.startswith("model/")})
        if opt is not None:
            params = list(model.parameters())
            sd = opt.state_dict()
            state: dict[int, dict] = {}
            for k in z.files:
                if k.startswith("opt/"):
                    _, i, name = k.split("/", 2)
                    v = z[k]
                    state.setdefault(int(i), {})[name] = (torch.tensor(v) if name == "step" else
                                                          _grown(torch.from_numpy(v), params[int(i)], f"{npz} {k}"))
            sd["state"] = state
            opt.load_state_dict(sd)
    return json.loads(js.read_text())


# -- geometry helpers (torch) -------------------------------------------------------------------

def in_plane_angle(joints: torch.Tensor) -> torch.Tensor:
    v = joints[:, MIDDLE_MCP, :2] - joints[:, WRIST, :2]
    return torch.atan2(-v[:, 0], -v[:, 1])


def residual_targets(A: torch.Tensor, b: float, prev: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Targets in the attended space: xy of ``truth`` through Φ⁻¹, z as (z* - z) / b."""
    xy = TA.to_attention(A, truth[:, None])[:, 0, :2]
    return torch.cat([xy, ((truth[:, 2] - prev[:, 2]) / b)[:, None]], dim=1)


def apply_residual(A: torch.Tensor, b: float, prev: torch.Tensor, res: torch.Tensor) -> torch.Tensor:
    xy = TA.from_attention(A, torch.cat([res[:, :2], torch.zeros_like(res[:, :1])], 1)[:, None])[:, 0, :2]
    return torch.cat([xy, (prev[:, 2] + b * res[:, 2])[:, None]], dim=1)


def pyramid(img: torch.Tensor) -> list[torch.Tensor]:
    x2 = nn.functional.avg_pool2d(img, 2)
    return [img, x2, nn.functional.avg_pool2d(x2, 2)]


def patches(img: torch.Tensor, fine: torch.Tensor, theta: torch.Tensor, centres: torch.Tensor,
            b: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Multi-resolution patches (N·K, len(PATCH_LEVELS), PATCH, PATCH) around ``centres`` (N, K, 3)
    of crops ``img`` (N, 1, 64, 64) and ``fine`` (N, 1, 128, 128), and their Φ (at scale b)."""
    N, K = centres.shape[:2]
    th = theta[:, None].expand(N, K).reshape(-1)
    t = centres[..., :2].reshape(-1, 2)
    out = []
    for level, src in zip(nets.PATCH_LEVELS, (*pyramid(img), fine), strict=True):
        A = TA.attention_matrix(th, t, b * level)
        src_k = src.repeat_interleave(K, dim=0)
        out.append(TA.warp(src_k, A, (nets.PATCH, nets.PATCH), pad=1.0))
    return torch.cat(out, dim=1), TA.attention_matrix(th, t, b)


def kinematic_context(A: torch.Tensor, centres: torch.Tensor, b: float) -> torch.Tensor:
    """The kinematic context (``nets.CONTEXT``) of the patches around ``centres`` (N, K, 3), whose
    Φ at scale b are ``A`` (N·K, 2, 3) (as ``patches`` returns them): for crop k of a frame, its
    anchor's z, then the frame's K anchors in its attended space, xy through Φ⁻¹ and z as
    (z_j − z_k) / b → (N·K, 1 + 3K)."""
    N, K = centres.shape[:2]
    every = centres.repeat_interleave(K, dim=0)                 # (N·K, K, 3): all anchors, per crop
    own = centres.reshape(-1, 3)
    xy = TA.to_attention(A, every)[..., :2]
    dz = (every[..., 2] - own[:, None, 2]) / b
    return torch.cat([own[:, 2:3], torch.cat([xy, dz[..., None]], dim=-1).reshape(N * K, -1)], dim=1)


def run_stage(model: nn.Module, p: torch.Tensor, A: torch.Tensor, centres: torch.Tensor, b: float) -> torch.Tensor:
    """A finger-layer stage on its patches ``p`` (and, when it takes one, their kinematic context)."""
    if nets.uses_context(model):
        return model(p, kinematic_context(A, centres, b))
    return model(p)


def lambda_crops(lam: torch.Tensor, theta: torch.Tensor, joints: torch.Tensor,
                 b: float) -> tuple[torch.Tensor, torch.Tensor]:
    N, K = joints.shape[:2]
    th = theta[:, None].expand(N, K).reshape(-1)
    A = TA.attention_matrix(th, joints[..., :2].reshape(-1, 2), b)
    return TA.warp(lam.repeat_interleave(K, dim=0), A, (nets.LAMBDA_CROP, nets.LAMBDA_CROP)), A


def select_heads(out: torch.Tensor, K: int) -> torch.Tensor:
    """(N·K, K, 3) → (N·K, 3): head k for crop k."""
    idx = torch.arange(out.shape[0]) % K
    return out[torch.arange(out.shape[0]), idx]


# -- the training loop --------------------------------------------------------------------------

@dataclass
class Trainer:
    workdir: Path
    train: Dataset
    val: Dataset
    batch: int = 128
    lr: float = 1e-3
    epochs: dict[str, int] = field(default_factory=dict)
    samples_per_epoch: int = 40000
    seed: int = 0
    #: Φ scales of the previous run (its cascade.json), for stages whose checkpoints predate keeping b
    previous_b: dict[str, float] = field(default_factory=dict)
    #: the loss of every joint regression trained in this run (a name in LOSSES)
    loss: str = "mse"
    #: a finished stage asked for more epochs: None continues its cosine schedule stretched to the
    #: new total; a learning rate restarts the schedule there, over the new epochs alone
    restart_lr: float | None = None

    def joint_loss(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``a`` against ``b``, points on the last axis, with this run's loss."""
        return LOSSES[self.loss](a, b)

    def images(self, d: Dataset, idx: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(decode_image(d.image[idx]))[:, None]

    def fine(self, d: Dataset, idx: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(decode_image(d.fine[idx]))[:, None]

    def _epochs(self, name: str) -> int:
        return self.epochs.get(name, self.epochs.get("default", 4))

    def _complete(self, name: str, meta: dict) -> bool:
        """A checkpoint's record that needs no more training: done, with the epochs asked for."""
        return bool(meta.get("done")) and meta["epoch"] + 1 >= self._epochs(name)

    def trained(self, name: str, resume: bool) -> dict | None:
        """The checkpoint's record of stage ``name`` when ``fit`` will load it as trained (done,
        with the epochs asked for), else None."""
        js = _files(self.workdir / "ckpt" / name)[1]
        if not (resume and js.is_file()):
            return None
        meta = json.loads(js.read_text())
        return meta if self._complete(name, meta) else None

    def predictions(self, name: str, key: str,
                    compute: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Stage ``name``'s predictions ``{"train": …, "val": …}``: from ``ckpt/<name>.pred.npz``
        when it was written under the same ``key`` (a digest of the data and of this and every
        earlier stage), else ``compute()``, then written there. A stale or unreadable file is
        computed again and replaced, never trusted."""
        path = self.workdir / "ckpt" / f"{name}.pred.npz"
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    if str(z["key"]) == key:
                        log.info(f"{name}: predictions loaded")
                        return {"train": torch.from_numpy(z["train"]), "val": torch.from_numpy(z["val"])}
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
                log.info(f"{name}: {path} is unreadable; predicting again")
        out = compute()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(f"{path}.tmp.npz")
        np.savez(tmp, key=np.array(key), train=out["train"].numpy(), val=out["val"].numpy())
        tmp.replace(path)
        return out

    def scale(self, name: str, resume: bool, measure: Callable[[], float]) -> float:
        """Φ's scale b of stage ``name``: for a stage loaded as trained, the b it was trained with
        (its checkpoint's, or the previous run's), so that a stage inserted before it, or other
        data, leaves its inputs as they were; otherwise ``measure()`` (Sec. 4.3), as when it trains."""
        meta = self.trained(name, resume)
        held = None if meta is None else meta.get("b", self.previous_b.get(name))
        return float(held) if held is not None else measure()

    def fit(self, name: str, model: nn.Module, step: Callable[[Dataset, np.ndarray], torch.Tensor],
            resume: bool, record: dict | None = None) -> nn.Module:
        """Train ``model`` minimising ``step(dataset, batch_indices)`` (a loss), with checkpoints
        (``record``, e.g. the stage's b, is kept in each)."""
        ckpt = self.workdir / "ckpt" / name
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        epochs = self._epochs(name)
        opt = torch.optim.Adam(model.parameters(), lr=self.lr)
        n_batches = self.samples_per_epoch // self.batch
        start, history = 0, []
        schedule = CosineSchedule(self.lr, 0, epochs * n_batches)
        if resume and _files(ckpt)[1].is_file():
            meta = load_state(ckpt, model, opt)
            start, history = meta["epoch"] + 1, meta["history"]
            if self._complete(name, meta):
                log.info(f"{name}: trained ({start} epochs), loaded")
                model.eval()
                return model
            held = meta.get("schedule")
            if meta.get("done") and self.restart_lr is not None:
                # More epochs asked of a finished stage, with restart_lr: a new schedule over them.
                schedule = CosineSchedule(self.restart_lr, start * n_batches, (epochs - start) * n_batches,
                                          warmup=min(RESTART_WARMUP, n_batches))
            elif not meta.get("done") and held and held["first"] + held["steps"] == epochs * n_batches:
                # Interrupted within a restarted schedule that still ends where asked: keep it.
                schedule = CosineSchedule(**held)
            # Otherwise, more epochs of a finished stage continue its cosine schedule stretched to
            # the new total (a warm restart at that point of the curve).
            if meta.get("done"):
                log.info(f"{name}: trained {start} epochs, continuing to {epochs}"
                         + (f", the schedule restarted at lr {schedule.peak:g}" if schedule.first else ""))
        for epoch in range(start, epochs):
            model.train()
            rng = np.random.default_rng([self.seed, epoch, zlib.crc32(name.encode())])
            bar = Progress(f"{name} {epoch + 1}/{epochs}", n_batches)
            running = 0.0
            for b in range(n_batches):
                lr = schedule(epoch * n_batches + b)
                for g in opt.param_groups:
                    g["lr"] = lr
                idx = rng.integers(0, len(self.train), self.batch)
                loss = step(self.train, idx)
                opt.zero_grad()
                loss.backward()
                opt.step()
                running = 0.98 * running + 0.02 * loss.item() if b else loss.item()
                bar.update(b + 1, loss=running)
            model.eval()
            with torch.no_grad():
                vals = [float(step(self.val, np.arange(i, min(i + 256, len(self.val)))))
                        for i in range(0, min(len(self.val), 2048), 256)]
            history.append({"epoch": epoch, "loss": self.loss, "train_loss": running,
                            "val_loss": float(np.mean(vals)), "peak_lr": schedule.peak})
            log.info(f"{name}: epoch {epoch + 1} val loss {history[-1]['val_loss']:.5f}")
            save_state(ckpt, model, opt, {**(record or {}), "epoch": epoch, "history": history,
                                          "done": epoch == epochs - 1, "schedule": asdict(schedule)})
        model.eval()
        return model


#: Steps of linear warm-up of a restarted schedule (the Adam moments of a stage from a model
#: file start at zero, and a restart's first steps would otherwise all be full-sized)
RESTART_WARMUP = 100


@dataclass(frozen=True)
class CosineSchedule:
    """The learning rate at step s: ``peak`` · ½(1 + cos(π (s − first) / steps)), after a linear
    warm-up over the schedule's first ``warmup`` steps."""

    peak: float
    first: int
    steps: int
    warmup: int = 0

    def __call__(self, step: int) -> float:
        k = step - self.first
        ramp = min(1.0, (k + 1) / self.warmup) if self.warmup else 1.0
        return self.peak * ramp * 0.5 * (1 + math.cos(math.pi * k / self.steps))


def mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).square().mean()


def distance(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """The mean Euclidean distance of the points on the last axis (``sqrt(d² + eps²) - eps``, so
    the gradient is finite at 0): the metric itself, in the stage's space. Where the regression is
    uncertain it moves to the geometric median of the targets, not to their mean."""
    return point_distances(a, b, eps).mean()


def point_distances(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Each point's distance on the last axis, ``sqrt(d² + eps²) - eps`` (finite gradient at 0)."""
    return ((a - b).square().sum(-1) + eps * eps).sqrt() - eps


def worst(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """Half the mean distance of the points (as ``distance``), half the mean over frames of each
    frame's largest: points on the last axis, a frame's points on the one before it (N, K, 3). The
    evaluation counts a frame as within D mm by its worst joint; this weighs, in every frame, the
    joint the stage gets most wrong (e.g. the worst of the five fingers) as much as all the rest."""
    d = point_distances(a, b, eps)
    return 0.5 * d.mean() + 0.5 * d.amax(-1).mean()


#: the losses of the joint regressions, by the name ``--loss`` takes; each takes a frame's points
#: on the second-to-last axis (N, K, 3), which ``worst`` needs and the others ignore
LOSSES: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "mse": mse, "distance": distance, "worst": worst}


@dataclass
class Cascade:
    """Trained stages and their Φ scales, as exported."""

    nets: dict[str, nn.Module] = field(default_factory=dict)
    b: dict[str, float] = field(default_factory=dict)
    #: the hidden width of the stages built with one other than nets.HIDDEN (``--refine L=K:H``)
    hidden: dict[str, int] = field(default_factory=dict)
    #: the stages that take the kinematic context (nets.CONTEXT)
    context: set[str] = field(default_factory=set)


def _batched(fn: Callable[[np.ndarray], torch.Tensor], n: int, size: int = 512) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([fn(np.arange(i, min(i + size, n))) for i in range(0, n, size)])


def _scale_from_offsets(offsets_xy: torch.Tensor, floor: float) -> float:
    """Sec. 4.3: twice the larger mean absolute offset, never below ``floor``."""
    m = offsets_xy.abs().reshape(-1, 2).mean(0).max().item()
    return float(max(2.0 * m, floor))


def train_hier_sa(t: Trainer, resume: bool, cascade: Cascade, refine: dict[int, int] | None = None,
                  hidden: dict[int, int] | None = None, context: bool = True) -> None:
    """Hier_SA's stages in order; ``refine`` {layer: K_l} adds refinement stages to layers 1–3,
    ``hidden`` {layer: H} gives a layer's refinement stages a hidden layer of H (default nets.HIDDEN);
    ``context``: whether the finger layers' stages that start from scratch take the kinematic
    context (one with a checkpoint keeps what it was trained with: its record's ``context``)."""
    refine, hidden = refine or {}, hidden or {}
    # A stage's predictions are what the stages after it train on: none are made after the last
    # stage that trains in this run.
    order = stage_names(["hier_sa"], refine)
    last_training = max((i for i, n in enumerate(order) if t.trained(n, resume) is None), default=-1)

    def needed(name: str) -> bool:
        return order.index(name) < last_training

    init = nets.build("hier_sa.init")

    def step_init(d, idx):
        out, _ = init(t.images(d, idx))
        return t.joint_loss(out.view(-1, 6, 3), torch.from_numpy(d.joints[idx, :6]))

    t.fit("hier_sa.init", init, step_init, resume)
    cascade.nets["hier_sa.init"] = init

    def predict_init(d):
        return _batched(lambda i: init(t.images(d, i))[0].view(-1, 6, 3), len(d))

    def measure_ref0():
        # b of the refinement: residuals of the initial stage in the rotated space (b = 1).
        p0 = predict_init(t.val)
        th = in_plane_angle(p0)
        A1 = TA.attention_matrix(th[:, None].expand(-1, 6).reshape(-1), p0[..., :2].reshape(-1, 2), 1.0)
        res = TA.to_attention(A1, torch.from_numpy(t.val.joints[:, :6]).reshape(-1, 1, 3))[:, 0, :2]
        return _scale_from_offsets(res, nets.LAMBDA_CROP / nets.LAMBDA)

    b_ref = t.scale("hier_sa.ref0", resume, measure_ref0)
    cascade.b["hier_sa.ref0"] = b_ref
    ref = nets.build("hier_sa.ref0")

    def refine0(d, idx, with_grad=True):
        with torch.no_grad():
            out, lam = init(t.images(d, idx))
            s0 = out.view(-1, 6, 3)
            crops, A = lambda_crops(lam, in_plane_angle(s0), s0, b_ref)
        r = select_heads(ref(crops), 6)
        return s0.reshape(-1, 3), A, r

    def step_ref(d, idx):
        prev, A, r = refine0(d, idx)
        truth = torch.from_numpy(d.joints[idx, :6]).reshape(-1, 3)
        return t.joint_loss(r.view(-1, 6, 3), residual_targets(A, b_ref, prev, truth).view(-1, 6, 3))

    t.fit("hier_sa.ref0", ref, step_ref, resume, {"b": b_ref})
    cascade.nets["hier_sa.ref0"] = ref

    def predict_layer0(d):
        def fn(i):
            prev, A, r = refine0(d, i)
            return apply_residual(A, b_ref, prev, r).view(-1, 6, 3)
        return _batched(fn, len(d))

    theta: dict[str, torch.Tensor] = {}
    prev: dict[str, torch.Tensor] = {}
    key = digest(PREDICTIONS_VERSION, nets.IMAGE, nets.FINE, nets.PATCH, nets.PATCH_LEVELS,
                 data_digest(t.train), data_digest(t.val), init, b_ref, ref)
    if needed("hier_sa.ref0"):
        pred = t.predictions("hier_sa.ref0", key,
                             lambda: {"train": predict_layer0(t.train), "val": predict_layer0(t.val)})
        theta = {k: in_plane_angle(v) for k, v in pred.items()}
        prev = {k: v[:, 1:6] for k, v in pred.items()}  # finger roots
    split_of = {id(t.train): "train", id(t.val): "val"}
    for layer in (1, 2, 3):
        joints = list(LAYER_JOINTS[layer])
        # The layer's initialiser, then its K_l refinement stages: each the same kind of network on
        # patches around the joints so far, predicting this layer's joints in the rotated space.
        for name in layer_stages(layer, refine):
            def measure(joints=joints):
                # b: offsets of this layer's truth from the joints so far, rotated, b = 1.
                th = theta["val"][:, None].expand(-1, 5).reshape(-1)
                A1 = TA.attention_matrix(th, prev["val"][..., :2].reshape(-1, 2), 1.0)
                off = TA.to_attention(A1, torch.from_numpy(t.val.joints[:, joints]).reshape(-1, 1, 3))[:, 0, :2]
                return _scale_from_offsets(off, 2.0 / nets.IMAGE * 4)

            b_l = t.scale(name, resume, measure)
            cascade.b[name] = b_l
            width = hidden.get(layer) if name != f"hier_sa.l{layer}" else None
            if width is not None:
                cascade.hidden[name] = width
            js = _files(t.workdir / "ckpt" / name)[1]
            held = json.loads(js.read_text()).get("context", False) if resume and js.is_file() else None
            with_context = context if held is None else bool(held)
            if with_context:
                cascade.context.add(name)
            model = nets.build(name, hidden=width, context=with_context)

            def forward(d, idx, model=model, b_l=b_l):
                s = split_of[id(d)]
                p, A = patches(t.images(d, idx), t.fine(d, idx), theta[s][idx], prev[s][idx], b_l)
                return A, select_heads(run_stage(model, p, A, prev[s][idx], b_l), 5), prev[s][idx].reshape(-1, 3)

            def step_layer(d, idx, forward=forward, joints=joints, b_l=b_l):
                A, r, pr = forward(d, idx)
                truth = torch.from_numpy(d.joints[idx][:, joints]).reshape(-1, 3)
                return t.joint_loss(r.view(-1, 5, 3), residual_targets(A, b_l, pr, truth).view(-1, 5, 3))

            t.fit(name, model, step_layer, resume, {"b": b_l, "context": with_context})
            cascade.nets[name] = model
            if not needed(name):
                continue   # no stage after it trains on its predictions in this run

            def predict(forward=forward, b_l=b_l):
                def fn(d):
                    def one(i):
                        A, r, pr = forward(d, i)
                        return apply_residual(A, b_l, pr, r).view(-1, 5, 3)
                    return _batched(one, len(d))
                return {"train": fn(t.train), "val": fn(t.val)}

            key = digest(key, name, b_l, model)
            prev.update(t.predictions(name, key, predict))


def stage_names(variants: list[str], refine: dict[int, int]) -> list[str]:
    """The networks that training ``variants`` trains or loads, in order."""
    out: list[str] = []
    if "hier_sa" in variants:
        out += ["hier_sa.init", "hier_sa.ref0", *(n for layer in (1, 2, 3) for n in layer_stages(layer, refine))]
    if "holi" in variants or "holi_sa" in variants:
        out.append("holi")
    if "holi_sa" in variants:
        out.append("holi_sa.ref")
    if "holi_derot" in variants:
        out += ["holi_derot.rot", "holi_derot.pose"]
    return out


def layer_stages(layer: int, refine: dict[int, int]) -> list[str]:
    """The networks of finger layer ``layer`` in order: its initialiser ``hier_sa.l<L>`` and
    ``refine.get(L, 0)`` refinement stages ``hier_sa.l<L>.ref<k>``."""
    return [f"hier_sa.l{layer}"] + [f"hier_sa.l{layer}.ref{k}" for k in range(1, refine.get(layer, 0) + 1)]


def train_holi(t: Trainer, resume: bool, cascade: Cascade, hidden: int) -> None:
    holi = nets.build("holi", hidden=hidden)

    def step(d, idx):
        out, _ = holi(t.images(d, idx))
        return t.joint_loss(out.view(-1, 21, 3), torch.from_numpy(d.joints[idx]))

    t.fit("holi", holi, step, resume)
    cascade.nets["holi"] = holi


def train_holi_sa(t: Trainer, resume: bool, cascade: Cascade) -> None:
    holi = cascade.nets["holi"]

    def measure():
        p = _batched(lambda i: holi(t.images(t.val, i))[0].view(-1, 21, 3), len(t.val))
        th = in_plane_angle(p)[:, None].expand(-1, 21).reshape(-1)
        A1 = TA.attention_matrix(th, p[..., :2].reshape(-1, 2), 1.0)
        res = TA.to_attention(A1, torch.from_numpy(t.val.joints).reshape(-1, 1, 3))[:, 0, :2]
        return _scale_from_offsets(res, nets.LAMBDA_CROP / nets.LAMBDA)

    b_ref = t.scale("holi_sa.ref", resume, measure)
    cascade.b["holi_sa.ref"] = b_ref
    ref = nets.build("holi_sa.ref")

    def step(d, idx):
        with torch.no_grad():
            out, lam = holi(t.images(d, idx))
            s = out.view(-1, 21, 3)
            crops, A = lambda_crops(lam, in_plane_angle(s), s, b_ref)
        r = select_heads(ref(crops), 21)
        truth = torch.from_numpy(d.joints[idx]).reshape(-1, 3)
        return t.joint_loss(r.view(-1, 21, 3), residual_targets(A, b_ref, s.reshape(-1, 3), truth).view(-1, 21, 3))

    t.fit("holi_sa.ref", ref, step, resume, {"b": b_ref})
    cascade.nets["holi_sa.ref"] = ref


def train_holi_derot(t: Trainer, resume: bool, cascade: Cascade) -> None:
    rot = nets.build("holi_derot.rot")

    def true_theta(d, idx):
        return in_plane_angle(torch.from_numpy(d.joints[idx]))

    def step_rot(d, idx):
        out, _ = rot(t.images(d, idx))
        th = true_theta(d, idx)
        return mse(out, torch.stack([torch.cos(th), torch.sin(th)], 1))

    t.fit("holi_derot.rot", rot, step_rot, resume)
    cascade.nets["holi_derot.rot"] = rot
    pose = nets.build("holi_derot.pose")

    def step_pose(d, idx):
        x = t.images(d, idx)
        with torch.no_grad():
            cs, _ = rot(x)
            th = torch.atan2(cs[:, 1], cs[:, 0])
            A = TA.attention_matrix(th, torch.zeros(len(idx), 2), 1.0)
            xd = TA.warp(x, A, (nets.IMAGE, nets.IMAGE), pad=1.0)
        out, _ = pose(xd)
        truth = TA.to_attention(A, torch.from_numpy(d.joints[idx]))
        return t.joint_loss(out.view(-1, 21, 3), truth)

    t.fit("holi_derot.pose", pose, step_pose, resume)
    cascade.nets["holi_derot.pose"] = pose


# -- data ---------------------------------------------------------------------------------------

def data_specs(frames: int, val_frames: int, chunk: int = 2000, hand: str = "right",
               emitter: str = "both", domain: str = "classic") -> tuple[list[ChunkSpec], list[ChunkSpec]]:
    """Half NYU-like views, half the full range, all of side ``hand``, the sensor's emitter on
    either side (``emitter``, see hhpe.replay.synthetic). ``domain`` ``classic``: the presets'
    sensors, scenes and distances, hands scaled 0.9–1.1; ``wide``: hands, arms, sensors, scenes,
    poses and distances of ``hhpe.replay.domain.WIDE`` (validation too); a comma list
    (``classic,wide``): the frames, training and validation, shared equally among those domains.
    Seeds disjoint from the test sets (synthetic:nyu-test, synthetic:full-test,
    synthetic:shift-test)."""
    domains = parse_domains(domain)
    train, val = [], []
    for d in domains:
        per = frames // (2 * len(domains))
        scale = (0.9, 1.1) if d == "classic" else (1.0, 1.0)   # another domain draws its own
        for preset, seed in TRAIN_SEEDS.items():
            for start in range(0, per, chunk):
                train.append(ChunkSpec(preset, seed, start, min(chunk, per - start), hand_scale=scale, hand=hand,
                                       emitter=emitter, domain=d))
        for preset, seed in VAL_SEEDS.items():
            val.append(ChunkSpec(preset, seed, 0, val_frames // (2 * len(domains)), hand=hand, emitter=emitter,
                                 domain=d))
    return train, val


def parse_domains(spec: str) -> tuple[str, ...]:
    """``"classic,wide"`` → ("classic", "wide"); a ValueError names an unknown or repeated domain."""
    domains = tuple(d.strip() for d in spec.split(","))
    bad = [d for d in domains if d not in TRAIN_DOMAINS]
    if bad or not domains or len(set(domains)) != len(domains):
        raise ValueError(f"domain {spec!r}: give one of {', '.join(TRAIN_DOMAINS)} or a comma list of them, "
                         "each once")
    return domains


def resumed_refine(given: dict[int, int], earlier: dict) -> dict[int, int]:
    """{layer: K_l} for a resumed run: the refinement stages the earlier run trained (its
    cascade.json), then those given (``--refine 1=0`` drops one). Without it, resuming a cascade
    with refinement stages would train the layers after them on a cascade without them."""
    return {**refine_of(earlier.get("params", {})), **given}


def resumed_widths(given: dict[int, int], earlier: dict) -> dict[int, int]:
    """{layer: H} for a resumed run: the widths given, and for the other layers the ones their
    refinement stages were trained with (the earlier run's cascade.json). A checkpoint of another
    width than the network built is refused by name when it loads."""
    out = dict(given)
    for stage, h in earlier.get("hidden", {}).items():
        if (lk := nets.refinement_of(stage)) is not None:
            out.setdefault(lk[0], int(h))
    return out


def refine_of(names) -> dict[int, int]:
    """{layer: K_l} of the refinement stages among stage names ``names``."""
    out: dict[int, int] = {}
    for n in names:
        if (lk := nets.refinement_of(n)) is not None:
            out[lk[0]] = max(out.get(lk[0], 0), lk[1])
    return out
