"""numba twins of :mod:`hhpe.models.rotation` for the per-particle and per-pixel kernels.

The same conventions (``v' = R @ v``, quaternions (w, x, y, z) with w ≥ 0) and results as
``quat_to_matrix``, ``matrix_to_quat`` and ``kabsch`` there (tests/test_rotation_kernels.py checks
that they agree); scalar and allocation-free where the hot paths need it: the caller owns ``R``,
``q`` and ``t``. Called from other kernels (the PSO, forward kinematics, the renderer), and from
Python.
"""

from __future__ import annotations

import math

import numpy as np

from hhpe.models._numba import kernel


@kernel
def quat_to_matrix_nb(w, x, y, z, R):
    """The rotation matrix of quaternion (w, x, y, z) (normalised here; the identity for 0) into ``R`` (3, 3)."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n > 0.0:
        w, x, y, z = w / n, x / n, y / n, z / n
    else:
        w, x, y, z = 1.0, 0.0, 0.0, 0.0
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@kernel(inline="always")
def matrix_to_quat_nb(R, q):
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method), w ≥ 0, into ``q`` (4,)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        n = -n
    q[0], q[1], q[2], q[3] = w / n, x / n, y / n, z / n


@kernel(inline="always")
def kabsch_nb(model, observed, R, t):
    """Least-squares rigid fit ``R @ model_i + t ≈ observed_i`` of (P, 3) points, unweighted, into
    ``R`` (3, 3, proper: det +1) and ``t`` (3,)."""
    cm = np.zeros(3)
    co = np.zeros(3)
    n = model.shape[0]
    for p in range(n):
        for i in range(3):
            cm[i] += model[p, i] / n
            co[i] += observed[p, i] / n
    H = np.zeros((3, 3))
    for p in range(n):
        for i in range(3):
            for j in range(3):
                H[i, j] += (model[p, i] - cm[i]) * (observed[p, j] - co[j])
    U, _, Vt = np.linalg.svd(H)
    Rt = Vt.T @ U.T
    if np.linalg.det(Rt) < 0:
        for i in range(3):
            Vt[2, i] = -Vt[2, i]
        Rt = Vt.T @ U.T
    for i in range(3):
        t[i] = co[i]
        for j in range(3):
            R[i, j] = Rt[i, j]
            t[i] -= Rt[i, j] * cm[j]


@kernel(inline="always")
def rodrigues_nb(wx, wy, wz, M):
    """The rotation matrix exp([ω]×) of rotation vector ω = (wx, wy, wz) into ``M`` (3, 3); first
    order below 1e-12 rad."""
    th = math.sqrt(wx * wx + wy * wy + wz * wz)
    if th < 1e-12:
        M[0, 0], M[0, 1], M[0, 2] = 1.0, -wz, wy
        M[1, 0], M[1, 1], M[1, 2] = wz, 1.0, -wx
        M[2, 0], M[2, 1], M[2, 2] = -wy, wx, 1.0
        return
    kx, ky, kz = wx / th, wy / th, wz / th
    c, s = math.cos(th), math.sin(th)
    v = 1.0 - c
    M[0, 0], M[0, 1], M[0, 2] = c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s
    M[1, 0], M[1, 1], M[1, 2] = ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s
    M[2, 0], M[2, 1], M[2, 2] = kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v


__all__ = ["kabsch_nb", "matrix_to_quat_nb", "quat_to_matrix_nb", "rodrigues_nb"]
