"""How well an estimate explains the observed depth: a fit measure for frames without labels.

The estimate is drawn as the renderer's hand model (:mod:`hhpe.replay.render`: the palm volume, a
round cone per finger bone with the model's finger radii, a forearm) into the frame's own camera,
and that ideal depth is compared with the observed depth inside the hand's crop cube
(:mod:`hhpe.pipeline.segment`: the cube of ``cube_mm`` around the centre the localiser found; its
window is the square of pixels the crop resamples, its depth range the centre's depth ± half the
cube).

The model of an estimate (:meth:`FitMeasure.estimate`):

- the hand: ``Estimate.hand`` (a left hand's palm volume is the right one's mirror image);
- its scale: the estimate's ``hand_scale`` (the scale of the PSO's hand model) where it has one;
  else, with ``scale="model"`` (the default), the model hand's (1: what the networks were trained
  on, and what the PSO's model is unless told otherwise, so variants compare at one scale), with
  ``scale="palm"`` the Umeyama scale of its six layer-0 joints against the model palm
  (``pso.palm_scale``, as for labelled joints in :meth:`FitMeasure.hand`); clipped to :data:`SCALE_RANGE`;
- the palm volume where the rigid palm sits: the PSO's φ0 (``Estimate.pose``) for the Hybr
  variants, else the palm model Kabsch-fitted to the six layer-0 joints (``hand.fit_palm``);
- the finger bones between the estimate's own joints (for the PSO variants these are the forward
  kinematics of its pose; for the others, whatever bone lengths the networks gave);
- the forearm, which no variant estimates: its direction is fitted to the observed points past
  the wrist (:func:`fit_forearm`), so that the arm inside the cube does not count against every
  estimate alike.

Pixels of the cube's window (:class:`Fit`):

- O, the *observed hand*: a measurement (non-zero) within the cube's depth range;
- M, the *model*: the rendered surface within the cube's depth range;
- ``iou`` = |O ∩ M| / |O ∪ M|;
- a pixel's *depth residual* is ``min(|z_model − z_observed|, RESIDUAL_CAP_MM)``, where a missing
  depth (no model surface, no measurement) is infinitely far, so it counts as the cap: a pixel that
  one of the two leaves empty is as wrong as a surface :data:`RESIDUAL_CAP_MM` off, and depths
  outside the cube still count at their distance (capped). ``depth_residual_mm`` is its median
  over O ∪ M (the cap itself once half the union or more is unmatched); ``depth_residual_both_mm``
  its median over O ∩ M alone (how well the depths agree where both are);
- ``explained``: the share of O whose model surface lies within :data:`EXPLAINED_MM` of the
  observed depth.

A frame the measure cannot judge is a :class:`Fit` with a status, not an exception: ``no_hand``
(no hand found, no cube), ``no_pose`` (no joints, or joints that are not finite), ``empty`` (no
observed depth in the cube, or the cube outside the image). Vectorised numpy and the renderer's
numba kernels; an evaluation-side measure, not in the stream's path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import DEFAULT_SHAPE, HAND_SIDES, N_JOINTS, POSE_DIM, fit_palm
from hhpe.models.rotation import quat_to_matrix
from hhpe.pipeline.pso import palm_scale
from hhpe.pipeline.segment import DEFAULT_LOCATE, _crop_box, check_depth
from hhpe.replay.errors import HhpeError
from hhpe.replay.render import FOREARM_LENGTH_MM, FOREARM_RADIUS_MM, IDEAL, Renderer

if TYPE_CHECKING:
    from hhpe.pipeline.estimator import Estimate

#: An observed hand pixel is explained when the model's surface lies this close to it, mm.
EXPLAINED_MM = 10.0
#: A pixel's depth residual is capped here; a pixel the model or the sensor leaves empty counts as it, mm.
RESIDUAL_CAP_MM = 50.0
#: The hand scale of the model is clipped to this range (the hand_scale option's of hybr_hier_sa).
SCALE_RANGE = (0.5, 2.0)
#: The forearm fit's points start this far past the wrist along the hand's axis (beyond the carpus,
#: whose round cones reach about 7 mm behind the wrist joint), mm at scale 1.
FOREARM_START_MM = 20.0
#: ... and lie within this of the forearm's axis (about 1.5 forearm radii), mm at scale 1.
FOREARM_REACH_MM = 40.0
#: ... and there must be at least this many of them; else the forearm runs straight on from the hand.
FOREARM_MIN_POINTS = 20
#: The fitted forearm is at most this far from straight on (the wrist's flexion and extension
#: limits are about 70-80°), degrees.
FOREARM_MAX_BEND_DEG = 70.0
#: The renderer's forearm cone starts this far past the wrist, mm at scale 1 (``render_kernels.hand_cones``).
FOREARM_START_CONE_MM = 5.0
#: Points this close to the far end of the forearm's points decide whether it leaves the cube, mm.
FOREARM_END_MM = 15.0
#: A point within this many pixels of the window's edge, or this many mm of the depth range's ends,
#: lies at the cube's border.
BORDER_PX, BORDER_MM = 3, 5.0
#: Every this-th observed pixel in each direction feeds the forearm fit.
FOREARM_STRIDE = 2
#: How :meth:`FitMeasure.estimate` scales the model of an estimate that has no ``hand_scale``.
SCALES = ("model", "palm")
#: Statuses of a :class:`Fit`.
FIT_STATUSES = ("ok", "no_hand", "no_pose", "empty")


class FitError(HhpeError, ValueError):
    """An argument the fit measure cannot take (joints of the wrong shape, an unknown hand)."""


@dataclass(frozen=True)
class Fit:
    """One frame's fit (see the module docstring). ``status`` is one of :data:`FIT_STATUSES`;
    the measures are None unless it is ``ok`` (``depth_residual_both_mm`` also when O ∩ M is
    empty). ``observed_px``, ``model_px``, ``both_px``: |O|, |M|, |O ∩ M|; ``hand_scale``: the
    model's scale; ``reason`` says why a frame has no fit."""

    status: str
    reason: str | None = None
    iou: float | None = None
    depth_residual_mm: float | None = None
    depth_residual_both_mm: float | None = None
    explained: float | None = None
    observed_px: int = 0
    model_px: int = 0
    both_px: int = 0
    hand_scale: float | None = None


@dataclass(frozen=True)
class FitMaps:
    """What the last fit compared, for pictures: the window ``(u0, u1, v0, v1)`` (pixels, end
    exclusive), the cube's centre depth (mm) and, over the window, the observed depth (mm, 0:
    none), the model's depth (mm, inf: none), O and M (bool) and each pixel's capped residual (mm;
    NaN outside O ∪ M)."""

    window: tuple[int, int, int, int]
    centre_z_mm: float
    observed_mm: np.ndarray
    model_mm: np.ndarray
    observed: np.ndarray
    model: np.ndarray
    residual_mm: np.ndarray


def fit_forearm(points_mm: np.ndarray, wrist_mm: np.ndarray, camera_from_hand: np.ndarray,
                scale: float, at_border: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """The forearm fitted to observed points: its direction (3,), a unit vector in the hand frame,
    and its length as a fraction of the renderer's ``FOREARM_LENGTH_MM`` (at ``scale``), 0 for no
    forearm.

    ``points_mm`` (N, 3): observed surface points, camera frame; ``wrist_mm`` (3,); ``camera_from_hand``
    (3, 3) the hand's rotation; ``scale`` the hand's; ``at_border`` (N,) bool: which points lie at
    the border of the region they come from (the cube's window or depth range). Each point is first moved back along its
    viewing ray by π/4 of the forearm's radius (the mean depth of a cylinder's visible half below
    its axis); then the points more than :data:`FOREARM_START_MM` past the wrist along the hand's
    axis and within :data:`FOREARM_REACH_MM` of the current forearm axis give the new axis, their
    mean direction from the wrist; twice, from the axis straight on (the hand frame's −y). Bent
    at most :data:`FOREARM_MAX_BEND_DEG`. The length: full, when points at the far end (within
    :data:`FOREARM_END_MM` of the 98th percentile of the points' distance along the axis) lie at the
    border (the arm goes on out of the region, which cuts the model as it cuts the observation);
    else the renderer's forearm cut where its round end reaches that percentile (an arm that ends:
    a stub, a sleeve's edge; :func:`_stub_length`); none when that leaves no cone.
    No forearm (straight on, length 0) when fewer than :data:`FOREARM_MIN_POINTS` points are there:
    the sensor does not see one (a dropout, a sleeve beyond the cube).
    """
    R = np.asarray(camera_from_hand, dtype=np.float64)
    straight = -R[:, 1]
    p = np.asarray(points_mm, dtype=np.float64)
    if len(p) < FOREARM_MIN_POINTS:
        return R.T @ straight, 0.0
    rays = p / np.linalg.norm(p, axis=1, keepdims=True)
    d = p + (math.pi / 4 * FOREARM_RADIUS_MM[0] * scale) * rays - np.asarray(wrist_mm, dtype=np.float64)
    past = d @ straight > FOREARM_START_MM * scale
    axis, length = straight, 0.0
    for _ in range(2):
        along = d @ axis
        lateral = np.linalg.norm(d - along[:, None] * axis, axis=1)
        near = past & (along > 0) & (lateral < FOREARM_REACH_MM * scale)
        if near.sum() < FOREARM_MIN_POINTS:
            break
        mean = d[near].mean(axis=0)
        axis = mean / np.linalg.norm(mean)
        end_mm = float(np.percentile(along[near], 98))
        leaves = at_border is not None and bool(np.any(at_border & near & (along >= end_mm - FOREARM_END_MM)))
        length = 1.0 if leaves else _stub_length(end_mm / scale)
    cos_max = math.cos(math.radians(FOREARM_MAX_BEND_DEG))
    c = float(axis @ straight)
    if c < cos_max:  # bend it back to the limit, in the plane of the two
        perp = axis - c * straight
        perp /= np.linalg.norm(perp)
        axis = cos_max * straight + math.sin(math.radians(FOREARM_MAX_BEND_DEG)) * perp
    return R.T @ axis, length


def _stub_length(end_mm: float) -> float:
    """The length (a fraction of ``FOREARM_LENGTH_MM``, 0: none) of the renderer's forearm cut so
    that its round end (a sphere of the far radius, as the renderer draws a short forearm) reaches
    ``end_mm`` past the wrist (scale 1)."""
    length_mm = end_mm - FOREARM_RADIUS_MM[1]
    return 0.0 if length_mm <= FOREARM_START_CONE_MM else min(length_mm / FOREARM_LENGTH_MM, 1.0)


class FitMeasure:
    """Fits of estimates to frames (module docstring); owns a renderer for the frame's camera (made
    again when the intrinsics change). Not thread-safe. ``cube_mm``: the side of the hand's crop
    cube (the models' ``crop.cube_mm``); ``scale``: one of :data:`SCALES`, the scale of the model of
    an estimate without a ``hand_scale`` (module docstring). After each fit that got to compare pixels, :attr:`maps`
    holds what it compared (else None)."""

    def __init__(self, *, cube_mm: float = DEFAULT_LOCATE.cube_mm, scale: str = "model") -> None:
        if not (math.isfinite(cube_mm) and cube_mm > 0):
            raise FitError(f"cube_mm must be a positive number of mm, got {cube_mm!r}")
        if scale not in SCALES:
            raise FitError(f"scale must be one of {', '.join(SCALES)}, got {scale!r}")
        self.cube_mm = float(cube_mm)
        self.scale = scale
        self._renderer: Renderer | None = None
        self._pose = np.zeros(POSE_DIM)
        self.maps: FitMaps | None = None

    def _renderer_for(self, intrinsics: Intrinsics) -> Renderer:
        if self._renderer is None or self._renderer.intrinsics != intrinsics:
            self._renderer = Renderer(intrinsics, IDEAL)
        return self._renderer

    def estimate(self, depth_mm: np.ndarray, intrinsics: Intrinsics, est: Estimate) -> Fit:
        """The fit of an estimator's :class:`~hhpe.pipeline.estimator.Estimate` to its frame.

        Raises:
            DepthFrameError: ``depth_mm`` is not a uint16 image of the intrinsics' size.
        """
        self.maps = None
        if est.status == "no_hand" or est.centre_mm is None:
            check_depth(depth_mm, intrinsics)
            return Fit("no_hand", reason=est.reason or "the estimator found no hand")
        if est.status == "no_pose":
            check_depth(depth_mm, intrinsics)
            return Fit("no_pose", reason=est.reason or "the estimator found no pose")
        scale = est.hand_scale if est.hand_scale is not None or self.scale == "palm" else DEFAULT_SHAPE.scale
        return self.hand(depth_mm, intrinsics, joints_mm=est.joints_mm, centre_mm=est.centre_mm, hand=est.hand,
                         pose=est.pose, hand_scale=scale)

    def hand(self, depth_mm: np.ndarray, intrinsics: Intrinsics, *, joints_mm: np.ndarray, centre_mm: np.ndarray,
             hand: str = "right", pose: np.ndarray | None = None, hand_scale: float | None = None,
             forearm_dir_hand: np.ndarray | None = None, forearm_length: float = 1.0) -> Fit:
        """The fit of a hand given by its joints ``joints_mm`` (21, 3), camera frame mm, of side
        ``hand``, in the cube around ``centre_mm`` (3,); ``pose`` (52,) and ``hand_scale`` as an
        Estimate's (optional: the palm is then Kabsch-fitted, the scale read off the palm joints, as
        is right for labels, whose palm is the hand's);
        ``forearm_dir_hand`` (3,) a unit vector in the hand frame and ``forearm_length`` (a
        fraction of the renderer's, 0: none) give the forearm where it is known (a synthetic
        frame's); with no direction both are fitted (:func:`fit_forearm`).

        Raises:
            DepthFrameError: ``depth_mm`` is not a uint16 image of the intrinsics' size.
            FitError: ``joints_mm`` is not (21, 3), ``pose`` not (52,), or ``hand`` not right/left.
        """
        self.maps = None
        check_depth(depth_mm, intrinsics)
        joints = np.asarray(joints_mm, dtype=np.float64)
        if joints.shape != (N_JOINTS, 3):
            raise FitError(f"joints_mm must be ({N_JOINTS}, 3) mm, got shape {joints.shape}")
        if hand not in HAND_SIDES:
            raise FitError(f"hand must be one of {', '.join(HAND_SIDES)}, got {hand!r}")
        bad = np.flatnonzero(~np.isfinite(joints).all(axis=1))
        if bad.size:
            return Fit("no_pose", reason=f"joints {bad.tolist()} are not finite")
        centre = None if centre_mm is None else np.asarray(centre_mm, dtype=np.float64)
        if centre is None or centre.shape != (3,) or not np.isfinite(centre).all() or centre[2] <= 0:
            return Fit("no_hand", reason=f"no hand centre to put the cube at (got {centre_mm!r})")
        shape = DEFAULT_SHAPE.with_side(hand)
        scale = float(hand_scale) if hand_scale is not None else palm_scale(shape.palm, joints[:6])
        if not math.isfinite(scale):
            return Fit("no_pose", reason=f"the hand scale is not finite ({scale})")
        scale = float(np.clip(scale, *SCALE_RANGE))
        shape = shape.scaled(scale)
        if pose is not None:
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (POSE_DIM,):
                raise FitError(f"pose must be ({POSE_DIM},), got shape {pose.shape}")
        phi0 = pose[:7] if pose is not None and np.isfinite(pose[:7]).all() else fit_palm(joints, shape)
        if not (np.isfinite(phi0).all() and np.linalg.norm(phi0[:4]) > 0):
            return Fit("no_pose", reason="the palm joints admit no palm pose")

        K = intrinsics
        cu, cv, su, sv, zc, r = _crop_box(centre, self.cube_mm, K)
        u0, u1 = max(math.ceil(cu - su), 0), min(math.floor(cu + su) + 1, K.width)
        v0, v1 = max(math.ceil(cv - sv), 0), min(math.floor(cv + sv) + 1, K.height)
        if u0 >= u1 or v0 >= v1:
            return Fit("empty", reason="the hand's cube lies outside the image", hand_scale=scale)
        window = (slice(v0, v1), slice(u0, u1))
        observed_mm = depth_mm[window].astype(np.float32)
        lo, hi = zc - r, zc + r
        O = (observed_mm > 0) & (observed_mm >= lo) & (observed_mm <= hi)
        if not O.any():
            return Fit("empty", reason="no observed depth in the hand's cube", hand_scale=scale)

        if forearm_dir_hand is None:
            R = quat_to_matrix(phi0[:4] / np.linalg.norm(phi0[:4]))
            vv, uu = np.nonzero(O[::FOREARM_STRIDE, ::FOREARM_STRIDE])
            vv, uu = vv * FOREARM_STRIDE, uu * FOREARM_STRIDE
            z = observed_mm[vv, uu]
            points = K.backproject(np.column_stack([uu + u0, vv + v0, z]))
            h, w = O.shape
            at_border = ((np.minimum(uu, w - 1 - uu) < BORDER_PX) | (np.minimum(vv, h - 1 - vv) < BORDER_PX)
                         | (z < lo + BORDER_MM) | (z > hi - BORDER_MM))
            forearm_dir_hand, forearm_length = fit_forearm(points, joints[0], R, scale, at_border)

        self._pose[:7] = phi0
        renderer = self._renderer_for(K)
        prims = renderer.hand_primitives(self._pose, joints, np.asarray(forearm_dir_hand, dtype=np.float64), shape,
                                         forearm_length)
        if forearm_length <= 0:
            prims = prims[:-1]   # the forearm is the last cone
        model_mm = renderer.model_depth(prims)[window]
        M = (model_mm >= lo) & (model_mm <= hi)
        union, both = O | M, O & M
        with np.errstate(invalid="ignore"):
            # A missing depth is infinitely far: |inf - z| is the cap; outside the union inf - inf is NaN.
            residual = np.minimum(np.abs(model_mm - np.where(observed_mm > 0, observed_mm, np.inf)), RESIDUAL_CAP_MM)
        residual[~union] = np.nan
        self.maps = FitMaps((u0, u1, v0, v1), zc, observed_mm, model_mm.copy(), O, M, residual)
        n_o, n_m, n_b, n_u = int(O.sum()), int(M.sum()), int(both.sum()), int(union.sum())
        return Fit("ok", iou=n_b / n_u, depth_residual_mm=float(np.median(residual[union])),
                   depth_residual_both_mm=float(np.median(residual[both])) if n_b else None,
                   explained=float(np.count_nonzero(residual[O] <= EXPLAINED_MM) / n_o),
                   observed_px=n_o, model_px=n_m, both_px=n_b, hand_scale=scale)


def summarise(fits: list[Fit]) -> dict:
    """A variant's fit over a source's frames (JSON-ready): ``frames_fitted``, the frames of each
    other status (``no_fit``), the mean and median over the fitted frames of ``iou``,
    ``depth_residual_mm``, ``depth_residual_both_mm``, ``explained`` and the model's ``hand_scale``
    (None when no frame was fitted), the constants of the definition, and ``per_frame`` (each
    frame's status and measures, None where it has none)."""
    keys = ("iou", "depth_residual_mm", "depth_residual_both_mm", "explained", "hand_scale")
    ok = [f for f in fits if f.status == "ok"]
    out: dict = {"frames_fitted": len(ok),
                 "no_fit": {s: sum(f.status == s for f in fits) for s in FIT_STATUSES[1:]},
                 "explained_mm": EXPLAINED_MM, "residual_cap_mm": RESIDUAL_CAP_MM}
    for k in keys:
        values = np.array([getattr(f, k) for f in ok if getattr(f, k) is not None], dtype=np.float64)
        out[k] = float(values.mean()) if values.size else None
        out[f"{k}_median"] = float(np.median(values)) if values.size else None
    out["per_frame"] = {"status": [f.status for f in fits], **{k: [getattr(f, k) for f in fits] for k in keys}}
    return out


__all__ = ["EXPLAINED_MM", "FIT_STATUSES", "RESIDUAL_CAP_MM", "Fit", "FitError", "FitMaps", "FitMeasure",
           "fit_forearm", "summarise"]
