"""Hand localisation and the metric crop around it, as at run time (no ground truth).

1. The nearest blob: on a subsampled grid, the first depth bin (10 mm) with enough support
   inside the working range is the nearest surface; a flood fill over depth-continuous pixels
   within ``band_mm`` of it is the hand (with some forearm). A blob covering more than
   ``max_area_m2`` at its depth (a wall, a body) is no hand.
2. Its centre of mass, refined a few times as the mean of all valid pixels inside a metric cube
   around the current centre (the usual refinement of DeepPrior-style pipelines).
3. The crop: the cube (``cube_mm`` on a side, centred on the hand) projected into the image,
   resampled to ``size``×``size`` with depth normalised to [-1, 1] (``(d - z_c) / (cube/2)``;
   no depth or outside the cube → 1, the background).

Coordinates in the crop are normalised the same way as torch's ``align_corners=False``:
pixel i of S has centre ``(2i + 1) / S - 1``; a point at (u, v, z) is at
``((u - u_c) / s_u, (v - v_c) / s_v, (z - z_c) / r)`` with ``s = f · r / z_c`` and r half the cube.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hhpe.models._numba import kernel
from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import HhpeError


class DepthFrameError(HhpeError, ValueError):
    """A depth image the estimator cannot take: not a 2-D uint16 array (mm, 0 = no depth) of the
    size its intrinsics say."""


def check_depth(depth_mm: object, intrinsics: Intrinsics) -> None:
    """Refuse anything but a (height, width) native uint16 array, millimetres, 0 = no depth.

    Float images (NaN or inf for missing depth, metres or mm) are refused rather than guessed
    at: convert them first, e.g. ``np.nan_to_num(z_mm, nan=0, posinf=0, neginf=0).clip(0, 65535)
    .astype(np.uint16)``. Any uint16 value is valid (65535 is simply far away).

    Raises:
        DepthFrameError: naming the type, dtype or shape that was given.
    """
    if not isinstance(depth_mm, np.ndarray):
        raise DepthFrameError(f"depth_mm must be a numpy array (uint16, mm), got {type(depth_mm).__name__}")
    want = (intrinsics.height, intrinsics.width)
    if depth_mm.dtype != np.dtype(np.uint16):
        raise DepthFrameError(f"depth_mm must be uint16 millimetres (0 = no depth), got dtype {depth_mm.dtype.str!r}"
                              f" ({depth_mm.dtype}) of shape {depth_mm.shape}")
    if depth_mm.shape != want:
        raise DepthFrameError(f"depth_mm has shape {depth_mm.shape}; its intrinsics say (height, width) = {want}")


@dataclass(frozen=True)
class LocateConfig:
    """Hand localisation settings (mm, pixels)."""

    z_min_mm: float = 150.0
    z_max_mm: float = 1500.0
    band_mm: float = 200.0       # the blob: depth-continuous pixels this far behind the nearest
    com_band_mm: float = 120.0   # its centre: only pixels this far behind the nearest (not the arm)
    continuity_mm: float = 40.0
    step: int = 4
    min_support: int = 3         # subsampled pixels in the nearest bin to accept it
    min_pixels: int = 40         # subsampled pixels in the blob to call it a hand
    max_area_m2: float = 0.3     # a larger blob is a wall or a body, not a hand (hand + arm: < 0.15)
    cube_mm: float = 300.0
    refine_iters: int = 3


DEFAULT_LOCATE = LocateConfig()


@kernel
def _locate(depth, fx, fy, cx, cy, z_min, z_max, band, com_band, cont, step, min_support,
            min_pixels, cube_half, iters, mask, queue):
    """Centre (x, y, z) mm of the nearest blob, and the number of its grid pixels (0: none)."""
    H, W = depth.shape
    gh, gw = (H + step - 1) // step, (W + step - 1) // step
    nbins = int((z_max - z_min) / 10.0) + 1
    hist = np.zeros(nbins, dtype=np.int64)
    for gv in range(gh):
        for gu in range(gw):
            d = depth[gv * step, gu * step]
            if z_min <= d < z_max:
                hist[int((d - z_min) / 10.0)] += 1
    out = np.zeros(3)
    mask[:gh, :gw] = 0
    best_n = 0
    z_near = z_min
    # The nearest bin with support seeds flood fills over depth-continuous neighbours within the
    # band; when none of its blobs is big enough to be a hand (a speck of flying pixels, a
    # fingertip cut off by a depth jump), the next bin with support seeds again, its pixels not
    # yet filled: the nearest blob big enough to be a hand.
    b = 0
    while best_n < min_pixels:
        while b < nbins and hist[b] < min_support:
            b += 1
        if b >= nbins:
            break
        z_near = z_min + 10.0 * b
        z_far = z_near + band
        b += 1
        for gv in range(gh):
            for gu in range(gw):
                d = depth[gv * step, gu * step]
                if mask[gv, gu] or not (z_near <= d < z_near + 10.0):
                    continue
                head, tail = 0, 1
                queue[0, 0], queue[0, 1] = gv, gu
                mask[gv, gu] = 1
                n = 0
                m = 0
                sx = sy = sz = 0.0
                while head < tail:
                    v, u = queue[head, 0], queue[head, 1]
                    head += 1
                    dv = float(depth[v * step, u * step])
                    n += 1
                    if dv < z_near + com_band:
                        m += 1
                        sx += (u * step - cx) * dv / fx
                        sy += (v * step - cy) * dv / fy
                        sz += dv
                    for k in range(4):
                        nv, nu = v, u
                        if k == 0:
                            nv = v - 1
                        elif k == 1:
                            nv = v + 1
                        elif k == 2:
                            nu = u - 1
                        else:
                            nu = u + 1
                        if nv < 0 or nv >= gh or nu < 0 or nu >= gw or mask[nv, nu]:
                            continue
                        dn = float(depth[nv * step, nu * step])
                        if dn < z_near or dn >= z_far or abs(dn - dv) > cont:
                            continue
                        mask[nv, nu] = 1
                        queue[tail, 0], queue[tail, 1] = nv, nu
                        tail += 1
                if n > best_n:
                    best_n = n
                    out[0], out[1], out[2] = sx / m, sy / m, sz / m
    if best_n < min_pixels:
        return out, best_n
    # Refine: mean of the valid pixels inside the cube around the centre (every other pixel).
    for _ in range(iters):
        zc = out[2]
        if zc <= 0:
            break
        uc = out[0] / zc * fx + cx
        vc = out[1] / zc * fy + cy
        su = fx * cube_half / max(zc - cube_half, 1.0)
        sv = fy * cube_half / max(zc - cube_half, 1.0)
        u0, u1 = max(int(uc - su), 0), min(int(uc + su) + 1, W)
        v0, v1 = max(int(vc - sv), 0), min(int(vc + sv) + 1, H)
        n = 0
        sx = sy = sz = 0.0
        for v in range(v0, v1, 2):
            for u in range(u0, u1, 2):
                d = float(depth[v, u])
                if d <= 0 or abs(d - zc) > cube_half or d >= z_near + com_band:
                    continue
                x = (u - cx) * d / fx
                y = (v - cy) * d / fy
                if abs(x - out[0]) > cube_half or abs(y - out[1]) > cube_half:
                    continue
                n += 1
                sx += x
                sy += y
                sz += d
        if n == 0:
            break
        out[0], out[1], out[2] = sx / n, sy / n, sz / n
    return out, best_n


@kernel
def crop_cube(depth, fx, fy, cx, cy, centre, cube_half, out):
    """Resample the cube around ``centre`` (x, y, z mm) into ``out`` (S, S) float32, nearest
    neighbour, depth normalised to [-1, 1]; no depth or outside the cube → 1."""
    H, W = depth.shape
    S = out.shape[0]
    zc = centre[2]
    uc = centre[0] / zc * fx + cx
    vc = centre[1] / zc * fy + cy
    su = fx * cube_half / zc
    sv = fy * cube_half / zc
    for i in range(S):
        yn = (2.0 * i + 1.0) / S - 1.0
        v = int(np.floor(vc + sv * yn + 0.5))
        for j in range(S):
            xn = (2.0 * j + 1.0) / S - 1.0
            u = int(np.floor(uc + su * xn + 0.5))
            val = 1.0
            if 0 <= u < W and 0 <= v < H:
                d = float(depth[v, u])
                if d > 0:
                    t = (d - zc) / cube_half
                    if -1.0 <= t <= 1.0:
                        val = t
            out[i, j] = val


@dataclass(frozen=True)
class HandCrop:
    """Where the hand is and how the crop maps to the camera.

    ``centre_mm``: (3,) camera frame; ``image``: (S, S) float32 normalised depth;
    ``cube_mm``: side of the cube; intrinsics of the frame; ``fine``: the same cube at another
    (finer) resolution when asked for, else None.
    """

    centre_mm: np.ndarray
    image: np.ndarray
    cube_mm: float
    intrinsics: Intrinsics
    fine: np.ndarray | None = None

    def to_crop(self, joints_mm: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points → normalised crop coordinates."""
        return camera_to_crop(joints_mm, self.centre_mm, self.cube_mm, self.intrinsics)

    def to_camera(self, crop_xyz: np.ndarray) -> np.ndarray:
        """(..., 3) normalised crop coordinates → camera-frame points, mm."""
        return crop_to_camera(crop_xyz, self.centre_mm, self.cube_mm, self.intrinsics)


def _crop_box(centre_mm: np.ndarray, cube_mm: float, K: Intrinsics) -> tuple[float, float, float, float, float, float]:
    """Pixel centre (u_c, v_c), pixel half-sizes (s_u, s_v), depth z_c and half-side r of the cube."""
    c = np.asarray(centre_mm, dtype=np.float64)
    r, zc = cube_mm / 2.0, float(c[2])
    return K.fx * c[0] / zc + K.cx, K.fy * c[1] / zc + K.cy, K.fx * r / zc, K.fy * r / zc, zc, r


def camera_to_crop(points_mm: np.ndarray, centre_mm: np.ndarray, cube_mm: float, K: Intrinsics) -> np.ndarray:
    """Camera-frame points (..., 3) mm → crop coordinates (x_n, y_n, z_n) of the cube at ``centre_mm`` (3,)."""
    cu, cv, su, sv, zc, r = _crop_box(centre_mm, cube_mm, K)
    uvd = K.project(points_mm)
    return np.stack([(uvd[..., 0] - cu) / su, (uvd[..., 1] - cv) / sv, (uvd[..., 2] - zc) / r], axis=-1)


def crop_to_camera(crop_xyz: np.ndarray, centre_mm: np.ndarray, cube_mm: float, K: Intrinsics) -> np.ndarray:
    """Crop coordinates (..., 3) → camera-frame points, mm (exact inverse of camera_to_crop)."""
    q = np.asarray(crop_xyz, dtype=np.float64)
    cu, cv, su, sv, zc, r = _crop_box(centre_mm, cube_mm, K)
    return K.backproject(np.stack([cu + su * q[..., 0], cv + sv * q[..., 1], zc + r * q[..., 2]], axis=-1))


class HandLocator:
    """Finds the hand and crops it; owns its scratch buffers (one per thread)."""

    def __init__(self, config: LocateConfig = DEFAULT_LOCATE, size: int = 64) -> None:
        self.config = config
        self.size = size
        self._mask = np.zeros((1, 1), dtype=np.uint8)
        self._queue = np.zeros((1, 2), dtype=np.int64)

    def locate(self, depth_mm: np.ndarray, intrinsics: Intrinsics) -> np.ndarray | None:
        """Centre of the hand (3,) mm, camera frame, or None when there is no hand.

        Raises:
            DepthFrameError: ``depth_mm`` is not a uint16 image of the intrinsics' size (:func:`check_depth`).
        """
        check_depth(depth_mm, intrinsics)
        c = self.config
        H, W = depth_mm.shape
        gh, gw = (H + c.step - 1) // c.step, (W + c.step - 1) // c.step
        if self._mask.shape != (gh, gw):
            self._mask = np.zeros((gh, gw), dtype=np.uint8)
            self._queue = np.zeros((gh * gw, 2), dtype=np.int64)
        K = intrinsics
        centre, n = _locate(depth_mm, K.fx, K.fy, K.cx, K.cy, c.z_min_mm, c.z_max_mm, c.band_mm,
                            c.com_band_mm, c.continuity_mm, c.step, c.min_support, c.min_pixels, c.cube_mm / 2,
                            c.refine_iters, self._mask, self._queue)
        if n < c.min_pixels or not np.all(np.isfinite(centre)) or centre[2] <= 0:
            return None
        # The blob's area at its depth: every grid pixel covers (step · z / f)² mm².
        if n * (c.step * centre[2]) ** 2 / (K.fx * K.fy) > c.max_area_m2 * 1e6:
            return None
        return centre

    def crop(self, depth_mm: np.ndarray, intrinsics: Intrinsics, centre_mm: np.ndarray,
             out: np.ndarray | None = None, fine: np.ndarray | None = None) -> HandCrop:
        """The normalised cube crop around ``centre_mm`` (into ``out``, else a new ``size``² array);
        with ``fine`` (an (F, F) float32 array), the same cube also at F×F, as ``HandCrop.fine``."""
        if out is None:
            out = np.empty((self.size, self.size), dtype=np.float32)
        K = intrinsics
        c = np.asarray(centre_mm, dtype=np.float64)
        crop_cube(depth_mm, K.fx, K.fy, K.cx, K.cy, c, self.config.cube_mm / 2, out)
        if fine is not None:
            crop_cube(depth_mm, K.fx, K.fy, K.cx, K.cy, c, self.config.cube_mm / 2, fine)
        return HandCrop(c, out, self.config.cube_mm, K, fine)

    def __call__(self, depth_mm: np.ndarray, intrinsics: Intrinsics) -> HandCrop | None:
        centre = self.locate(depth_mm, intrinsics)
        return None if centre is None else self.crop(depth_mm, intrinsics, centre)
