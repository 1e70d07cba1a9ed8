"""Overlay pictures: one depth frame with the estimated (and the true) skeleton, for people to look at.

The picture (BGR uint8, :func:`render_overlay`) is, left to right, the full depth frame and a
zoomed panel of the hand (the cube of ``zoom_mm`` around the hand, projected into the image and
upscaled to ``zoom_px`` square; the skeletons are drawn after scaling, so lines stay crisp), with
a band under both for one text line and the finger legend. The full frame sits at the picture's
origin: pixel (u, v) of the depth image is pixel (u, v) of the picture.

- Depth: a grey ramp over ``centre z ± depth_range_mm`` (near bright, far dark), farther depth in
  a dim ramp behind it (so the scene stays visible), nearer clipped to the near end, no
  measurement (0) black. The centre is the hand's (the estimate's ``centre_mm``, else the mean of
  the joints, else the truth's, else the nearest valid depths of the frame: :func:`nearest_centre_mm`).
- The estimate: thick bones, one colour per finger (:data:`FINGER_BGR`), joints as dots.
- The truth: thin white bones with a dark edge, drawn under the estimate: where they agree the
  estimate hides it, where they do not the white shows.
- Joints with a NaN coordinate (no hand, no pose, no label) and the bones touching them are skipped.

No torch; OpenCV and numpy only. Not on the stream's hot path (a few milliseconds a picture).
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import BONES, FINGER_NAMES, JOINT_FINGER
from hhpe.replay.errors import HhpeError


class OverlayError(HhpeError):
    """An overlay picture or its folder that cannot be written; names the path."""


#: BGR colour of each finger: 0 the wrist (and its joint), 1..5 thumb..pinky.
FINGER_BGR: tuple[tuple[int, int, int], ...] = (
    (200, 200, 200),   # wrist: light grey
    (40, 40, 255),     # thumb: red
    (0, 200, 255),     # index: amber
    (40, 220, 40),     # middle: green
    (255, 160, 0),     # ring: azure
    (220, 60, 220),    # pinky: magenta
)
TRUTH_BGR = (255, 255, 255)
EDGE_BGR = (0, 0, 0)
#: Outside the depth image (the zoom panel of a hand near the border).
OUTSIDE_BGR = (60, 30, 30)
STATUS_BGR = {"ok": (80, 220, 80), "degraded": (0, 200, 255), "no_hand": (60, 60, 255), "no_pose": (60, 60, 255)}

#: Side of the cube around the hand that the zoom panel shows, mm (the estimator's crop cube).
ZOOM_MM = 300.0
#: Depth shown in the bright ramp either side of the hand's centre, mm.
DEPTH_RANGE_MM = 150.0
#: Height of the text band under the panels, pixels.
BAND_PX = 30

_SHIFT = 4                      # sub-pixel bits of cv2's drawing calls
_ONE = 1 << _SHIFT
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_PARENT = np.array([b[0] for b in BONES])
_CHILD = np.array([b[1] for b in BONES])


def nearest_centre_mm(depth_mm: np.ndarray, intrinsics: Intrinsics, *, depth_range_mm: float = DEPTH_RANGE_MM
                      ) -> np.ndarray | None:
    """(3,) mm, camera frame: the middle of the frame's nearest valid depths (the pixels within
    ``depth_range_mm`` of the 1st percentile of the measured depths), where a hand held towards the
    camera is; None when nothing is measured."""
    v, u = np.nonzero(depth_mm)
    if v.size == 0:
        return None
    d = depth_mm[v, u].astype(np.float64)
    near = d <= np.percentile(d, 1) + depth_range_mm
    return intrinsics.backproject(np.array([u[near].mean(), v[near].mean(), np.median(d[near])]))


def colourise_depth(depth_mm: np.ndarray, intrinsics: Intrinsics, centre_z_mm: float, *,
                    depth_range_mm: float = DEPTH_RANGE_MM) -> np.ndarray:
    """(H, W, 3) uint8 BGR of ``depth_mm`` (H, W) mm: a grey ramp over ``centre_z_mm ±
    depth_range_mm`` (near bright, far dim), nearer clipped to the near end, farther fading on
    over the next 1.5 m, no measurement (0) black; shaded as a surface lit from the upper left
    (so fingers read as fingers, not as a flat silhouette), with dark edges where the depth
    jumps (one finger in front of another)."""
    d = depth_mm.astype(np.float32)
    valid = (d > 0).astype(np.float32)
    # Normalised smoothing: sensor noise off the shading, invalid pixels not mixed in.
    weight = cv2.GaussianBlur(valid, (5, 5), 1.2)
    z = np.where(weight > 1e-3, cv2.GaussianBlur(d, (5, 5), 1.2) / np.maximum(weight, 1e-3), 0.0)
    gx = cv2.Sobel(z, cv2.CV_32F, 1, 0, ksize=3) / 8.0          # mm per pixel
    gy = cv2.Sobel(z, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    pixel_mm = np.maximum(z, 1.0) / np.float32(0.5 * (intrinsics.fx + intrinsics.fy))
    sx, sy = gx / pixel_mm, gy / pixel_mm                       # dz/dx, dz/dy (mm per mm)
    # Lambert with the normal (sx, sy, -1) and a light towards the upper left, from the camera's side.
    light = np.array([-0.45, -0.55, -1.0], np.float32)
    light /= np.linalg.norm(light)
    # Normalised so that a surface facing the camera is 1.
    shade = (light[0] * sx + light[1] * sy - light[2]) / np.sqrt(sx * sx + sy * sy + 1.0) / -light[2]
    jump = np.maximum(np.abs(gx), np.abs(gy)) > np.maximum(12.0, 6.0 * pixel_mm)   # an occluding edge
    near_invalid = cv2.erode(valid, np.ones((3, 3), np.uint8)) < 1
    shade = np.where(near_invalid, 0.9, np.clip(shade, 0.0, 1.2))
    lo, hi = centre_z_mm - depth_range_mm, centre_z_mm + depth_range_mm
    t = np.clip((d - lo) / (hi - lo), 0.0, 1.0)
    ramp = np.where(d > hi, 70.0 - 45.0 * np.clip((d - hi) / 1500.0, 0.0, 1.0), 250.0 - 130.0 * t)
    # Full shading in the hand's range, a little behind it: the far scene's sensor noise stays quiet.
    strength = np.where(d > hi, 0.25, 0.7)
    grey = np.minimum(ramp * (1.0 - strength + strength * shade), 255.0)
    grey = np.where(jump & ~near_invalid, grey * 0.35, grey)
    grey = np.where(d > 0, grey, 0.0)
    out = np.empty(depth_mm.shape + (3,), np.uint8)
    out[..., 0] = np.clip(grey * 1.0, 0, 255)        # a slight blue tint keeps the white truth apart
    out[..., 1] = grey * 0.9
    out[..., 2] = grey * 0.8
    return out


def mean_error_mm(joints_mm: np.ndarray | None, truth_mm: np.ndarray | None) -> float | None:
    """Mean 3-D distance (mm) over the joints both have (neither NaN); None when there are none."""
    if joints_mm is None or truth_mm is None:
        return None
    e = np.linalg.norm(np.asarray(joints_mm, np.float64) - np.asarray(truth_mm, np.float64), axis=-1)
    e = e[np.isfinite(e)]
    return float(e.mean()) if e.size else None


def _fixed(uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates → cv2's fixed point (``shift=_SHIFT``); clamped so far-off points stay drawable."""
    return np.rint(np.clip(uv, -1e5, 1e5) * _ONE).astype(np.int64)


def _draw_skeleton(img: np.ndarray, uv: np.ndarray, *, bone_px: int, joint_px: int, truth: bool) -> None:
    """Bones and joints of ``uv`` (21, 2) pixel coordinates in ``img``; NaN rows are skipped."""
    ok = np.isfinite(uv).all(axis=1)
    p = _fixed(np.where(ok[:, None], uv, 0.0))
    for a, b in zip(_PARENT, _CHILD, strict=True):
        if not (ok[a] and ok[b]):
            continue
        pa, pb = (int(p[a, 0]), int(p[a, 1])), (int(p[b, 0]), int(p[b, 1]))
        if truth:
            cv2.line(img, pa, pb, EDGE_BGR, bone_px + 2, cv2.LINE_AA, _SHIFT)
            cv2.line(img, pa, pb, TRUTH_BGR, bone_px, cv2.LINE_AA, _SHIFT)
        else:
            cv2.line(img, pa, pb, FINGER_BGR[JOINT_FINGER[b]], bone_px, cv2.LINE_AA, _SHIFT)
    for j in np.flatnonzero(ok):
        c = (int(p[j, 0]), int(p[j, 1]))
        if truth:
            cv2.circle(img, c, joint_px * _ONE, EDGE_BGR, 3, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, c, joint_px * _ONE, TRUTH_BGR, 1, cv2.LINE_AA, _SHIFT)
        else:
            cv2.circle(img, c, (joint_px + 1) * _ONE, EDGE_BGR, -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, c, joint_px * _ONE, FINGER_BGR[JOINT_FINGER[j]], -1, cv2.LINE_AA, _SHIFT)


def joint_pixels(intrinsics: Intrinsics, points_mm: np.ndarray | None) -> np.ndarray | None:
    """(21, 2) u, v of ``points_mm``; NaN for points with a NaN coordinate or not in front of the camera."""
    if points_mm is None:
        return None
    uvz = intrinsics.project(np.asarray(points_mm, np.float64).reshape(-1, 3))
    bad = ~np.isfinite(uvz).all(axis=1) | (uvz[:, 2] <= 0)
    uvz[bad] = np.nan
    return uvz[:, :2]


def _text(img: np.ndarray, text: str, org: tuple[int, int], colour: tuple[int, int, int], scale: float = 0.5,
          *, backing: bool = False) -> int:
    """Draw ``text`` at ``org`` (its baseline's left end), on a black box when ``backing`` (over
    the image); returns the x just after it."""
    if backing:
        (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
        cv2.rectangle(img, (org[0] - 4, org[1] - th - 4), (org[0] + tw + 4, org[1] + base + 2), (0, 0, 0), -1)
    cv2.putText(img, text, org, _FONT, scale, colour, 1, cv2.LINE_AA)
    return org[0] + cv2.getTextSize(text, _FONT, scale, 1)[0][0]


def _zoom_box(intrinsics: Intrinsics, centre_mm: np.ndarray, uvs: list[np.ndarray], zoom_mm: float
              ) -> tuple[float, float, float]:
    """(u0, v0, side) px of the zoom panel's square: around the skeletons' joints (``uvs``, each
    (21, 2), NaN rows skipped) with 40 mm to spare, at least 100 mm and at most ``zoom_mm`` wide at
    the centre's depth; the ``zoom_mm`` cube around ``centre_mm`` when there are no joints."""
    f = max(intrinsics.fx, intrinsics.fy)
    z = float(centre_mm[2])
    pts = np.concatenate(uvs) if uvs else np.empty((0, 2))
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) >= 2:
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        side = float(np.clip((hi - lo).max() + 2 * f * 40.0 / z, f * 100.0 / z, f * zoom_mm / z))
        mid = (lo + hi) / 2
    else:
        side = f * zoom_mm / z
        mid = intrinsics.project(centre_mm)[:2]
    return float(mid[0] - side / 2), float(mid[1] - side / 2), side


def render_overlay(depth_mm: np.ndarray, intrinsics: Intrinsics, *, joints_mm: np.ndarray | None = None,
                   truth_mm: np.ndarray | None = None, centre_mm: np.ndarray | None = None, title: str = "",
                   status: str | None = None, error_mm: float | None = None, zoom_mm: float = ZOOM_MM,
                   zoom_px: int | None = None, depth_range_mm: float = DEPTH_RANGE_MM) -> np.ndarray:
    """The overlay picture of one frame: (H + BAND_PX, W + zoom_px, 3) uint8 BGR.

    ``depth_mm`` (H, W) mm (0: no measurement) with its ``intrinsics``; ``joints_mm`` the estimate
    and ``truth_mm`` the labels, (21, 3) mm camera frame (NaN rows skipped); ``centre_mm`` (3,) the
    estimate's hand centre (colour range and zoom; see the module docstring for the fallbacks).
    The text line is ``title``, ``status`` (ok / no_hand / no_pose / degraded) and ``error_mm``
    (default: the mean distance of the estimate to the truth, when both are there).
    ``zoom_px`` is the zoom panel's side (default H).
    """
    depth_mm = np.asarray(depth_mm)
    if depth_mm.ndim != 2 or depth_mm.shape != intrinsics.shape:
        raise ValueError(f"depth_mm has shape {depth_mm.shape}, its intrinsics say {intrinsics.shape}")
    h, w = depth_mm.shape
    zoom_px = h if zoom_px is None else int(zoom_px)
    est_uv, truth_uv = joint_pixels(intrinsics, joints_mm), joint_pixels(intrinsics, truth_mm)
    if error_mm is None:
        error_mm = mean_error_mm(joints_mm, truth_mm)

    centre = None
    for guess in (centre_mm, joints_mm, truth_mm):
        if guess is not None:
            g = np.asarray(guess, np.float64).reshape(-1, 3)
            g = g[np.isfinite(g).all(axis=1) & (g[:, 2] > 0)]
            if len(g):
                centre = g.mean(axis=0)
                break
    if centre is None:
        centre = nearest_centre_mm(depth_mm, intrinsics, depth_range_mm=depth_range_mm)

    colour = colourise_depth(depth_mm, intrinsics, centre[2] if centre is not None else 1000.0,
                             depth_range_mm=depth_range_mm)
    out = np.zeros((h + BAND_PX, w + zoom_px, 3), np.uint8)

    if centre is not None:
        u0, v0, side = _zoom_box(intrinsics, centre, [uv for uv in (est_uv, truth_uv) if uv is not None], zoom_mm)
        k = zoom_px / side
        m = np.array([[k, 0.0, -k * u0], [0.0, k, -k * v0]])
        out[:h, w:] = cv2.warpAffine(colour, m, (zoom_px, zoom_px), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=OUTSIDE_BGR)
        zoom = out[:h, w:]   # a view: drawing on it draws on the picture
        bone, joint = max(2, round(zoom_px / 110)), max(3, round(zoom_px / 80))
        for uv, truth in ((truth_uv, True), (est_uv, False)):
            if uv is not None:
                _draw_skeleton(zoom, (uv - (u0, v0)) * k, bone_px=max(1, bone // 2) if truth else bone,
                               joint_px=joint, truth=truth)
        f = max(intrinsics.fx, intrinsics.fy)
        _text(zoom, f"zoom x{k:.1f}: {side * centre[2] / f:.0f} mm wide at {centre[2]:.0f} mm", (8, 18),
              (220, 220, 220), 0.45, backing=True)
        corner = _fixed(np.array([[u0, v0], [u0 + side, v0 + side]]))
        cv2.rectangle(colour, tuple(map(int, corner[0])), tuple(map(int, corner[1])), (150, 150, 150), 1,
                      cv2.LINE_AA, _SHIFT)
    else:
        out[:h, w:] = OUTSIDE_BGR
        _text(out[:h, w:], "no depth: nothing to zoom on", (8, 18), (200, 200, 200), 0.45)

    # The full frame; drawn on after the zoom was cut out of it, so the zoom stays clean.
    for uv, truth in ((truth_uv, True), (est_uv, False)):
        if uv is not None:
            _draw_skeleton(colour, uv, bone_px=1 if truth else 2, joint_px=2, truth=truth)
    out[:h, :w] = colour

    # The band: title, status, error; then the legend.
    base = h + BAND_PX - 10
    x = _text(out, title, (8, base), (235, 235, 235)) + 14 if title else 8
    if status is not None:
        x = _text(out, status, (x, base), STATUS_BGR.get(status, (235, 235, 235))) + 14
    if error_mm is not None:
        x = _text(out, f"mean joint error {error_mm:.1f} mm", (x, base), (235, 235, 235)) + 14
    x = max(x, w + 8)
    for f, name in enumerate(FINGER_NAMES, start=1):
        cv2.line(out, (x, base - 4), (x + 16, base - 4), FINGER_BGR[f], 4, cv2.LINE_AA)
        x = _text(out, name, (x + 20, base), (235, 235, 235), 0.45) + 12
    if truth_uv is not None:
        cv2.line(out, (x, base - 4), (x + 16, base - 4), EDGE_BGR, 3)
        cv2.line(out, (x, base - 4), (x + 16, base - 4), TRUTH_BGR, 1)
        _text(out, "truth", (x + 20, base), (235, 235, 235), 0.45)
    return out


def frame_overlay(frame, estimate=None, *, title: str | None = None) -> np.ndarray:
    """:func:`render_overlay` of a :class:`~hhpe.replay.frame.Frame` with an estimator's
    ``Estimate`` (or None: the depth and the truth only); the truth is the frame's labels. The
    default title is the frame's source, index and the estimate's variant."""
    if title is None:
        title = f"{frame.source} frame {frame.index}" + (f"  {estimate.variant}" if estimate is not None else "")
    return render_overlay(frame.depth_mm, frame.intrinsics,
                          joints_mm=None if estimate is None else estimate.joints_mm,
                          truth_mm=frame.joints_mm,
                          centre_mm=None if estimate is None else estimate.centre_mm,
                          title=title, status=None if estimate is None else estimate.status)


#: BGR of the fit picture's classes (:func:`render_fit_overlay`).
FIT_BGR = {
    "explained": (60, 200, 60),     # observed hand, the model within EXPLAINED_MM of it: green
    "off": (0, 200, 255),           # observed hand and model, further apart: amber
    "unexplained": (60, 60, 240),   # observed hand, no model there: red
    "model_only": (240, 150, 40),   # model, no observed hand there: blue
}


def render_fit_overlay(maps, fit, intrinsics: Intrinsics, *, title: str = "", panel_px: int = 360) -> np.ndarray:
    """The picture of one frame's fit (:mod:`hhpe.pipeline.fit`): (panel_px + BAND_PX, 3 panel_px, 3)
    uint8 BGR, three views of the hand's cube window upscaled to ``panel_px`` square (nearest
    neighbour: one depth pixel is a block): the observed depth, the model's depth (the same grey
    ramp around the cube's centre), and the two compared: the observed hand green where the model
    explains it, amber where the model is there but further off, red where the model is not; blue
    where only the model is; the model's silhouette outlined in white. Under them ``title``, the
    fit's IoU, residuals and explained share, and the legend.

    ``maps``: the :class:`~hhpe.pipeline.fit.FitMaps` of that fit, ``fit`` its
    :class:`~hhpe.pipeline.fit.Fit`.
    """
    from hhpe.pipeline.fit import EXPLAINED_MM

    observed = maps.observed_mm
    model = np.where(np.isfinite(maps.model_mm), maps.model_mm, 0.0)
    obs_bgr = colourise_depth(observed, intrinsics, maps.centre_z_mm)
    model_bgr = colourise_depth(model, intrinsics, maps.centre_z_mm)
    o, m, res = maps.observed, maps.model, maps.residual_mm
    explained = o & (res <= EXPLAINED_MM)
    classes = (obs_bgr * 0.35).astype(np.uint8)
    classes[o & m & ~explained] = FIT_BGR["off"]
    classes[o & ~m & ~explained] = FIT_BGR["unexplained"]
    classes[explained] = FIT_BGR["explained"]
    classes[m & ~o] = FIT_BGR["model_only"]
    h, w = o.shape
    k = panel_px / max(h, w)
    size = (max(1, round(w * k)), max(1, round(h * k)))
    out = np.zeros((panel_px + BAND_PX, 3 * panel_px, 3), np.uint8)
    outline = cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
    contours, _ = cv2.findContours(outline, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    for i, (img, caption) in enumerate(((obs_bgr, "observed depth"), (model_bgr, "model (rendered estimate)"),
                                        (classes, "model against observation"))):
        panel = out[:size[1], i * panel_px: i * panel_px + size[0]]
        panel[...] = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST)
        if i > 0:
            cv2.drawContours(panel, contours, -1, (255, 255, 255), 1, cv2.LINE_AA)
        _text(panel, caption, (8, 18), (220, 220, 220), 0.45, backing=True)
    base = panel_px + BAND_PX - 10

    def num(x, fmt):
        return "-" if x is None else format(x, fmt)

    x = _text(out, title, (8, base), (235, 235, 235)) + 14 if title else 8
    x = _text(out, f"IoU {num(fit.iou, '.2f')}  residual {num(fit.depth_residual_mm, '.1f')} mm "
                   f"(both {num(fit.depth_residual_both_mm, '.1f')})  explained "
                   f"{num(None if fit.explained is None else 100 * fit.explained, '.0f')}%",
              (x, base), (235, 235, 235), 0.45) + 14
    for name, label in (("explained", f"within {EXPLAINED_MM:.0f} mm"), ("off", "further"),
                        ("unexplained", "no model"), ("model_only", "model only")):
        cv2.rectangle(out, (x, base - 9), (x + 12, base + 1), FIT_BGR[name], -1)
        x = _text(out, label, (x + 16, base), (235, 235, 235), 0.45) + 10
    return out


def slug(text: str) -> str:
    """A folder name for a source URI or a variant spec: runs of anything but letters, digits,
    ``.``, ``_`` and ``-`` become ``_`` (``synthetic:nyu-test?frames=3`` → ``synthetic_nyu-test_frames_3``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "_"


def overlay_dir(path: str | Path) -> Path:
    """``path`` as a folder for overlay pictures, created if need be; raises OverlayError when it cannot be."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OverlayError(f"{p}: cannot create the overlay folder ({e.strerror or e})") from None
    return p


def write_overlay(path: str | Path, image: np.ndarray) -> Path:
    """Write ``image`` (a BGR uint8 picture) as a PNG at ``path``, creating its folder; returns the
    path. Raises OverlayError naming the path when the folder or the file cannot be written."""
    p = Path(path)
    overlay_dir(p.parent)
    try:
        ok = cv2.imwrite(str(p), image)
    except cv2.error as e:
        raise OverlayError(f"{p}: cannot write the overlay picture ({str(e).strip().splitlines()[-1]})") from None
    if not ok:
        raise OverlayError(f"{p}: cannot write the overlay picture")
    return p
