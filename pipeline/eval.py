"""Run estimator variants over a source, as the paper's Sec. 5.1 (the command, ``hhpe-eval``:
:mod:`hhpe.pipeline.cli.eval`).

On a source with ground truth, errors are 3-D distances (mm) between predicted and true joints,
with the hand centre the pipeline itself detected (never the ground truth's). A frame where a
variant finds no hand counts as a failure at every threshold and is left out of the mean errors
(its count is reported). Joints a dataset has no counterpart for are left out (NaN rows of
``joints_mm``); on NYU the published 14-joint subset is scored (``nyu14_error``).

On every source, labelled or not, each variant's estimate is also rendered as the hand model and
compared with the observed depth in the hand's cube (:mod:`hhpe.pipeline.fit`: silhouette IoU,
depth residual, the share of the observed hand explained; docs/fit-measure.md): on a source
without labels that is all there is, on a labelled one it stands beside the joint errors, with
the fit of the ground truth itself (``truth_fit``: what the measure gives a perfect estimate there).
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from hhpe.models.hand import (
    BONES,
    FINGER_NAMES,
    JOINT_FINGER,
    JOINT_NAMES,
    LAYER_JOINTS,
    N_FINGERS,
    N_JOINTS,
    N_LAYERS,
    joint_index,
    reference_bone_lengths,
)
from hhpe.replay.errors import HhpeError, SettingError


class EvalError(HhpeError):
    """An evaluation that cannot run or be kept: a camera for a source, a source labelled in some
    frames only, no labelled source to plot, a plot or manifest that cannot be written."""

THRESHOLDS_MM = tuple(range(10, 81, 10))
#: A frame fails when its worst joint is further off than this (the issue's 30 mm target).
FAIL_MM = 30.0
#: Each finger's joints from its root (layer 0) to its tip, (5, 4).
FINGER_CHAINS = np.array([[joint_index(layer, f) for layer in range(N_LAYERS)] for f in range(1, N_FINGERS + 1)])


#: A true joint is *hidden* when the depth measured at its pixel lies more than this in front of it
#: (another part of the hand, or something else, is between it and the camera; a joint's own
#: surface lies about a finger's radius, 5-10 mm, in front of it).
HIDDEN_MM = 25.0


#: A finger points away from the camera when the cosine of its root -> tip direction with the
#: viewing ray to its root is above this (an angle under 72.5°).
AWAY_COS = 0.3


def hidden_joints(depth_mm: np.ndarray, intrinsics, joints_mm: np.ndarray, gap_mm: float = HIDDEN_MM) -> np.ndarray:
    """(J,) bool: which of ``joints_mm`` (J, 3), camera frame, the depth image does not show.

    A joint is hidden when the median of the measured (non-zero) depths in the 3×3 pixels around
    its projection is more than ``gap_mm`` in front of it, when none of them has a measurement, or
    when it projects outside the image. A joint without a label (NaN) is not hidden.
    """
    uvz = intrinsics.project(joints_mm)
    ok = np.isfinite(uvz).all(axis=1) & (uvz[:, 2] > 0)
    u = np.rint(np.where(ok, uvz[:, 0], -10)).astype(np.int64)
    v = np.rint(np.where(ok, uvz[:, 1], -10)).astype(np.int64)
    h, w = depth_mm.shape
    inside = ok & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    du, dv = np.meshgrid(np.arange(-1, 2), np.arange(-1, 2))
    uu = np.clip(u[:, None] + du.ravel(), 0, w - 1)
    vv = np.clip(v[:, None] + dv.ravel(), 0, h - 1)
    win = depth_mm[vv, uu].astype(np.float64)                       # (J, 9)
    win[win == 0] = np.nan
    unmeasured = np.isnan(win).all(axis=1)
    win[unmeasured] = 0.0
    seen = np.nanmedian(win, axis=1)
    hidden = ~inside | unmeasured | (uvz[:, 2] - seen > gap_mm)
    return hidden & ~np.isnan(joints_mm).any(axis=1)


def worst_joints(err: np.ndarray, found: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's worst joint, from ``err`` (N, 21) (NaN: not labelled, or no pose): its error
    (N,), inf for a frame with no pose, and its index (N,)."""
    scored = np.where(np.isnan(err), -np.inf, err)
    return np.where(found, scored.max(axis=1), np.inf), scored.argmax(axis=1)


def _mean_of(values: list, rows: tuple[int, ...]) -> float | None:
    got = [values[j] for j in rows if values[j] is not None]
    return float(np.mean(got)) if got else None


def bone_length_error(joints: np.ndarray) -> float:
    """Mean |predicted − model| bone length over the 20 bones, mm."""
    parent = np.array([b[0] for b in BONES])
    child = np.array([b[1] for b in BONES])
    lengths = np.linalg.norm(joints[..., child, :] - joints[..., parent, :], axis=-1)
    return float(np.nanmean(np.abs(lengths - reference_bone_lengths())))


def failures(err: np.ndarray, pred: np.ndarray, truth: np.ndarray, found: np.ndarray) -> dict:
    """Where the frames with a pose whose worst joint is beyond :data:`FAIL_MM` fail (frames
    with no hand, failures too, have nothing to break down).

    ``worst_joint``: the share of those frames each joint is the worst of (joints that never
    are are left out). ``reach_error_mm``: per finger, the mean of predicted minus true
    root → tip distance (mm) over the failing frames whose worst joint is on that finger
    (``failing``; None when there are none) and over all frames with a pose (``all``); negative
    means the finger is estimated more curled than it is. A finger the source does not label is None.
    ``finger_error_mm``: over the failing frames whose worst joint is a finger's, the mean error of
    that finger's joints layer by layer (root, layer 1, 2, tip; None for a layer the source does not
    label there): where along the chain it goes wrong. ``away_from_camera``: the share of those
    fingers (``failing``) and of all labelled fingers of the frames with a pose (``all``) whose true
    root → tip direction points away from the camera (cosine with the viewing ray to the root
    above :data:`AWAY_COS`: the tip behind the root, seen end-on from the palm's side).
    """
    e = err[found]
    worst, wj = (a[found] for a in worst_joints(err, found))
    fail = worst > FAIL_MM
    counts = np.bincount(wj[fail], minlength=len(JOINT_NAMES))
    reach: dict[str, dict | None] = {}
    for f, name in enumerate(FINGER_NAMES, start=1):
        root, tip = FINGER_CHAINS[f - 1, 0], FINGER_CHAINS[f - 1, -1]
        d = (np.linalg.norm(pred[found, tip] - pred[found, root], axis=-1)
             - np.linalg.norm(truth[found, tip] - truth[found, root], axis=-1))
        ok = ~np.isnan(d)
        mine = ok & fail & (JOINT_FINGER[wj] == f)
        reach[name] = None if not ok.any() else {
            "failing": float(np.mean(d[mine])) if mine.any() else None,
            "all": float(np.mean(d[ok]))}
    on_finger = fail & (JOINT_FINGER[wj] > 0)
    fingers = JOINT_FINGER[wj[on_finger]] - 1                     # the finger each failing frame fails on
    chain = FINGER_CHAINS[fingers]                                # (M, 4) joint indices, root to tip
    along = np.take_along_axis(e[on_finger], chain, axis=1)
    n = (~np.isnan(along)).sum(axis=0)
    sums = np.nansum(along, axis=0)
    finger_error = [float(x / k) if k else None for x, k in zip(sums, n, strict=True)] if len(along) else None
    t = truth[found]
    direction = t[:, FINGER_CHAINS[:, -1]] - t[:, FINGER_CHAINS[:, 0]]          # (M, 5, 3) root -> tip
    ray = t[:, FINGER_CHAINS[:, 0]]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (direction * ray).sum(-1) / (np.linalg.norm(direction, axis=-1) * np.linalg.norm(ray, axis=-1))
    away, labelled = cos > AWAY_COS, ~np.isnan(cos)
    failing_finger = (np.flatnonzero(on_finger), fingers)
    mine = away[failing_finger][labelled[failing_finger]]
    return {
        "threshold_mm": FAIL_MM,
        "frames": int(fail.sum()),
        "worst_joint": {JOINT_NAMES[j]: float(c / fail.sum()) for j, c in enumerate(counts) if c},
        "reach_error_mm": reach,
        "finger_error_mm": finger_error,
        "away_from_camera": {"cos": AWAY_COS,
                             "failing": float(mine.mean()) if mine.size else None,
                             "all": float(away[labelled].mean()) if labelled.any() else None},
    }


def occlusion(err: np.ndarray, found: np.ndarray, hidden: np.ndarray) -> dict:
    """The error of the joints the depth image shows against those it does not (``hidden``
    (N, 21) bool, :func:`hidden_joints` of the true joints), over the frames with a pose.

    ``joints_hidden``: the share of labelled joints that are hidden; ``error_visible_mm`` /
    ``error_hidden_mm``: their mean errors (None when there are none); ``frames_all_visible``: the
    share of frames (all, with a pose or not) with every labelled joint visible, and
    ``all_visible_within_30mm`` the share of those whose worst joint is within :data:`FAIL_MM`
    (None when there are none); ``failing_worst_hidden``: of the frames with a pose whose worst
    joint is beyond :data:`FAIL_MM`, the share where that joint is hidden.
    """
    labelled = ~np.isnan(err)
    e, h, lab = err[found], hidden[found], labelled[found]
    vis, hid = lab & ~h, lab & h
    worst, wj = worst_joints(err, found)
    all_vis = ~hidden.any(axis=1)
    fail = found & (worst > FAIL_MM)
    return {
        "hidden_mm": HIDDEN_MM,
        "joints_hidden": float(hid.sum() / lab.sum()) if lab.any() else None,
        "error_visible_mm": float(e[vis].mean()) if vis.any() else None,
        "error_hidden_mm": float(e[hid].mean()) if hid.any() else None,
        "frames_all_visible": float(all_vis.mean()) if len(all_vis) else None,
        "all_visible_within_30mm": float(np.mean(worst[all_vis] <= FAIL_MM)) if all_vis.any() else None,
        "failing_worst_hidden": float(hidden[fail, wj[fail]].mean()) if fail.any() else None,
    }


def metrics(pred: np.ndarray, truth: np.ndarray, found: np.ndarray, ms: np.ndarray,
            hidden: np.ndarray | None = None) -> dict:
    """``pred``/``truth`` (N, 21, 3) mm, ``found`` (N,) bool, ``ms`` (N,) per-frame time;
    ``hidden`` (N, 21) bool, which true joints the depth image does not show (adds ``occlusion``)."""
    err = np.linalg.norm(pred - truth, axis=-1)                 # (N, 21), NaN where no label/pose
    scored = ~np.all(np.isnan(truth), axis=(0, 2))              # joints the source labels at all
    e = err[found][:, scored]
    worst = worst_joints(err, found)[0]
    per_joint = [None if not s else float(np.nanmean(err[found, j])) for j, s in enumerate(scored)]
    out = {
        "mean_error_mm": float(np.nanmean(e)) if e.size else None,
        "per_joint_error_mm": per_joint,
        "per_layer_error_mm": [_mean_of(per_joint, rows) for rows in LAYER_JOINTS],
        "frames_within_mm": {str(d): float(np.mean(worst <= d)) for d in THRESHOLDS_MM},
        "joints_within_mm": {str(d): float(np.mean(np.where(found[:, None], err[:, scored], np.inf) <= d))
                             for d in THRESHOLDS_MM},
        "bone_length_error_mm": bone_length_error(pred[found]) if found.any() else None,
        "ms_per_frame": float(np.mean(ms)),
        "ms_p50": float(np.median(ms)),
        "no_hand_frames": int((~found).sum()),
        "failures": failures(err, pred, truth, found),
    }
    if hidden is not None:
        out["occlusion"] = occlusion(err, found, hidden)
    return out


def wrong_hand_frames(centres: np.ndarray, truth: np.ndarray) -> int:
    """Frames whose hand centre (N, 3) mm lies farther than ``LOCATED_MM`` from every true joint
    (N, 21, 3): the localiser took another blob (a frame without a centre is a ``no_hand`` frame,
    not counted here)."""
    from hhpe.models.data import LOCATED_MM

    d = np.linalg.norm(truth - centres[:, None], axis=-1)       # (N, 21), NaN: no centre or no label
    near = np.where(np.isnan(d), np.inf, d).min(axis=1)
    return int(np.sum(np.isfinite(centres[:, 0]) & (near > LOCATED_MM)))


def evaluate(source_uri: str, variants: Sequence[str], *, frames: int | None = None,
             models_dir: str | None = None, progress: Callable[[int, int, float], None] | None = None,
             overlay: str | Path | None = None,
             overlay_every: int = 1, hand: str | None = None, fit_scale: str = "model") -> dict:
    """Each variant's :func:`metrics` on the first ``frames`` frames of ``source_uri``.

    Each variant's result also holds ``fit`` (:func:`hhpe.pipeline.fit.summarise` of its fit to
    every frame). A source whose first frame has no labels is evaluated by the fit alone
    (``labelled`` False: each variant then has ``fit``, its times and its frames with no hand);
    a labelled one also gets ``truth_fit``, the fit of its ground truth (the localiser's cube; the
    hand scale its frames' ``extras`` give, else its palm's). ``fit_scale``: the scale of the model
    of an estimate without a hand scale (``FitMeasure``'s ``scale``; the result's ``fit_scale``).

    ``overlay``: a folder for overlay pictures (:mod:`hhpe.pipeline.overlay`) of every
    ``overlay_every``-th frame, ``overlay/<source slug>/<variant slug>/<frame:06d>.png``, and of
    its fit, ``<frame:06d>.fit.png`` (for frames with a fit); the result then also holds
    ``overlay_dir``, ``overlays`` and ``fit_overlays`` (pictures written). ``hand``: the hand in
    view (default: the source's, else right; the result's ``hand``). ``progress(done, n,
    seconds)``, if given, is called every 50 frames and after the last. Raises HhpeError (an
    OverlayError when the folder cannot be written, before any frame is estimated; an error when
    a labelled source has a frame without labels).
    """
    from hhpe.pipeline.diagnostics import Diagnostic, create_diagnostic
    from hhpe.pipeline.estimator import ModelSet
    from hhpe.pipeline.fit import FitMeasure, summarise
    from hhpe.pipeline.mirror import hand_in_view
    from hhpe.pipeline.overlay import frame_overlay, overlay_dir, render_fit_overlay, slug, write_overlay
    from hhpe.pipeline.segment import DEFAULT_LOCATE, HandLocator, LocateConfig
    from hhpe.replay.sources import IndexedSource, open_source

    if overlay_every < 1:
        raise SettingError("overlay_every", f"{{setting}} must be at least 1, got {overlay_every}")

    src = open_source(source_uri)
    hand = hand_in_view(src, hand)
    independent = src.independent
    if not isinstance(src, IndexedSource):
        # A replay read in order (a RealSense .bag): its first frames, read once.
        in_order = src
        try:
            if in_order.live:
                raise EvalError(f"{source_uri}: a camera; hhpe-eval takes recorded frames (record them with "
                                "hhpe-record, then evaluate the recording)")
            src = list(itertools.islice(in_order, frames))
        finally:
            in_order.close()
    n = len(src) if frames is None else min(frames, len(src))
    models = ModelSet(models_dir)
    estimators = {v: create_diagnostic(v, models, hand=hand) for v in variants}
    overlay_dirs = ({v: overlay_dir(Path(overlay) / slug(source_uri) / slug(v)) for v in variants}
                    if overlay is not None else {})
    overlays = fit_overlays = 0
    crop = models.manifest["crop"]
    fit_measure = FitMeasure(cube_mm=float(crop["cube_mm"]), scale=fit_scale)
    fits: dict[str, list] = {v: [] for v in variants}
    truth_fits: list = []
    # The ground truth's cube: the localiser's, as the estimators find it.
    truth_locator = HandLocator(LocateConfig(**{**DEFAULT_LOCATE.__dict__, "cube_mm": float(crop["cube_mm"])}),
                                size=int(crop["size"]))
    labelled = n > 0 and src[0].joints_mm is not None
    pred = {v: np.full((n, N_JOINTS, 3), np.nan) for v in variants}
    centres = {v: np.full((n, 3), np.nan) for v in variants}
    ms = {v: np.zeros(n) for v in variants}
    scale: dict[str, float] = {}
    truth = np.full((n, N_JOINTS, 3), np.nan)
    hidden = np.zeros((n, N_JOINTS), bool)
    # Frames drawn independently (the synthetic test sets): no frame's pose informs the next.
    t0 = time.time()
    for i in range(n):
        f = src[i]
        if (f.joints_mm is not None) != labelled:
            raise EvalError(f"{source_uri}: frame {i} has {'no ' if labelled else ''}ground truth and frame 0 "
                            f"{'has' if labelled else 'has none'}; hhpe-eval takes a source labelled throughout, "
                            "or one without labels")
        if labelled:
            truth[i] = f.joints_mm
            hidden[i] = hidden_joints(f.depth_mm, f.intrinsics, f.joints_mm)
            centre = truth_locator.locate(f.depth_mm, f.intrinsics)
            truth_fits.append(fit_measure.hand(f.depth_mm, f.intrinsics, joints_mm=f.joints_mm, centre_mm=centre,
                                               hand=hand, hand_scale=f.extras.get("hand_scale")))
        for v, est in estimators.items():
            if isinstance(est, Diagnostic):
                est.truth = f.joints_mm      # an oracle variant (``hier_sa?oracle=0``)
            if independent:
                est.forget_hand()
            t = time.perf_counter()
            e = est(f.depth_mm, f.intrinsics)
            ms[v][i] = (time.perf_counter() - t) * 1e3
            if e.status != "no_hand":
                pred[v][i] = e.joints_mm
            if e.centre_mm is not None:
                centres[v][i] = e.centre_mm
            if e.hand_scale is not None:
                scale[v] = e.hand_scale
            fits[v].append(fit_measure.estimate(f.depth_mm, f.intrinsics, e))
            if overlay_dirs and i % overlay_every == 0:
                picture = frame_overlay(f, e, title=f"{source_uri} frame {i}  {v}")
                write_overlay(overlay_dirs[v] / f"{i:06d}.png", picture)
                overlays += 1
                if fit_measure.maps is not None:
                    picture = render_fit_overlay(fit_measure.maps, fits[v][-1], f.intrinsics,
                                                 title=f"frame {i}  {v}")
                    write_overlay(overlay_dirs[v] / f"{i:06d}.fit.png", picture)
                    fit_overlays += 1
        if progress is not None and (i % 50 == 0 or i == n - 1):
            progress(i + 1, n, time.time() - t0)
    out = {"source": source_uri, "frames": n, "labelled": labelled, "models": str(models.directory), "hand": hand,
           "models_hand": models.hand, "fit_scale": fit_scale, "variants": {}}
    if overlay is not None:
        out["overlay_dir"] = str(Path(overlay) / slug(source_uri))
        out["overlays"] = overlays
        out["fit_overlays"] = fit_overlays
    for v in variants:
        found = ~np.all(np.isnan(pred[v]), axis=(1, 2))
        if labelled:
            out["variants"][v] = metrics(pred[v], truth, found, ms[v], hidden)
            out["variants"][v]["wrong_hand_frames"] = wrong_hand_frames(centres[v], truth)
        else:
            out["variants"][v] = {"ms_per_frame": float(np.mean(ms[v])) if n else None,
                                  "ms_p50": float(np.median(ms[v])) if n else None,
                                  "no_hand_frames": int((~found).sum())}
        out["variants"][v]["fit"] = summarise(fits[v])
        if labelled:
            with np.errstate(invalid="ignore"):
                frame_error = np.nanmean(np.linalg.norm(pred[v] - truth, axis=-1), axis=1)
            out["variants"][v]["fit"]["error_correlation"] = error_correlation(out["variants"][v]["fit"], frame_error)
        if v in scale:  # the hand scale the PSO's model used at the end (estimated with hand_scale=auto)
            out["variants"][v]["hand_scale"] = scale[v]
    if labelled:
        out["truth_fit"] = summarise(truth_fits)
    return out


def plot(results: list[dict], path: str | Path) -> None:
    """Frames-within-D curves of every variant (the paper's Fig. 5), one panel per labelled source.

    Raises EvalError when none of ``results`` is labelled, or the file cannot be written."""
    import cv2

    results = [r for r in results if r.get("labelled", True)]
    if not results:
        raise EvalError(f"{path}: no labelled source to plot joint errors of (the fit has no curves)")

    colours = [(200, 80, 30), (40, 160, 40), (30, 30, 200), (160, 40, 160), (0, 150, 200), (90, 90, 90)]
    W, H, m = 560, 420, 60
    panels = []
    for res in results:
        img = np.full((H, W, 3), 255, np.uint8)
        x0, y0, x1, y1 = m, 30, W - 20, H - m

        def px(d, f, x0=x0, x1=x1, y0=y0, y1=y1):
            return int(x0 + d / 80 * (x1 - x0)), int(y1 - f * (y1 - y0))

        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        for d in range(0, 81, 10):
            x, _ = px(d, 0)
            cv2.line(img, (x, y1), (x, y1 + 4), (0, 0, 0), 1)
            cv2.putText(img, str(d), (x - 8, y1 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for k in range(0, 11, 2):
            _, y = px(0, k / 10)
            cv2.line(img, (x0 - 4, y), (x0, y), (0, 0, 0), 1)
            cv2.putText(img, f"{k * 10}%", (x0 - 40, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                        cv2.LINE_AA)
        cv2.putText(img, "max joint error D (mm)", (x0 + 150, H - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"frames with every joint within D: {res['source']}", (x0, 20),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        for k, (v, r) in enumerate(res["variants"].items()):
            c = colours[k % len(colours)]
            pts = [px(0, 0)] + [px(int(d), f) for d, f in r["frames_within_mm"].items()]
            cv2.polylines(img, [np.array(pts, np.int32)], False, c, 2, cv2.LINE_AA)
            cv2.putText(img, v, (x0 + 10, y0 + 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, c, 1, cv2.LINE_AA)
        panels.append(img)
    if not cv2.imwrite(str(path), np.hstack(panels)):
        raise EvalError(f"{path}: cannot write the plot")


def _rounded(x: float | None, digits: int) -> float | None:
    return None if x is None else round(x, digits)


def summary(m: dict) -> dict:
    """What the manifest keeps of one variant's results (on a source without labels: the fit)."""
    out: dict = {}
    if "mean_error_mm" in m:
        out = {"mean_error_mm": _rounded(m["mean_error_mm"], 2),
               "frames_within_mm": {d: round(m["frames_within_mm"][d], 4) for d in ("20", "30", "40")},
               "bone_length_error_mm": _rounded(m["bone_length_error_mm"], 5)}
    out["no_hand_frames"] = m["no_hand_frames"]
    if "wrong_hand_frames" in m:
        out["wrong_hand_frames"] = m["wrong_hand_frames"]
    if "fit" in m:
        f = m["fit"]
        out["fit"] = {"iou": _rounded(f["iou"], 4), "depth_residual_mm": _rounded(f["depth_residual_mm"], 2),
                      "explained": _rounded(f["explained"], 4), "frames_fitted": f["frames_fitted"]}
    if "hand_scale" in m:
        out["hand_scale"] = m["hand_scale"]
    return out


def record_in_manifest(models, key: str, command: str, results: list[dict]) -> Path:
    """Write ``evaluation[key] = {command, results}`` into ``models``' manifest (a ModelSet),
    replacing the file atomically; returns its path."""
    import fcntl
    import os

    path = models.directory / "manifest.json"
    entry = {"command": command, "frames": {r["source"]: r["frames"] for r in results},
             "results": {r["source"]: {v: summary(m) for v, m in r["variants"].items()} for r in results}}
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        # Locked: two evaluations recording at once both land.
        with open(path.with_name(f".{path.name}.lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            manifest = json.loads(path.read_text())
            manifest.setdefault("evaluation", {})[key] = entry
            tmp.write_text(json.dumps(manifest, indent=2) + "\n")
            os.replace(tmp, path)
    except OSError as e:
        raise EvalError(f"{path}: cannot record the evaluation ({e.strerror or e})") from None
    return path


def _occlusion_line(o: dict) -> str:
    def pc(x):
        return "-" if x is None else f"{100 * x:.1f}%"

    def mm(x):
        return "-" if x is None else f"{x:.1f}"

    return (f"{pc(o['joints_hidden'])} hidden; error {mm(o['error_visible_mm'])} / {mm(o['error_hidden_mm'])} mm; "
            f"all visible {pc(o['frames_all_visible'])} of frames, {pc(o['all_visible_within_30mm'])} of them within; "
            f"failing, worst hidden {pc(o['failing_worst_hidden'])}")


def joint_tables(r: dict) -> str:
    """The joint-error tables of one labelled source's results, as printed."""
    lines = []
    lines.append(f"  {'variant':<12} {'mean mm':>8} {'≤20mm':>6} {'≤30mm':>6} {'≤40mm':>6} {'bones mm':>8} "
                 f"{'ms':>6} {'no hand':>7} {'other':>5}  layers 0/1/2/3 mm")
    for v, m in r["variants"].items():
        fw = m["frames_within_mm"]
        mean = f"{m['mean_error_mm']:.2f}" if m["mean_error_mm"] is not None else "-"
        bones = f"{m['bone_length_error_mm']:.2f}" if m["bone_length_error_mm"] is not None else "-"
        lines.append(f"  {v:<12} {mean:>8} {fw['20'] * 100:5.1f}% {fw['30'] * 100:5.1f}% {fw['40'] * 100:5.1f}% "
                     f"{bones:>8} {m['ms_per_frame']:6.2f} {m['no_hand_frames']:7d} "
                     f"{m.get('wrong_hand_frames', 0):5d}  "
                     + "/".join("-" if x is None else f"{x:.1f}" for x in m["per_layer_error_mm"]))
    lines.append(f"  frames with a joint beyond {FAIL_MM:.0f} mm: their worst joints, and the reach error of the "
                 f"finger that holds it (predicted - true root-to-tip distance, mm; - = estimated more curled):")
    for v, m in r["variants"].items():
        fl = m["failures"]
        top = sorted(fl["worst_joint"].items(), key=lambda kv: -kv[1])[:4]
        reach = " ".join(f"{n} {x['failing']:+.1f}" if x and x["failing"] is not None else f"{n} -"
                         for n, x in fl["reach_error_mm"].items())
        chain = "/".join("-" if x is None else f"{x:.1f}" for x in fl["finger_error_mm"] or [None])
        away = fl["away_from_camera"]
        aw = "-" if away["failing"] is None else f"{100 * away['failing']:.0f}%"
        aa = "-" if away["all"] is None else f"{100 * away['all']:.0f}%"
        lines.append(f"  {v:<12} {fl['frames']:5d} frames: " + ", ".join(f"{j} {100 * x:.0f}%" for j, x in top)
                     + f"; reach {reach}; that finger's error root/l1/l2/tip {chain} mm; "
                     f"pointing away from the camera {aw} (of all fingers {aa})")
    lines.append(f"  hidden joints (the depth at the true joint's pixel more than {HIDDEN_MM:.0f} mm in front of it): "
                 "their share, error visible / hidden; frames with every joint visible, of them within "
                 f"{FAIL_MM:.0f} mm; failing frames whose worst joint is hidden:")
    for v, m in r["variants"].items():
        lines.append(f"  {v:<12} {_occlusion_line(m['occlusion'])}")
    return "\n".join(lines)


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 of ``x`` (ties broken by order: the values are continuous)."""
    r = np.empty(len(x))
    r[np.argsort(x, kind="stable")] = np.arange(len(x))
    return r


def error_correlation(fit: dict, frame_error_mm: np.ndarray) -> dict:
    """Spearman's rank correlation, over the frames with a fit and a joint error, between each
    fit measure (``fit``: :func:`hhpe.pipeline.fit.summarise`) and the frame's mean joint error
    (``frame_error_mm`` (N,), NaN for no pose): how well the measure ranks frames as the labels do
    (a good fit is a high IoU and explained share, a low residual: negative, positive, negative
    correlations). ``frames``: how many; None for a measure with fewer than 3."""
    pf = fit["per_frame"]
    out: dict = {}
    for k in ("iou", "depth_residual_mm", "explained"):
        x = np.array([np.nan if v is None else v for v in pf[k]], dtype=np.float64)
        ok = np.isfinite(x) & np.isfinite(frame_error_mm)
        out["frames"] = int(ok.sum())
        out[k] = float(np.corrcoef(_ranks(x[ok]), _ranks(frame_error_mm[ok]))[0, 1]) if ok.sum() >= 3 else None
    return out


def without_per_frame(result: dict) -> dict:
    """A source's result (:func:`evaluate`) without the fits' per-frame lists (a copy; the
    summaries stay): what ``hhpe-eval --json`` writes unless asked for every frame."""
    def strip(fit: dict) -> dict:
        return {k: v for k, v in fit.items() if k != "per_frame"}

    out = {**result, "variants": {v: ({**m, "fit": strip(m["fit"])} if "fit" in m else m)
                                  for v, m in result["variants"].items()}}
    if "truth_fit" in result:
        out["truth_fit"] = strip(result["truth_fit"])
    return out


def pooled_fit(results: list[dict]) -> dict[str, dict]:
    """Each variant's fit over every frame of several sources' results (:func:`evaluate`), as
    :func:`hhpe.pipeline.fit.summarise` gives it for one (without ``per_frame``); the ground truth's
    as ``(truth)`` when every source has one."""
    from hhpe.pipeline.fit import Fit, summarise

    def fits(summaries: list[dict]) -> list[Fit]:
        keys = ("iou", "depth_residual_mm", "depth_residual_both_mm", "explained", "hand_scale")
        return [Fit(status, **{k: s["per_frame"][k][i] for k in keys})
                for s in summaries for i, status in enumerate(s["per_frame"]["status"])]

    out = {}
    for v in results[0]["variants"]:
        out[v] = summarise(fits([r["variants"][v]["fit"] for r in results if v in r["variants"]]))
    if all("truth_fit" in r for r in results):
        out["(truth)"] = summarise(fits([r["truth_fit"] for r in results]))
    for s in out.values():
        del s["per_frame"]
    return out


def fit_table(rows: list[tuple[str, dict]]) -> str:
    """A fit table, as printed: one (name, :func:`hhpe.pipeline.fit.summarise`) row each."""
    from hhpe.pipeline.fit import EXPLAINED_MM, RESIDUAL_CAP_MM

    lines = []

    def num(x, fmt, k=1.0):
        return "-" if x is None else format(k * x, fmt)

    lines.append(f"  fit to the observed depth in the hand's cube, means over the frames fitted (residual: median over "
                 f"the union, a pixel one side leaves empty counting {RESIDUAL_CAP_MM:.0f} mm; both: over the "
                 f"intersection; explained: observed pixels within {EXPLAINED_MM:.0f} mm of the model; scale: the "
                 "model hand's):")
    corr = any("error_correlation" in f for _, f in rows)
    if corr:
        lines.append("  rank correlation with the frame's mean joint error (Spearman, per frame): of the IoU, the "
                     "residual, the share explained")
    lines.append(f"  {'variant':<12} {'IoU':>6} {'resid mm':>8} {'both mm':>7} {'explained':>9} {'scale':>5} "
                 f"{'fitted':>6}  " + ("correlation        " if corr else "") + "no fit")
    for v, f in rows:
        no_fit = ", ".join(f"{k} {c}" for k, c in f["no_fit"].items() if c) or "-"
        c = f.get("error_correlation")
        rho = (" ".join(num(c[k], "+.2f") for k in ("iou", "depth_residual_mm", "explained")) if c
               else "-" if corr else "")
        lines.append(f"  {v:<12} {num(f['iou'], '.3f'):>6} {num(f['depth_residual_mm'], '.2f'):>8} "
                     f"{num(f['depth_residual_both_mm'], '.2f'):>7} {num(f['explained'], '.1f', 100):>8}% "
                     f"{num(f['hand_scale'], '.2f'):>5} {f['frames_fitted']:6d}  "
                     + (f"{rho:<19}" if corr else "") + no_fit)
    return "\n".join(lines)
