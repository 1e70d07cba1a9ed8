"""numba forward kinematics for the per-particle hot path (the PSO evaluates L(φ) per particle).

Same conventions and results as ``hhpe.models.hand.forward_kinematics`` (tested against it);
no allocation per call: the caller owns ``out``.
"""

from __future__ import annotations

import math

import numpy as np

from hhpe.models._numba import kernel
from hhpe.models.hand import DEFAULT_SHAPE, HandShape
from hhpe.models.rotation_kernels import quat_to_matrix_nb


@kernel
def _local_rotation(flex, abd, twist, L):
    # Rx(flex) @ Rz(abd) @ Ry(twist)
    cf, sf = math.cos(flex), math.sin(flex)
    ca, sa = math.cos(abd), math.sin(abd)
    ct, st = math.cos(twist), math.sin(twist)
    # Rz(abd) @ Ry(twist)
    m00, m01, m02 = ca * ct, -sa, ca * st
    m10, m11, m12 = sa * ct, ca, sa * st
    m20, m21, m22 = -st, 0.0, ct
    # Rx(flex) = [[1,0,0],[0,cf,-sf],[0,sf,cf]]
    L[0, 0], L[0, 1], L[0, 2] = m00, m01, m02
    L[1, 0], L[1, 1], L[1, 2] = cf * m10 - sf * m20, cf * m11 - sf * m21, cf * m12 - sf * m22
    L[2, 0], L[2, 1], L[2, 2] = sf * m10 + cf * m20, sf * m11 + cf * m21, sf * m12 + cf * m22


@kernel
def fk_batch(poses, palm, root_frames, bones, out):
    """L(φ) for ``poses`` (N, 52) into ``out`` (N, 21, 3), mm, camera frame.

    ``palm`` (6, 3), ``root_frames`` (5, 3, 3) and ``bones`` (3, 5) come from a ``HandShape``
    (``shape_arrays``).
    """
    R = np.empty((3, 3))
    F = np.empty((5, 3, 3))
    L = np.empty((3, 3))
    T = np.empty((3, 3))
    for n in range(poses.shape[0]):
        quat_to_matrix_nb(poses[n, 0], poses[n, 1], poses[n, 2], poses[n, 3], R)
        for p in range(6):
            for i in range(3):
                out[n, p, i] = (R[i, 0] * palm[p, 0] + R[i, 1] * palm[p, 1] + R[i, 2] * palm[p, 2]
                                + poses[n, 4 + i])
        for f in range(5):
            for i in range(3):
                for j in range(3):
                    F[f, i, j] = (R[i, 0] * root_frames[f, 0, j] + R[i, 1] * root_frames[f, 1, j]
                                  + R[i, 2] * root_frames[f, 2, j])
        for layer in range(1, 4):
            for f in range(5):
                k = 7 + 15 * (layer - 1) + 3 * f
                _local_rotation(poses[n, k], poses[n, k + 1], poses[n, k + 2], L)
                for i in range(3):
                    for j in range(3):
                        T[i, j] = F[f, i, 0] * L[0, j] + F[f, i, 1] * L[1, j] + F[f, i, 2] * L[2, j]
                for i in range(3):
                    for j in range(3):
                        F[f, i, j] = T[i, j]
                c = 5 * layer + f + 1
                p = c - 5
                for i in range(3):
                    out[n, c, i] = out[n, p, i] + F[f, i, 1] * bones[layer - 1, f]


def shape_arrays(shape: HandShape = DEFAULT_SHAPE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(palm (6, 3), root_frames (5, 3, 3), bones (3, 5)) of ``shape`` for the kernels."""
    return (np.ascontiguousarray(shape.palm), np.ascontiguousarray(shape.root_frames()),
            np.ascontiguousarray(shape.bones))


def forward_kinematics_nb(poses: np.ndarray, shape: HandShape = DEFAULT_SHAPE,
                          out: np.ndarray | None = None) -> np.ndarray:
    """Typed wrapper of ``fk_batch``: poses (N, 52) or (52,) → joints (N, 21, 3) or (21, 3)."""
    p = np.ascontiguousarray(poses, dtype=np.float64)
    single = p.ndim == 1
    p2 = p.reshape(-1, 52)
    if out is None:
        out = np.empty((p2.shape[0], 21, 3))
    fk_batch(p2, *shape_arrays(shape), out.reshape(-1, 21, 3))
    return out.reshape(21, 3) if single else out
