"""The spatial attention transform Φ of the paper (Sec. 4.1, Eq. 1–2), numba kernels.

Normalised coordinates (x, y) ∈ [-1, 1] over a map's width and height, pixel i of S at
``(2i + 1) / S - 1`` (torch's ``align_corners=False``). Φ_{θ, t, b} maps an output pixel
(x_o, y_o) of the attended map λ to the input map Λ at

    [x_i, y_i]ᵀ = b · [[cos θ, sin θ], [-sin θ, cos θ]] · [x_o, y_o]ᵀ + [t_x, t_y]ᵀ     (Eq. 1)

stored as the 2×3 matrix ``A = [[b cos θ, b sin θ, t_x], [-b sin θ, b cos θ, t_y]]`` (the
``theta`` of ``torch.nn.functional.affine_grid``). Points move the other way: a point p of the
input space is at ``M⁻¹ (p - t)`` in the attended space (``to_attention``), and ``from_attention``
is its exact inverse Φ̄; z is unchanged. θ is the in-plane angle of the wrist → middle-root
vector against upright (``in_plane_angle``): the attended map shows the hand upright.
"""

from __future__ import annotations

import math

import numpy as np

from hhpe.models._numba import kernel

#: The length of the finger-layer stages' kinematic context (:func:`kinematic_context`): the
#: anchor's z, then the five anchors' (x, y, z) in the crop's attended space.
CONTEXT = 1 + 5 * 3


def attention_matrix(theta: np.ndarray, t_xy: np.ndarray, b: np.ndarray | float) -> np.ndarray:
    """(..., 2, 3) Φ matrices for angles θ (...,), centres t (..., 2) and scales b."""
    theta = np.asarray(theta, dtype=np.float64)
    t = np.asarray(t_xy, dtype=np.float64)
    b = np.broadcast_to(np.asarray(b, dtype=np.float64), theta.shape)
    c, s = np.cos(theta) * b, np.sin(theta) * b
    A = np.empty((*theta.shape, 2, 3))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2] = c, s, t[..., 0]
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2] = -s, c, t[..., 1]
    return A


def in_plane_angle(wrist_xy: np.ndarray, middle_root_xy: np.ndarray) -> np.ndarray:
    """θ such that Φ_θ turns the wrist → middle-root vector upright ((0, -1) in y-down images)."""
    v = np.asarray(middle_root_xy, dtype=np.float64) - np.asarray(wrist_xy, dtype=np.float64)
    return np.arctan2(-v[..., 0], -v[..., 1])


def to_attention(A: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (..., K, 2 or 3) of the input space → the attended space of ``A`` (..., 2, 3)."""
    p = np.asarray(points, dtype=np.float64)
    M = A[..., :, :2]
    Minv = np.linalg.inv(M)
    out = p.copy()
    out[..., :2] = np.einsum("...ij,...kj->...ki", Minv, p[..., :2] - A[..., None, :, 2])
    return out


def from_attention(A: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Φ̄: points (..., K, 2 or 3) of the attended space of ``A`` → the input space."""
    p = np.asarray(points, dtype=np.float64)
    out = p.copy()
    out[..., :2] = np.einsum("...ij,...kj->...ki", A[..., :, :2], p[..., :2]) + A[..., None, :, 2]
    return out


@kernel
def _warp_plane(src, s, a00, a01, a02, a10, a11, a12, pad, out, k, c_offset):
    """``out[k, c_offset + c]`` = Φ of ``src[s, c]`` for every channel c (see :func:`warp`)."""
    C, H, W = src.shape[1], src.shape[2], src.shape[3]
    h, w = out.shape[2], out.shape[3]
    # input pixel coordinates as an affine map of the output's normalised coordinates
    sx, sy = W * 0.5, H * 0.5
    p00, p01, p02 = a00 * sx, a01 * sx, (a02 + 1.0) * sx - 0.5
    p10, p11, p12 = a10 * sy, a11 * sy, (a12 + 1.0) * sy - 0.5
    for i in range(h):
        yo = (2.0 * i + 1.0) / h - 1.0
        for j in range(w):
            xo = (2.0 * j + 1.0) / w - 1.0
            px = p00 * xo + p01 * yo + p02
            py = p10 * xo + p11 * yo + p12
            fx0 = math.floor(px)
            fy0 = math.floor(py)
            x0 = int(fx0)
            y0 = int(fy0)
            fx = px - fx0
            fy = py - fy0
            if x0 >= 0 and y0 >= 0 and x0 + 1 < W and y0 + 1 < H:   # all four taps inside: no pad
                w00 = (1.0 - fx) * (1.0 - fy)
                w01 = fx * (1.0 - fy)
                w10 = (1.0 - fx) * fy
                w11 = fx * fy
                for c in range(C):
                    out[k, c_offset + c, i, j] = (w00 * src[s, c, y0, x0] + w01 * src[s, c, y0, x0 + 1]
                                                  + w10 * src[s, c, y0 + 1, x0] + w11 * src[s, c, y0 + 1, x0 + 1])
                continue
            for c in range(C):
                acc = 0.0
                for dy in range(2):
                    yy = y0 + dy
                    wy = fy if dy == 1 else 1.0 - fy
                    if yy < 0 or yy >= H:
                        continue
                    for dx in range(2):
                        xx = x0 + dx
                        if xx < 0 or xx >= W:
                            continue
                        wx = fx if dx == 1 else 1.0 - fx
                        acc += wx * wy * (src[s, c, yy, xx] - pad)
                out[k, c_offset + c, i, j] = acc + pad


@kernel
def warp(src, src_index, A, pad, out):
    """Φ for a batch: ``out[k]`` (C, h, w) = bilinear samples of ``src[src_index[k]]`` (C, H, W)
    at the points Eq. 1 maps ``out``'s pixel centres to; outside the input → ``pad``.

    Matches ``torch.nn.functional.grid_sample(..., mode="bilinear", align_corners=False)`` with
    zero padding applied to ``src - pad``.
    """
    for k in range(out.shape[0]):
        _warp_plane(src, src_index[k], A[k, 0, 0], A[k, 0, 1], A[k, 0, 2], A[k, 1, 0], A[k, 1, 1], A[k, 1, 2],
                    pad, out, k, 0)


@kernel
def attend(src, theta, centres, b, pad, A, out, c_offset):
    """The run-time crops of a layer in one call: for each point k, ``A[k]`` = Φ_{θ, centres[k], b}
    (as :func:`attention_matrix`) and ``out[k, c_offset:c_offset + C]`` = Φ of ``src[0]`` (C, H, W)
    under it (as :func:`warp`). ``centres`` (K, 2+): the points' normalised xy."""
    c, s = math.cos(theta) * b, math.sin(theta) * b
    for k in range(centres.shape[0]):
        A[k, 0, 0], A[k, 0, 1], A[k, 0, 2] = c, s, centres[k, 0]
        A[k, 1, 0], A[k, 1, 1], A[k, 1, 2] = -s, c, centres[k, 1]
        _warp_plane(src, 0, c, s, centres[k, 0], -s, c, centres[k, 1], pad, out, k, c_offset)


@kernel
def _pool2(src, dst):
    for c in range(src.shape[1]):
        for i in range(dst.shape[2]):
            for j in range(dst.shape[3]):
                dst[0, c, i, j] = 0.25 * (src[0, c, 2 * i, 2 * j] + src[0, c, 2 * i, 2 * j + 1]
                                          + src[0, c, 2 * i + 1, 2 * j] + src[0, c, 2 * i + 1, 2 * j + 1])


@kernel
def pyramid(x, half, quarter):
    """The multi-resolution inputs: ``half`` (1, C, H/2, W/2) = 2×2 means of ``x`` (1, C, H, W),
    ``quarter`` = 2×2 means of ``half`` (torch's ``avg_pool2d`` twice, as in training)."""
    _pool2(x, half)
    _pool2(half, quarter)


@kernel
def from_attended(A, b, prev, res, out):
    """Joints from per-point residuals predicted in the attended spaces: ``out[k]`` xy = Φ̄_k of
    ``res[k]`` xy (as :func:`from_attention`), z = ``prev[k]`` z + b · ``res[k]`` z."""
    for k in range(out.shape[0]):
        rx, ry = res[k, 0], res[k, 1]
        out[k, 0] = A[k, 0, 0] * rx + A[k, 0, 1] * ry + A[k, 0, 2]
        out[k, 1] = A[k, 1, 0] * rx + A[k, 1, 1] * ry + A[k, 1, 2]
        out[k, 2] = prev[k, 2] + b * res[k, 2]


@kernel
def kinematic_context(A, b, anchors, out):
    """The finger-layer stages' kinematic context (``hhpe.models.nets.CONTEXT``), as training's
    ``kinematic_context``: for crop k (Φ at scale b in ``A[k]``, centred on ``anchors[k]``),
    ``out[k, 0]`` = its anchor's z, then for every anchor j the point in its attended space: xy
    through Φ⁻¹ (as :func:`to_attention`), z as (z_j − z_k) / b."""
    K = anchors.shape[0]
    for k in range(K):
        c, s = A[k, 0, 0], A[k, 0, 1]          # b cos θ, b sin θ: M = [[c, s], [-s, c]]
        det = c * c + s * s
        out[k, 0] = anchors[k, 2]
        for j in range(K):
            dx, dy = anchors[j, 0] - A[k, 0, 2], anchors[j, 1] - A[k, 1, 2]
            out[k, 1 + 3 * j] = (c * dx - s * dy) / det
            out[k, 2 + 3 * j] = (s * dx + c * dy) / det
            out[k, 3 + 3 * j] = (anchors[j, 2] - anchors[k, 2]) / b
