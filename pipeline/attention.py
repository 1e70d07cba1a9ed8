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
def warp(src, src_index, A, pad, out):
    """Φ for a batch: ``out[k]`` (C, h, w) = bilinear samples of ``src[src_index[k]]`` (C, H, W)
    at the points Eq. 1 maps ``out``'s pixel centres to; outside the input → ``pad``.

    Matches ``torch.nn.functional.grid_sample(..., mode="bilinear", align_corners=False)`` with
    zero padding applied to ``src - pad``.
    """
    K, C, h, w = out.shape
    H, W = src.shape[2], src.shape[3]
    for k in range(K):
        s = src_index[k]
        a00, a01, a02 = A[k, 0, 0], A[k, 0, 1], A[k, 0, 2]
        a10, a11, a12 = A[k, 1, 0], A[k, 1, 1], A[k, 1, 2]
        for i in range(h):
            yo = (2.0 * i + 1.0) / h - 1.0
            for j in range(w):
                xo = (2.0 * j + 1.0) / w - 1.0
                xi = a00 * xo + a01 * yo + a02
                yi = a10 * xo + a11 * yo + a12
                px = ((xi + 1.0) * W - 1.0) * 0.5
                py = ((yi + 1.0) * H - 1.0) * 0.5
                x0 = int(math.floor(px))
                y0 = int(math.floor(py))
                fx = px - x0
                fy = py - y0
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
                    out[k, c, i, j] = acc + pad
