"""The partial PSO of the paper (Sec. 6): between the layers of Hier_SA, a particle swarm over
that layer's pose parameters φl enforces the hand's kinematics and passes its optimum on.

Per layer l, from the CNN's joints of that layer:

- φl is inferred. Layer 0: the rigid palm model Kabsch-fitted to the six CNN joints (quaternion
  and wrist xyz). Layers 1-3: each finger's bone rotation (flexion, abduction; twist is fixed at
  0) from the CNN joint of layer l, the PSO joint of layer l-1 and the bone frame of l-2 → l-1.
- N particles are drawn from N(φl, Σ) (particle 0 is φl itself) and moved for G generations
  by the inertia-weight PSO of Shi and Eberhart (1998): ``v ← w v + c1 r1 (p_best - x) +
  c2 r2 (g_best - x)``, w falling linearly from ``inertia[0]`` to ``inertia[1]``, |v| ≤ 2σ.
  Angles are clipped to the anatomical limits; the palm rotation is a rotation vector ω about
  the fitted one (``R = R_fit · exp(ω)``), so the quaternion stays unit by construction.
- Energy ``E = P · Q`` (maximised; evaluated as log P + log Q):

  * P, the Gaussian prior ``exp(-½ Σ ((φ - φl)/σ)²)``, diagonal Σ: angles σ = range/6 (±3σ
    spans each valid range), palm rotation ``sigma_rot_rad``, wrist ``sigma_xyz_mm``.
  * Q = 1/(2J) Σ_j [B(S_lj) + D(S_lj)] over the layer's J joints placed by forward kinematics:

    - B, inside the hand silhouette, soft: ``soft(d/τ)`` with d the distance (mm at the hand's
      depth) from the joint's projection to the nearest silhouette pixel (a distance transform
      of the crop's in-cube pixels, sampled at the nearest crop pixel) and the Gaussian-like
      fall-off ``soft(e) = (1 + e²/16)^-8`` ≈ ``exp(-e²/2)`` (no exp per joint).
    - D, inside the depth range of the hand's main point cloud (its 2nd-98th percentile in
      the crop, widened by ``depth_margin_mm``), falling off with ``soft`` over
      ``depth_sigma_mm`` outside; times a soft "not in front of the observed surface" term:
      a joint more than ``front_margin_mm`` in front of the depth at its pixel falls off over
      ``front_sigma_mm``.

The optimum φl* replaces the layer's joints (forward kinematics with the hand model's bone
lengths, optionally scaled), and layer l+1 crops around them. Bad CNN output (NaN, collapsed,
far outliers) still gives a valid pose: a finger whose CNN joint is unusable starts from its
neutral angles; a palm that cannot be fitted raises :class:`NoValidPose`.

Everything per particle runs in numba (``nogil``), with buffers owned by :class:`PartialPSO`
(one per thread), particles stored parameter-major so the loops over them vectorise. The first
generation's normal draws are fixed per ``seed`` and layer, and the swarm's uniforms are a
counter-based hash of (seed, layer, generation, parameter, particle), so a frame's result
depends only on its input and the seed.
"""

from __future__ import annotations

import math
from collections import namedtuple
from dataclasses import dataclass

import cv2
import numpy as np

from hhpe.models._numba import kernel
from hhpe.models.hand import (
    DEFAULT_SHAPE,
    LAYER_JOINTS,
    LAYER_ROWS,
    N_JOINTS,
    POSE_DIM,
    POSE_LIMITS,
    HandShape,
    layer_slice,
)
from hhpe.models.hand_kernels import _local_rotation, shape_arrays
from hhpe.models.rotation import kabsch
from hhpe.models.rotation_kernels import kabsch_nb, matrix_to_quat_nb, quat_to_matrix_nb, rodrigues_nb
from hhpe.pipeline.segment import HandCrop
from hhpe.replay.errors import HhpeError


class NoValidPose(HhpeError):
    """The CNN's palm joints admit no hand pose (non-finite, collapsed, or outside the crop)."""


@dataclass(frozen=True)
class PSOConfig:
    """Settings of the partial PSO (defaults: the paper's N = 100, G = 5)."""

    particles: int = 100
    generations: int = 5
    sigma_rot_rad: float = 0.15
    sigma_xyz_mm: float = 10.0
    sigma_range_fraction: float = 1.0 / 6.0
    inertia: tuple[float, float] = (0.9, 0.4)
    c1: float = 2.0
    c2: float = 2.0
    silhouette_tau_mm: float = 6.0
    depth_margin_mm: float = 10.0
    depth_sigma_mm: float = 10.0
    front_margin_mm: float = 6.0
    front_sigma_mm: float = 8.0
    seed: int = 0
    # The terms of ours (the paper's Q looks at joints only): see the module docstring.
    data: bool = True
    data_points: int = 64
    data_tau_mm: float = 10.0
    data_sigma_mm: float = 5.0
    data_weight: float = 8.0
    data_finger_weight: float = 0.0
    surface: bool = False
    collision: bool = False
    collision_sigma_mm: float = 3.0
    collision_radius: float = 0.5
    temporal: bool = True
    temporal_sigma: float = 4.0

    def __post_init__(self) -> None:
        if self.particles < 1 or self.generations < 1:
            raise ValueError(f"PSO needs at least 1 particle and 1 generation, got N = {self.particles}, "
                             f"G = {self.generations}")
        if not self.data_finger_weight >= 0:
            raise ValueError(f"PSOConfig.data_finger_weight must be 0 or more, got {self.data_finger_weight}")
        if not 8 <= self.data_points <= 512:
            raise ValueError(f"PSOConfig.data_points must be in 8..512, got {self.data_points}")
        for name in ("sigma_rot_rad", "sigma_xyz_mm", "sigma_range_fraction", "silhouette_tau_mm",
                     "depth_sigma_mm", "front_sigma_mm", "data_tau_mm", "data_sigma_mm", "data_weight",
                     "collision_sigma_mm", "collision_radius", "temporal_sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PSOConfig.{name} must be positive, got {getattr(self, name)}")


DEFAULT_PSO = PSOConfig()

#: What the kernels know of the frame's crop, one record (a structured array of length 1; the
#: kernels read ``obs[0].name``): ``ax``, ``bx``, ``ay``, ``by`` camera → crop pixel (``px = ax·x/z
#: + bx``), ``zc``, ``r`` the cube's centre depth and half size (mm), ``z_lo``, ``z_hi`` the hand's
#: depth range widened by ``depth_margin_mm``, ``inv_tau_px`` 1/τ of the silhouette term (per
#: pixel), ``inv_depth_sigma``, ``front_margin_mm``, ``inv_front_sigma`` (1/mm), the intrinsics
#: ``fx``, ``fy``, ``cx``, ``cy`` and the crop's centre ``cu``, ``cv`` and half size ``su``, ``sv``
#: (pixels: crop coordinates ↔ camera), and ``n_pts`` the frame's data points.
OBS_DTYPE = np.dtype([(name, np.float64) for name in (
    "ax", "bx", "ay", "by", "zc", "r", "z_lo", "z_hi", "inv_tau_px", "depth_margin_mm", "inv_depth_sigma",
    "front_margin_mm", "inv_front_sigma", "fx", "fy", "cx", "cy", "cu", "cv", "su", "sv")] + [("n_pts", np.int64)])

#: The swarm's settings, one record: the ``seed`` of its draws, the inertia weight from ``w0`` to
#: ``w1`` over the generations, and the acceleration constants ``c1`` (own best), ``c2`` (swarm's).
SWARM_DTYPE = np.dtype([("seed", np.int64), ("w0", np.float64), ("w1", np.float64), ("c1", np.float64),
                        ("c2", np.float64)])

# The terms of ours, one float64 array ``Fit.terms``: the number of data points, the data
# term's truncation τ (mm) and weight (n_eff / 2σ², n_eff points' worth), the collision weight
# (1/σ²) and radius factor, the temporal prior's 1/σ factor, the surface term on (1) or off
# (0), and per layer whether a previous frame's φ is known (_T_PREV + layer).
_T_NPTS, _T_TAU, _T_WDATA, _T_WCOLL, _T_COLLR, _T_WTEMP, _T_SURF, _T_PREV, _T_WDATA_F = 0, 1, 2, 3, 4, 5, 6, 7, 11
_TERMS = 12

#: The arrays of those terms, passed to the kernels as one named tuple:
#: ``pts`` (M, 3) the frame's data points (camera mm), ``dfix`` (M,) each point's distance to the
#: part of the model fixed so far, ``fidx`` (5, M) / ``fcnt`` (5,) the points each finger's bone
#: of the current layer may explain, ``grid`` / ``gmeta`` the palm's distance grid (hand frame),
#: ``terms``, ``prev`` (5, 10) the previous frame's φ per layer (row 4: its palm's quaternion and
#: wrist), ``radii`` (4, 5) the fingers' radii at each layer's joint, and scratch: ``ends`` (5, 3, N)
#: the bones' ends per particle, ``acc`` / ``coll`` (N,) the data and collision sums, ``oldP`` (5, 3),
#: and the palm's data term's: ``palm32`` (12, N) float32 each particle's palm rotation (row-major)
#: and wrist, ``gidx`` (N,) int32 a point's voxel or a joint's crop pixel per particle, ``pj`` (6, 3, N)
#: the palm's joints per particle, ``sc`` (5, N) the joint scores' intermediates.
Fit = namedtuple("Fit", "pts dfix fidx fcnt grid gmeta terms prev radii ends acc coll oldP palm32 gidx pj sc")

#: The hand model the kernels place (:func:`hhpe.models.hand_kernels.shape_arrays`): ``palm`` (6, 3)
#: the layer-0 joints in the hand frame, ``root_frames`` (5, 3, 3) the fingers' root frames in it,
#: ``bones`` (3, 5) the bone lengths of layers 1-3 (mm).
Hand = namedtuple("Hand", "palm root_frames bones")

#: The chain fixed so far and its result: ``R0`` (3, 3), ``t0`` (3,) the palm's rotation and wrist
#: (camera mm); ``F`` (5, 3, 3), ``P`` (5, 3) each finger's frame and joint at the last layer
#: committed; ``joints`` (N_JOINTS, 3) camera mm, ``pose`` (POSE_DIM,), ``energy`` (4,) E of each
#: layer's optimum.
Chain = namedtuple("Chain", "R0 t0 F P joints pose energy")

#: The frame's crop as the energy sees it: ``obs`` (OBS_DTYPE, 1), ``bmap`` / ``front`` (S·S,) the
#: silhouette term and the depth a joint may not be in front of per crop pixel, ``centre`` (3,) the
#: crop's centre (camera mm).
Seen = namedtuple("Seen", "obs bmap front centre")

#: The swarm: ``cfg`` (SWARM_DTYPE, 1), ``bounds`` (4, 4, 10) per layer (lo, hi, σ, 1/σ) of its
#: parameters, ``Z`` (4, 10, N) the first generation's normal draws, particles ``X``, velocities
#: ``V``, personal bests ``PB`` (10, N) and their energies ``PBE`` (N,), scratch ``work`` (2, N)
#: (log E, Q) and ``vec`` (2, 10) (the prior's mean φ_l, the best φ_l).
Swarm = namedtuple("Swarm", "cfg bounds Z X V PB PBE work vec")

#: The first joint of each layer in the (N_JOINTS, 3) joints (a tuple the kernels index).
_FIRST_JOINT = tuple(j[0] for j in LAYER_JOINTS)
#: Where each layer's φ begins in the (POSE_DIM,) pose (a tuple the kernels index).
_FIRST_POSE = tuple(layer_slice(layer).start for layer in range(len(LAYER_JOINTS)))


# -- small numba helpers ------------------------------------------------------------------------

@kernel(inline="always")
def _hash_uniform(c):
    """A counter-based uniform in [0, 1): the lowbias32 integer hash of the uint32 ``c`` (branch
    free and in 32-bit arithmetic, so the swarm update vectorises, AVX2 having no 64-bit
    multiply; the same counter always gives the same number)."""
    # (numba widens a uint32 product to 64 bits: each step is cast back, which LLVM narrows again)
    x = np.uint32(c ^ (c >> np.uint32(16)))
    x = np.uint32(x * np.uint32(0x7FEB352D))
    x = np.uint32(x ^ (x >> np.uint32(15)))
    x = np.uint32(x * np.uint32(0x846CA68B))
    x = np.uint32(x ^ (x >> np.uint32(16)))
    return x * 2.3283064365386963e-10


@kernel(inline="always")
def _soft(e):
    """A Gaussian-like fall-off, ``(1 + e²/16)^-8`` ≈ ``exp(-e²/2)``: no exp per joint."""
    y = 1.0 + e * e * 0.0625
    y *= y
    y *= y
    y *= y
    return 1.0 / y


@kernel(inline="always")
def _scores(x, y, z, dz, w, n, seen, S, fit, Q):
    """``Q[:n] += w · (B + D)`` of one joint per particle at (``x``, ``y``, ``z - dz``)[:n] (each
    term in [0, 1]), the maps (flattened S×S) sampled at the nearest crop pixel. ``seen.bmap``: B
    per pixel; ``seen.front``: per pixel, the depth (mm) a joint may not be in front of (-inf off
    the hand). Three loops over the particles: the pixel and what needs no map (vectorised),
    the maps read at the pixel (a gather), the score (vectorised); ``fit.gidx`` and ``fit.sc``
    hold what passes between them. A joint behind the camera scores 0."""
    o = seen.obs[0]
    bmap, front, gi, sc = seen.bmap, seen.front, fit.gidx, fit.sc
    for s in range(n):
        zr = z[s] - dz
        zz = max(zr, 1.0)
        iz = 1.0 / zz
        px = o.ax * x[s] * iz + o.bx
        py = o.ay * y[s] * iz + o.by
        cx = min(max(px, 0.0), S - 1.0)
        cy = min(max(py, 0.0), S - 1.0)
        gi[s] = np.int32(cy + 0.5) * np.int32(S) + np.int32(cx + 0.5)
        # Outside the crop, B falls off further with the distance to it.
        sc[0, s] = _soft((abs(px - cx) + abs(py - cy)) * o.inv_tau_px)
        sc[1, s] = _soft(max(o.z_lo - zz, 0.0, zz - o.z_hi) * o.inv_depth_sigma)
        sc[2, s] = zz
        sc[3, s] = w if zr > 1.0 else 0.0
    for s in range(n):
        i = gi[s]
        sc[4, s] = bmap[i]
        sc[2, s] = front[i] - sc[2, s]
    for s in range(n):
        D = sc[1, s] * _soft(max(sc[2, s], 0.0) * o.inv_front_sigma)
        Q[s] += sc[3, s] * (sc[4, s] * sc[0, s] + D)


@kernel(inline="always")
def _sin(x):
    """sin for |x| ≤ 2 to 3e-8 (Taylor to x^13, branch free): only the energy uses it; the
    committed pose uses exact trigonometry. Every angle limit lies inside ±2 rad."""
    x2 = x * x
    return x * (1.0 + x2 * (-1.0 / 6 + x2 * (1.0 / 120 + x2 * (-1.0 / 5040 + x2 * (
        1.0 / 362880 + x2 * (-1.0 / 39916800 + x2 * (1.0 / 6227020800)))))))


@kernel(inline="always")
def _cos(x):
    """cos for |x| ≤ 2 to 2e-7 (Taylor to x^12)."""
    x2 = x * x
    return 1.0 + x2 * (-0.5 + x2 * (1.0 / 24 + x2 * (-1.0 / 720 + x2 * (1.0 / 40320 + x2 * (
        -1.0 / 3628800 + x2 * (1.0 / 479001600))))))


@kernel(inline="always")
def _palm_distance(x, y, z, grid, gmeta):
    """Distance (mm, at most ``tau``) from a hand-frame point to the palm volume's surface: the
    nearest voxel of the precomputed grid (``gmeta``: origin xyz, 1/voxel, mm per grid unit).
    The grid reaches ``tau`` beyond the volume on every side, so its border holds ``tau`` and a
    point outside it reads the nearest border voxel (branch free)."""
    ix = min(max(int((x - gmeta[0]) * gmeta[3] + 0.5), 0), grid.shape[0] - 1)
    iy = min(max(int((y - gmeta[1]) * gmeta[3] + 0.5), 0), grid.shape[1] - 1)
    iz = min(max(int((z - gmeta[2]) * gmeta[3] + 0.5), 0), grid.shape[2] - 1)
    return grid[ix, iy, iz] * gmeta[4]


@kernel(inline="always")
def _cone_distance(qx, qy, qz, ax, ay, az, vx, vy, vz, inv_l2, ra, rb):
    """|distance| (mm) from point q to the surface of the round cone from a along v (radius ra at
    a, rb at a + v), the radius interpolated at the axis point nearest q."""
    dx, dy, dz = qx - ax, qy - ay, qz - az
    t = min(max((dx * vx + dy * vy + dz * vz) * inv_l2, 0.0), 1.0)
    ex, ey, ez = dx - t * vx, dy - t * vy, dz - t * vz
    return abs(math.sqrt(ex * ex + ey * ey + ez * ez) - (ra + (rb - ra) * t))


@kernel(inline="always")
def _palm_data(n, fit):
    """The palm's data term of particles ``:n`` into ``fit.acc``: Σ over the data points of the
    squared distance to the palm at each particle's pose (``fit.palm32``), read from the palm's
    distance grid at the nearest voxel. Points outermost, particles innermost in float32, so
    the voxel's index vectorises (8 particles an instruction); the grid is read in a second,
    scalar loop (a gather; the grid's bytes are few enough to stay in the cache)."""
    T, gi, acc = fit.palm32, fit.gidx, fit.acc
    grid = fit.grid
    nx, ny, nz = grid.shape
    G = grid.reshape(nx * ny * nz)
    g0, g1, g2 = np.float32(fit.gmeta[0]), np.float32(fit.gmeta[1]), np.float32(fit.gmeta[2])
    inv, half, zero = np.float32(fit.gmeta[3]), np.float32(0.5), np.float32(0.0)
    mx, my, mz = np.float32(nx - 1), np.float32(ny - 1), np.float32(nz - 1)
    sy, sz = np.int32(ny), np.int32(nz)
    for k in range(int(fit.terms[_T_NPTS])):
        px, py, pz = np.float32(fit.pts[k, 0]), np.float32(fit.pts[k, 1]), np.float32(fit.pts[k, 2])
        for s in range(n):
            qx, qy, qz = px - T[9, s], py - T[10, s], pz - T[11, s]
            # Rᵀ q: the point in the particle's hand frame, then in voxels
            x = (T[0, s] * qx + T[3, s] * qy + T[6, s] * qz - g0) * inv + half
            y = (T[1, s] * qx + T[4, s] * qy + T[7, s] * qz - g1) * inv + half
            z = (T[2, s] * qx + T[5, s] * qy + T[8, s] * qz - g2) * inv + half
            ix = np.int32(min(max(x, zero), mx))
            iy = np.int32(min(max(y, zero), my))
            iz = np.int32(min(max(z, zero), mz))
            gi[s] = (ix * sy + iy) * sz + iz
        for s in range(n):
            u = np.int32(G[gi[s]])
            acc[s] += u * u
    unit2 = fit.gmeta[4] * fit.gmeta[4]
    for s in range(n):
        acc[s] *= unit2


@kernel
def _evaluate(layer, X, n, mu, inv_sigma, chain, hand, seen, fit, Q, E):
    """log E of particles ``X[:, :n]`` (parameter-major) into ``E[:n]``: log P + log Q (the
    paper's) + the data, collision and temporal terms of ``fit`` (see the module docstring), for
    the ``hand`` model on the ``chain`` fixed so far and the crop ``seen``.

    Layer 0: the palm rotated by ``R0 · exp(ω)`` (Rodrigues with series coefficients, exact to
    1e-9 for |ω| < 1) and moved by Δt; layers 1-3: each finger's bone from its parent joint
    ``P`` in its parent frame ``F``. Loops run over particles innermost (vectorised) where they
    can: the joints' scores (:func:`_scores`) and the palm's data term (:func:`_palm_data`); the
    fingers' data term loops over the points of each particle."""
    R0, t0, F, P = chain.R0, chain.t0, chain.F, chain.P
    palm, bones = hand.palm, hand.bones
    S = int(math.sqrt(seen.bmap.shape[0]) + 0.5)
    terms, acc, coll = fit.terms, fit.acc, fit.coll
    n_pts = int(terms[_T_NPTS])
    tau = terms[_T_TAU]
    tau2 = tau * tau
    w_data = terms[_T_WDATA if layer == 0 else _T_WDATA_F] / max(n_pts, 1)
    surf = terms[_T_SURF]
    for s in range(n):
        Q[s] = 0.0
        acc[s] = 0.0
        coll[s] = 0.0
    pj = fit.pj
    if layer == 0:
        for s in range(n):
            wx, wy, wz = X[0, s], X[1, s], X[2, s]
            t2 = wx * wx + wy * wy + wz * wz
            A = 1.0 + t2 * (-1.0 / 6 + t2 * (1.0 / 120 + t2 * (-1.0 / 5040 + t2 * (1.0 / 362880))))
            Bc = 0.5 + t2 * (-1.0 / 24 + t2 * (1.0 / 720 + t2 * (-1.0 / 40320 + t2 * (1.0 / 3628800))))
            d = 1.0 - Bc * t2
            # M = exp([ω]×) = (1 - Bc θ²) I + A [ω]× + Bc ω ωᵀ
            m00, m01, m02 = d + Bc * wx * wx, -A * wz + Bc * wx * wy, A * wy + Bc * wx * wz
            m10, m11, m12 = A * wz + Bc * wy * wx, d + Bc * wy * wy, -A * wx + Bc * wy * wz
            m20, m21, m22 = -A * wy + Bc * wz * wx, A * wx + Bc * wz * wy, d + Bc * wz * wz
            t00 = R0[0, 0] * m00 + R0[0, 1] * m10 + R0[0, 2] * m20
            t01 = R0[0, 0] * m01 + R0[0, 1] * m11 + R0[0, 2] * m21
            t02 = R0[0, 0] * m02 + R0[0, 1] * m12 + R0[0, 2] * m22
            t10 = R0[1, 0] * m00 + R0[1, 1] * m10 + R0[1, 2] * m20
            t11 = R0[1, 0] * m01 + R0[1, 1] * m11 + R0[1, 2] * m21
            t12 = R0[1, 0] * m02 + R0[1, 1] * m12 + R0[1, 2] * m22
            t20 = R0[2, 0] * m00 + R0[2, 1] * m10 + R0[2, 2] * m20
            t21 = R0[2, 0] * m01 + R0[2, 1] * m11 + R0[2, 2] * m21
            t22 = R0[2, 0] * m02 + R0[2, 1] * m12 + R0[2, 2] * m22
            ox, oy, oz = t0[0] + X[3, s], t0[1] + X[4, s], t0[2] + X[5, s]
            for p in range(6):
                a0, a1, a2 = palm[p, 0], palm[p, 1], palm[p, 2]
                pj[p, 0, s] = t00 * a0 + t01 * a1 + t02 * a2 + ox
                pj[p, 1, s] = t10 * a0 + t11 * a1 + t12 * a2 + oy
                pj[p, 2, s] = t20 * a0 + t21 * a1 + t22 * a2 + oz
            T = fit.palm32
            T[0, s], T[1, s], T[2, s], T[3, s], T[4, s], T[5, s] = t00, t01, t02, t10, t11, t12
            T[6, s], T[7, s], T[8, s], T[9, s], T[10, s], T[11, s] = t20, t21, t22, ox, oy, oz
        for p in range(6):
            _scores(pj[p, 0], pj[p, 1], pj[p, 2], 0.0, 1.0 / 12.0, n, seen, S, fit, Q)
        if w_data > 0.0:
            _palm_data(n, fit)
    else:
        radii, ends = fit.radii, fit.ends
        for f in range(5):
            b = bones[layer - 1, f]
            ra, rb = radii[layer - 1, f], radii[layer, f]
            f00, f01, f02 = F[f, 0, 0] * b, F[f, 0, 1] * b, F[f, 0, 2] * b
            f10, f11, f12 = F[f, 1, 0] * b, F[f, 1, 1] * b, F[f, 1, 2] * b
            f20, f21, f22 = F[f, 2, 0] * b, F[f, 2, 1] * b, F[f, 2, 2] * b
            p0, p1, p2 = P[f, 0], P[f, 1], P[f, 2]
            for s in range(n):
                fl, ab = X[2 * f, s], X[2 * f + 1, s]
                ca, sa, cf, sf = _cos(ab), _sin(ab), _cos(fl), _sin(fl)
                # Column 1 of Rx(flex) @ Rz(abd): the bone's direction in its parent frame.
                d0, d1, d2 = -sa, cf * ca, sf * ca
                ex = p0 + f00 * d0 + f01 * d1 + f02 * d2
                ey = p1 + f10 * d0 + f11 * d1 + f12 * d2
                ez = p2 + f20 * d0 + f21 * d1 + f22 * d2
                ends[f, 0, s], ends[f, 1, s], ends[f, 2, s] = ex, ey, ez
            # The paper's: the joint (on the bone's axis). With the surface term: the joint and
            # the bone's middle, each on the surface facing the camera.
            if surf == 0.0:
                _scores(ends[f, 0], ends[f, 1], ends[f, 2], 0.0, 0.1, n, seen, S, fit, Q)
            else:
                _scores(ends[f, 0], ends[f, 1], ends[f, 2], rb, 0.05, n, seen, S, fit, Q)
                for s in range(n):
                    pj[0, 0, s] = 0.5 * (p0 + ends[f, 0, s])
                    pj[0, 1, s] = 0.5 * (p1 + ends[f, 1, s])
                    pj[0, 2, s] = 0.5 * (p2 + ends[f, 2, s])
                _scores(pj[0, 0], pj[0, 1], pj[0, 2], 0.5 * (ra + rb), 0.05, n, seen, S, fit, Q)
            cnt = fit.fcnt[f]
            if w_data > 0.0 and cnt > 0:
                inv_l2 = 1.0 / (b * b)
                for s in range(n):
                    vx, vy, vz = ends[f, 0, s] - p0, ends[f, 1, s] - p1, ends[f, 2, s] - p2
                    a = 0.0
                    for k in range(cnt):
                        i = fit.fidx[f, k]
                        dk = min(_cone_distance(fit.pts[i, 0], fit.pts[i, 1], fit.pts[i, 2], p0, p1, p2,
                                                vx, vy, vz, inv_l2, ra, rb), fit.dfix[i])
                        a += min(dk * dk, tau2)
                    acc[s] += a * (n_pts / cnt)   # a bone's points count as its mean (× the weight)
        w_coll = terms[_T_WCOLL]
        if w_coll > 0.0:
            # Neighbouring fingers of this layer must not pass through each other: their bones,
            # sampled at 1/3, 2/3 and the end (the roots sit side by side by construction).
            for f in range(1, 4):
                g = f + 1
                rr = terms[_T_COLLR] * 0.5 * (radii[layer - 1, f] + radii[layer, f] + radii[layer - 1, g]
                                              + radii[layer, g])
                for s in range(n):
                    m = 1e30
                    for i in range(1, 4):
                        u = i / 3.0
                        ax = P[f, 0] + u * (ends[f, 0, s] - P[f, 0])
                        ay = P[f, 1] + u * (ends[f, 1, s] - P[f, 1])
                        az = P[f, 2] + u * (ends[f, 2, s] - P[f, 2])
                        for j in range(1, 4):
                            v = j / 3.0
                            dx = ax - (P[g, 0] + v * (ends[g, 0, s] - P[g, 0]))
                            dy = ay - (P[g, 1] + v * (ends[g, 1, s] - P[g, 1]))
                            dz = az - (P[g, 2] + v * (ends[g, 2, s] - P[g, 2]))
                            m = min(m, dx * dx + dy * dy + dz * dz)
                    pen = max(rr - math.sqrt(m), 0.0)
                    coll[s] += w_coll * pen * pen
    for s in range(n):
        E[s] = 0.0
    for k in range(mu.shape[0]):
        m, w = mu[k], inv_sigma[k]
        for s in range(n):
            e = (X[k, s] - m) * w
            E[s] -= 0.5 * e * e
    if terms[_T_PREV + layer] > 0.0:
        wt = terms[_T_WTEMP]
        for k in range(mu.shape[0]):
            m, w = fit.prev[layer, k], inv_sigma[k] * wt
            for s in range(n):
                e = (X[k, s] - m) * w
                E[s] -= 0.5 * e * e
    for s in range(n):
        E[s] += math.log(max(Q[s], 1e-300)) - w_data * acc[s] - coll[s]


@kernel
def _swarm(layer, mu, sigma, inv_sigma, lo, hi, generations, swarm, chain, hand, seen, fit, best):
    """Maximise E = P·Q over φ_layer (``mu.shape[0]`` parameters) with the N particles of
    ``swarm``; the optimum goes to ``best``; returns log E of it. ``swarm.Z[layer]`` (10, N),
    standard normal draws (fixed per seed and layer), place the first generation."""
    X, V, PB, PBE, Z = swarm.X, swarm.V, swarm.PB, swarm.PBE, swarm.Z[layer]
    E, Q = swarm.work[0], swarm.work[1]
    cfg = swarm.cfg[0]
    D = mu.shape[0]
    N = X.shape[1]
    w0, w1, c1, c2 = cfg.w0, cfg.w1, cfg.c1, cfg.c2
    key = (cfg.seed * 0x2545F491 + layer * 0x9E3779B9) & 0xFFFFFFFF
    for k in range(D):
        m, sg, a, b = mu[k], sigma[k], lo[k], hi[k]
        for s in range(N):
            X[k, s] = min(max(m + sg * Z[k, s], a), b)
            V[k, s] = 0.0
        X[k, 0] = m  # particle 0 is the CNN's φl itself
    _evaluate(layer, X, N, mu, inv_sigma, chain, hand, seen, fit, Q, E)
    g_best, g_idx = -np.inf, 0
    for s in range(N):
        PBE[s] = E[s]
        if E[s] > g_best:
            g_best, g_idx = E[s], s
    for k in range(D):
        for s in range(N):
            PB[k, s] = X[k, s]
        best[k] = X[k, g_idx]
    for g in range(1, generations):
        w = w0 + (w1 - w0) * (g - 1) / max(generations - 2, 1)
        for k in range(D):
            vmax, a, b, bk = 2.0 * sigma[k], lo[k], hi[k], best[k]
            # The counters' low 32 bits: (k1 + s) mod 2³².
            k1 = np.uint32(((key ^ ((g * 64 + 2 * k) * 0x01000193)) * 0x10000) & 0xFFFFFFFF)
            k2 = np.uint32(((key ^ ((g * 64 + 2 * k + 1) * 0x01000193)) * 0x10000) & 0xFFFFFFFF)
            for s in range(N):
                x = X[k, s]
                u = np.uint32(s)
                v = (w * V[k, s] + c1 * _hash_uniform(np.uint32(k1 + u)) * (PB[k, s] - x)
                     + c2 * _hash_uniform(np.uint32(k2 + u)) * (bk - x))
                v = min(max(v, -vmax), vmax)
                xn = x + v
                hit = (xn < a) | (xn > b)
                X[k, s] = min(max(xn, a), b)
                V[k, s] = 0.0 if hit else v
        _evaluate(layer, X, N, mu, inv_sigma, chain, hand, seen, fit, Q, E)
        for s in range(N):
            if E[s] > PBE[s]:
                PBE[s] = E[s]
                for k in range(D):
                    PB[k, s] = X[k, s]
                if E[s] > g_best:
                    g_best, g_idx = E[s], s
        for k in range(D):
            best[k] = PB[k, g_idx]
    return g_best


@kernel(inline="always")
def _finger_prior(layer, joints, F, P, lo, hi, mu):
    """φ_layer (10,) from the CNN's five joints of ``layer``; a finger whose joint is unusable
    (non-finite or on top of its parent) gets 0 clipped into its range (a straight finger)."""
    for f in range(5):
        dx, dy, dz = joints[f, 0] - P[f, 0], joints[f, 1] - P[f, 1], joints[f, 2] - P[f, 2]
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        k = 2 * f
        flex = abd = np.nan
        if n > 1e-3 and np.isfinite(n):  # also rejects NaN
            dx, dy, dz = dx / n, dy / n, dz / n
            v0 = F[f, 0, 0] * dx + F[f, 1, 0] * dy + F[f, 2, 0] * dz
            v1 = F[f, 0, 1] * dx + F[f, 1, 1] * dy + F[f, 2, 1] * dz
            v2 = F[f, 0, 2] * dx + F[f, 1, 2] * dy + F[f, 2, 2] * dz
            abd = math.asin(min(max(-v0, -1.0), 1.0))
            flex = math.atan2(v2, v1)
        if not (np.isfinite(flex) and np.isfinite(abd)):
            flex = abd = 0.0
        mu[k] = min(max(flex, lo[k]), hi[k])
        mu[k + 1] = min(max(abd, lo[k + 1]), hi[k + 1])


@kernel
def _commit(layer, x, chain, hand):
    """Fix φ_layer = ``x``: update the chain (R0/t0 or F, P), write its joints and pose entries."""
    R0, t0, F, P, out_joints, pose = chain.R0, chain.t0, chain.F, chain.P, chain.joints, chain.pose
    palm, root_frames, bones = hand.palm, hand.root_frames, hand.bones
    M = np.empty((3, 3))
    T = np.empty((3, 3))
    L = np.empty((3, 3))
    if layer == 0:
        rodrigues_nb(x[0], x[1], x[2], M)
        for i in range(3):
            for j in range(3):
                T[i, j] = R0[i, 0] * M[0, j] + R0[i, 1] * M[1, j] + R0[i, 2] * M[2, j]
        for i in range(3):
            t0[i] += x[3 + i]
            for j in range(3):
                R0[i, j] = T[i, j]
        # Re-orthonormalise through the quaternion, so pose and chain agree exactly.
        matrix_to_quat_nb(R0, pose[0:4])
        quat_to_matrix_nb(pose[0], pose[1], pose[2], pose[3], R0)
        for i in range(3):
            pose[4 + i] = t0[i]
        for p in range(6):
            for i in range(3):
                out_joints[p, i] = R0[i, 0] * palm[p, 0] + R0[i, 1] * palm[p, 1] + R0[i, 2] * palm[p, 2] + t0[i]
        for f in range(5):
            for i in range(3):
                P[f, i] = out_joints[f + 1, i]
                for j in range(3):
                    F[f, i, j] = (R0[i, 0] * root_frames[f, 0, j] + R0[i, 1] * root_frames[f, 1, j]
                                  + R0[i, 2] * root_frames[f, 2, j])
        return
    for f in range(5):
        base = _FIRST_POSE[layer] + 3 * f
        pose[base], pose[base + 1], pose[base + 2] = x[2 * f], x[2 * f + 1], 0.0
        _local_rotation(x[2 * f], x[2 * f + 1], 0.0, L)
        for i in range(3):
            for j in range(3):
                T[i, j] = F[f, i, 0] * L[0, j] + F[f, i, 1] * L[1, j] + F[f, i, 2] * L[2, j]
        b = bones[layer - 1, f]
        for i in range(3):
            for j in range(3):
                F[f, i, j] = T[i, j]
            P[f, i] = P[f, i] + b * F[f, i, 1]
            out_joints[_FIRST_JOINT[layer] + f, i] = P[f, i]


@kernel
def _sync(layer, pose, chain, hand, x):
    """The chain of layers 0..``layer`` made that of ``pose`` (e.g. a whole-hand fit's): R0, t0,
    the joints, and each finger's frame and joint at ``layer``. ``chain`` and ``hand`` as plain
    tuples (see :func:`run_layer`)."""
    chain, hand = Chain(*chain), Hand(*hand)
    quat_to_matrix_nb(pose[0], pose[1], pose[2], pose[3], chain.R0)
    for i in range(3):
        chain.t0[i] = pose[4 + i]
    # One call site, its layer an int64 (a literal 0 would be a second specialisation of
    # _commit: seconds more of a first run's compiling).
    for l in range(layer + 1):
        for f in range(5):
            x[2 * f] = 0.0 if l == 0 else pose[_FIRST_POSE[l] + 3 * f]
            x[2 * f + 1] = 0.0 if l == 0 else pose[_FIRST_POSE[l] + 3 * f + 1]
        _commit(l, x, chain, hand)


# Status codes of run_layer.
OK, NON_FINITE, COLLAPSED, OUTSIDE = 0, 1, 2, 3
STATUS_TEXT = {NON_FINITE: "layer-0 joints are not finite", COLLAPSED: "layer-0 joints collapsed",
               OUTSIDE: "the fitted palm lies outside the hand's crop"}


@kernel
def run_layer(layer, cnn_in, mode, generations, hand, chain, seen, swarm, fit, out_crop):
    """One layer of the partial PSO on the ``hand`` model: φ_layer from the CNN's joints
    ``cnn_in`` (camera mm in mode 0, crop coordinates of ``seen`` in mode 2) or held at
    ``swarm.vec[0]`` (mode 1), searched for ``generations`` (0: none), committed to the
    ``chain``; the layer's joints also go to ``out_crop`` in crop coordinates. Returns a status
    code (OK, or why layer 0 admits no palm).

    ``hand``, ``chain``, ``seen``, ``swarm`` and ``fit`` may come as plain tuples of their fields
    (what :class:`PartialPSO` passes: numba types a tuple of arrays in C, a namedtuple in Python,
    some µs a call) and are named here."""
    hand, chain, seen, swarm, fit = Hand(*hand), Chain(*chain), Seen(*seen), Swarm(*swarm), Fit(*fit)
    o = seen.obs[0]
    n_in = cnn_in.shape[0]
    cnn = np.empty((n_in, 3))
    for p in range(n_in):
        if mode == 2:
            z = o.zc + o.r * cnn_in[p, 2]
            cnn[p, 0] = (o.cu + o.su * cnn_in[p, 0] - o.cx) * z / o.fx
            cnn[p, 1] = (o.cv + o.sv * cnn_in[p, 1] - o.cy) * z / o.fy
            cnn[p, 2] = z
        else:
            for i in range(3):
                cnn[p, i] = cnn_in[p, i]
    status = _run_layer(layer, cnn, mode, generations, hand, chain, seen, swarm, fit)
    if status == OK:
        first = _FIRST_JOINT[layer]
        joints = chain.joints
        for p in range(out_crop.shape[0]):
            x, y, z = joints[first + p, 0], joints[first + p, 1], joints[first + p, 2]
            out_crop[p, 0] = (o.fx * x / z + o.cx - o.cu) / o.su
            out_crop[p, 1] = (o.fy * y / z + o.cy - o.cv) / o.sv
            out_crop[p, 2] = (z - o.zc) / o.r
    return status


@kernel
def _run_layer(layer, cnn, mode, generations, hand, chain, seen, swarm, fit):
    R0, t0, F, P, palm, bones, bounds = chain.R0, chain.t0, chain.F, chain.P, hand.palm, hand.bones, swarm.bounds
    mu, best = swarm.vec[0], swarm.vec[1]
    D = 6 if layer == 0 else 10
    lo, hi, sigma, inv_sigma = bounds[layer, 0, :D], bounds[layer, 1, :D], bounds[layer, 2, :D], bounds[layer, 3, :D]
    if layer == 0:
        cx = cy = cz = 0.0
        for p in range(6):
            for i in range(3):
                if not np.isfinite(cnn[p, i]):
                    return NON_FINITE
            cx += cnn[p, 0] / 6
            cy += cnn[p, 1] / 6
            cz += cnn[p, 2] / 6
        spread = 0.0
        mx = my = mz = 0.0
        for p in range(6):
            mx += palm[p, 0] / 6
            my += palm[p, 1] / 6
            mz += palm[p, 2] / 6
        model_spread = 0.0
        for p in range(6):
            spread += (cnn[p, 0] - cx) ** 2 + (cnn[p, 1] - cy) ** 2 + (cnn[p, 2] - cz) ** 2
            model_spread += (palm[p, 0] - mx) ** 2 + (palm[p, 1] - my) ** 2 + (palm[p, 2] - mz) ** 2
        if spread < 0.0625 * model_spread:
            return COLLAPSED
        kabsch_nb(palm, cnn, R0, t0)
        centre = seen.centre
        d = math.sqrt((t0[0] - centre[0]) ** 2 + (t0[1] - centre[1]) ** 2 + (t0[2] - centre[2]) ** 2)
        if not (t0[2] > 1.0) or d > 2.0 * seen.obs[0].r + 100.0:
            return OUTSIDE
        for k in range(D):
            mu[k] = 0.0
        if fit.terms[_T_PREV] > 0.0:
            _palm_previous(R0, t0, fit.prev)
    elif mode != 1:
        _finger_prior(layer, cnn, F, P, lo, hi, mu[:D])
    # dfix and the points' fingers serve the fingers' data term only.
    data = fit.terms[_T_WDATA_F] > 0.0
    for f in range(5):
        fit.fcnt[f] = 0
    if layer > 0 and mode != 1 and data:
        _assign(layer, cnn, P, bones, fit)
    if generations > 0:
        e = _swarm(layer, mu[:D], sigma, inv_sigma, lo, hi, generations, swarm, chain, hand, seen, fit, best)
    else:
        X, work = swarm.X, swarm.work
        for k in range(D):
            best[k] = mu[k]
            X[k, 0] = mu[k]
        # n as an int64, not the literal 1: _swarm's specialisation serves (another would
        # compile for seconds on a first run)
        _evaluate(layer, X, np.int64(1), mu[:D], inv_sigma, chain, hand, seen, fit, work[1], work[0])
        e = work[0, 0]
    chain.energy[layer] = math.exp(e)
    for f in range(5):
        for i in range(3):
            fit.oldP[f, i] = P[f, i]
    _commit(layer, best, chain, hand)
    if data:
        _fix(layer, R0, t0, P, bones, fit)
    return OK


@kernel(inline="always")
def _palm_previous(R0, t0, prev):
    """The previous frame's palm (``prev[4, :7]``: quaternion, wrist) as φ_0 = (ω, Δt) about
    this frame's fitted palm (``R0``, ``t0``), into ``prev[0, :6]``."""
    Rp = np.empty((3, 3))
    quat_to_matrix_nb(prev[4, 0], prev[4, 1], prev[4, 2], prev[4, 3], Rp)
    M = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            M[i, j] = R0[0, i] * Rp[0, j] + R0[1, i] * Rp[1, j] + R0[2, i] * Rp[2, j]
    c = min(max(0.5 * (M[0, 0] + M[1, 1] + M[2, 2] - 1.0), -1.0), 1.0)
    th = math.acos(c)
    k = 0.5 if th < 1e-6 else 0.5 * th / math.sin(th)
    prev[0, 0], prev[0, 1], prev[0, 2] = k * (M[2, 1] - M[1, 2]), k * (M[0, 2] - M[2, 0]), k * (M[1, 0] - M[0, 1])
    for i in range(3):
        prev[0, 3 + i] = prev[4, 4 + i] - t0[i]


@kernel(inline="always")
def _assign(layer, cnn, P, bones, fit):
    """The data points that the bones of ``layer`` may explain, each to one finger: points not
    explained by the model fixed so far (farther than 3 mm from it), within reach of the
    finger's bone, to the finger whose CNN bone (parent joint → the CNN's joint) lies nearest."""
    tau = fit.terms[_T_TAU]
    for k in range(int(fit.terms[_T_NPTS])):
        if fit.dfix[k] < 3.0:
            continue
        qx, qy, qz = fit.pts[k, 0], fit.pts[k, 1], fit.pts[k, 2]
        best, bd = -1, 1e30
        for f in range(5):
            b = bones[layer - 1, f]
            ax, ay, az = P[f, 0], P[f, 1], P[f, 2]
            dx, dy, dz = qx - ax, qy - ay, qz - az
            if dx * dx + dy * dy + dz * dz > (b + fit.radii[layer - 1, f] + tau) ** 2:
                continue
            vx, vy, vz = cnn[f, 0] - ax, cnn[f, 1] - ay, cnn[f, 2] - az
            l2 = vx * vx + vy * vy + vz * vz
            if not (l2 > 1e-6):   # also a non-finite CNN joint: the distance to the root
                vx = vy = vz = 0.0
                l2 = 1.0
            d = _cone_distance(qx, qy, qz, ax, ay, az, vx, vy, vz, 1.0 / l2, 0.0, 0.0)
            if d < bd:
                best, bd = f, d
        if best >= 0:
            fit.fidx[best, fit.fcnt[best]] = k
            fit.fcnt[best] += 1


@kernel(inline="always")
def _fix(layer, R0, t0, P, bones, fit):
    """After ``layer`` is committed: each data point's distance to the model fixed so far
    (layer 0: the palm; then the minimum with the layer's five bones, ``oldP`` → ``P``)."""
    n = int(fit.terms[_T_NPTS])
    if layer == 0:
        for k in range(n):
            qx, qy, qz = fit.pts[k, 0] - t0[0], fit.pts[k, 1] - t0[1], fit.pts[k, 2] - t0[2]
            fit.dfix[k] = _palm_distance(R0[0, 0] * qx + R0[1, 0] * qy + R0[2, 0] * qz,
                                         R0[0, 1] * qx + R0[1, 1] * qy + R0[2, 1] * qz,
                                         R0[0, 2] * qx + R0[1, 2] * qy + R0[2, 2] * qz, fit.grid, fit.gmeta)
        return
    for f in range(5):
        ax, ay, az = fit.oldP[f, 0], fit.oldP[f, 1], fit.oldP[f, 2]
        vx, vy, vz = P[f, 0] - ax, P[f, 1] - ay, P[f, 2] - az
        b = bones[layer - 1, f]
        for k in range(n):
            d = _cone_distance(fit.pts[k, 0], fit.pts[k, 1], fit.pts[k, 2], ax, ay, az, vx, vy, vz, 1.0 / (b * b),
                               fit.radii[layer - 1, f], fit.radii[layer, f])
            fit.dfix[k] = min(fit.dfix[k], d)


@kernel
def observe(img, dt, seen, pts):
    """Per-frame maps of the energy, flattened S×S: ``seen.bmap`` (B of each crop pixel from the
    distance transform ``dt``), ``seen.front`` (the depth, mm, a joint may not be in front of;
    -inf off the hand); the depth range (``z_lo``, ``z_hi`` of ``seen.obs``): 2nd and 98th
    percentile depth (mm) of the crop's in-cube pixels (a 256-bin histogram) widened by the margin
    ``depth_margin_mm``; and the data points ``pts`` (``n_pts`` of them). Returns the number of
    in-cube pixels. ``seen`` may be a plain tuple of its fields (see :func:`run_layer`)."""
    seen = Seen(*seen)
    o = seen.obs[0]
    bmap, front = seen.bmap, seen.front
    S = img.shape[0]
    hist = np.zeros(256, dtype=np.int64)
    n = 0
    zc, r, inv_tau, margin = o.zc, o.r, o.inv_tau_px, o.front_margin_mm   # read once, not per pixel
    for i in range(S):
        for j in range(S):
            bmap[i * S + j] = _soft(dt[i, j] * inv_tau)
            t = img[i, j]
            if t < 1.0:
                hist[min(int((t + 1.0) * 128.0), 255)] += 1
                n += 1
                front[i * S + j] = zc + r * t - margin
            else:
                front[i * S + j] = -np.inf
    if n == 0:
        o.z_lo, o.z_hi = o.zc - o.r, o.zc + o.r
        o.n_pts = 0
        return 0
    lo_n, hi_n = 0.02 * n, 0.98 * n
    acc = 0
    lo_b, hi_b = 0, 255
    found_lo = False
    for b in range(256):
        acc += hist[b]
        if not found_lo and acc >= lo_n:
            lo_b, found_lo = b, True
        if acc >= hi_n:
            hi_b = b
            break
    o.z_lo = o.zc + o.r * (lo_b / 128.0 - 1.0) - o.depth_margin_mm
    o.z_hi = o.zc + o.r * ((hi_b + 1) / 128.0 - 1.0) + o.depth_margin_mm
    # The data points: every k-th in-cube pixel in raster order, back-projected (camera mm).
    M = pts.shape[0]
    ax, bx, ay, by = o.ax, o.bx, o.ay, o.by
    step = max(n // M, 1)
    counted = m = 0
    first = step // 2
    for i in range(S):
        for j in range(S):
            t = img[i, j]
            if t < 1.0:
                if counted >= first and (counted - first) % step == 0 and m < M:
                    z = zc + r * t
                    pts[m, 0] = (j - bx) * z / ax
                    pts[m, 1] = (i - by) * z / ay
                    pts[m, 2] = z
                    m += 1
                counted += 1
    o.n_pts = m
    return n


class PartialPSO:
    """The partial PSO of one estimator thread: observation maps of the current crop, the chain
    fixed so far, scratch buffers. Call :meth:`observe`, then :meth:`layer` for 0, 1, 2, 3 in
    order; :attr:`pose`, :attr:`joints` and :attr:`energy` hold the result."""

    def __init__(self, config: PSOConfig = DEFAULT_PSO, shape: HandShape = DEFAULT_SHAPE) -> None:
        c = self.config = config
        self._fit: Fit | None = None
        self.set_shape(shape)
        N = c.particles
        self._out_crop = np.empty((2, 6, 3))
        self._x10 = np.zeros(10)
        obs = np.zeros(1, dtype=OBS_DTYPE)
        obs[0]["zc"] = obs[0]["r"] = 1.0
        self._seen = Seen(obs=obs, bmap=np.zeros(4, dtype=np.float32), front=np.full(4, -np.inf, dtype=np.float32),
                          centre=np.zeros(3))
        self._dt = np.zeros((1, 1), dtype=np.float32)
        self._mask = np.zeros((1, 1), dtype=np.uint8)
        self.R0, self.t0 = np.eye(3), np.zeros(3)
        self.F, self.P = np.empty((5, 3, 3)), np.empty((5, 3))
        self.joints = np.full((N_JOINTS, 3), np.nan)
        self.pose = np.zeros(POSE_DIM)
        self.energy = np.zeros(4)
        self._chain = Chain(R0=self.R0, t0=self.t0, F=self.F, P=self.P, joints=self.joints, pose=self.pose,
                            energy=self.energy)
        # bounds[layer] = (lo, hi, σ, 1/σ) of φ_layer's searched parameters (6 for layer 0).
        bounds = np.zeros((4, 4, 10))
        lim = POSE_LIMITS[7:].reshape(3, 5, 3, 2)[:, :, :2, :].reshape(3, 10, 2)
        bounds[1:, 0], bounds[1:, 1] = lim[..., 0], lim[..., 1]
        bounds[1:, 2] = (lim[..., 1] - lim[..., 0]) * c.sigma_range_fraction
        s0 = np.array([c.sigma_rot_rad] * 3 + [c.sigma_xyz_mm] * 3)
        bounds[0, 0, :6], bounds[0, 1, :6], bounds[0, 2, :6] = -3 * s0, 3 * s0, s0
        bounds[0, 2, 6:] = 1.0
        bounds[:, 3] = 1.0 / bounds[:, 2]
        self._bounds = bounds
        cfg = np.zeros(1, dtype=SWARM_DTYPE)
        cfg[0] = (c.seed, c.inertia[0], c.inertia[1], c.c1, c.c2)
        # Particles parameter-major (10, N): the loops over particles vectorise.
        self._swarm = Swarm(cfg=cfg, bounds=bounds,
                            Z=np.random.default_rng([c.seed, 0x9E3779B9]).standard_normal((4, 10, N)),
                            X=np.zeros((10, N)), V=np.zeros((10, N)), PB=np.zeros((10, N)), PBE=np.empty(N),
                            work=np.empty((2, N)), vec=np.zeros((2, 10)))
        terms = np.zeros(_TERMS)
        terms[_T_TAU] = c.data_tau_mm
        terms[_T_WDATA] = c.data_weight / (2.0 * c.data_sigma_mm ** 2) if c.data else 0.0
        terms[_T_WDATA_F] = c.data_finger_weight / (2.0 * c.data_sigma_mm ** 2) if c.data else 0.0
        terms[_T_WCOLL] = 1.0 / c.collision_sigma_mm ** 2 if c.collision else 0.0
        terms[_T_COLLR] = c.collision_radius
        terms[_T_WTEMP] = 1.0 / c.temporal_sigma
        terms[_T_SURF] = 1.0 if c.surface else 0.0
        M = c.data_points
        self._fit = Fit(pts=np.zeros((M, 3)), dfix=np.zeros(M), fidx=np.zeros((5, M), dtype=np.int64),
                        fcnt=np.zeros(5, dtype=np.int64), grid=self._grid, gmeta=self._gmeta, terms=terms,
                        prev=np.zeros((5, 10)), radii=self._radii, ends=np.zeros((5, 3, N)), acc=np.zeros(N),
                        coll=np.zeros(N), oldP=np.zeros((5, 3)), palm32=np.zeros((12, N), dtype=np.float32),
                        gidx=np.zeros(N, dtype=np.int32), pj=np.zeros((6, 3, N)), sc=np.zeros((5, N)))

    def set_shape(self, shape: HandShape) -> None:
        """The hand model the forward kinematics uses (e.g. after a hand-scale estimate)."""
        self.shape = shape
        self._hand = Hand(*shape_arrays(shape))
        self._radii = np.ascontiguousarray(shape.radii, dtype=np.float64)
        self._grid, self._gmeta = palm_distance_grid(shape, self.config.data_tau_mm)
        if self._fit is not None:
            self._fit = self._fit._replace(grid=self._grid, gmeta=self._gmeta, radii=self._radii)

    def set_previous(self, pose: np.ndarray | None) -> None:
        """The previous frame's pose (52,) for the temporal prior, or None (the first frame, or
        the hand was lost): each layer's swarm is then drawn towards it as well as the CNN's."""
        t = self._fit.terms
        if pose is None or not self.config.temporal:
            t[_T_PREV:_T_PREV + 4] = 0.0
            return
        prev = self._fit.prev
        prev[4, :7] = pose[:7]
        prev[1:4] = pose[7:].reshape(3, 5, 3)[:, :, :2].reshape(3, 10)
        t[_T_PREV:_T_PREV + 4] = 1.0

    def observe(self, crop: HandCrop) -> int:
        """The energy's maps of ``crop`` (silhouette distance, depth range); returns its hand pixels."""
        img = crop.image
        S = img.shape[0]
        if self._dt.shape != img.shape:
            self._dt = np.zeros(img.shape, dtype=np.float32)
            self._mask = np.zeros(img.shape, dtype=np.uint8)
            self._seen = self._seen._replace(bmap=np.zeros(img.size, dtype=np.float32),
                                             front=np.zeros(img.size, dtype=np.float32))
        np.greater_equal(img, 1.0, out=self._mask.view(bool))
        cv2.distanceTransform(self._mask, cv2.DIST_L2, 3, dst=self._dt)
        self._seen.centre[:] = crop.centre_mm
        K = crop.intrinsics
        r = crop.cube_mm / 2.0
        zc = float(crop.centre_mm[2])
        cu = K.fx * crop.centre_mm[0] / zc + K.cx
        cv = K.fy * crop.centre_mm[1] / zc + K.cy
        su, sv = K.fx * r / zc, K.fy * r / zc
        pixel_mm = 2.0 * r / S
        c = self.config
        ax, bx = K.fx * S / (2 * su), ((K.cx - cu) / su + 1.0) * S / 2.0 - 0.5
        ay, by = K.fy * S / (2 * sv), ((K.cy - cv) / sv + 1.0) * S / 2.0 - 0.5
        # The whole record in one assignment, in OBS_DTYPE's order (field by field costs a numpy
        # call each), the inverse scales as the kernels multiply; the kernel fills in z_lo, z_hi
        # and n_pts.
        self._seen.obs[0] = (ax, bx, ay, by, zc, r, 0.0, 0.0, pixel_mm / c.silhouette_tau_mm, c.depth_margin_mm,
                             1 / c.depth_sigma_mm, c.front_margin_mm, 1 / c.front_sigma_mm,
                             K.fx, K.fy, K.cx, K.cy, cu, cv, su, sv, 0)
        n = int(observe(img, self._dt, tuple(self._seen), self._fit.pts))
        self._fit.terms[_T_NPTS] = self._seen.obs[0]["n_pts"]
        return n

    def _call(self, layer: int, cnn: np.ndarray, mode: int, generations: int | None) -> int:
        g = self.config.generations if generations is None else generations
        out = self._out_crop[0] if layer == 0 else self._out_crop[1, :5]
        # Plain tuples: numba types them in C (the kernel names them again).
        return run_layer(layer, cnn, mode, g, tuple(self._hand), tuple(self._chain), tuple(self._seen),
                         tuple(self._swarm), tuple(self._fit), out)

    def layer(self, layer: int, joints_mm: np.ndarray, generations: int | None = None) -> np.ndarray:
        """φ_layer from the CNN's joints of ``layer`` (camera mm; six for layer 0, five after),
        searched for ``generations`` (default the config's; 0: the kinematic projection only).
        Returns the layer's optimised joints (camera mm, a view). Layer 0 raises
        :class:`NoValidPose` for joints that admit no palm."""
        self._layer(layer, joints_mm, 0, generations)
        return self.joints[LAYER_ROWS[layer]]

    def layer_crop(self, layer: int, joints_crop: np.ndarray, generations: int | None = None) -> np.ndarray:
        """:meth:`layer` with the CNN's joints and the result in the crop's coordinates (what
        the next layer crops around; the estimator's hot path)."""
        self._layer(layer, joints_crop, 2, generations)
        return self._out_crop[0] if layer == 0 else self._out_crop[1, :5]

    def _layer(self, layer: int, joints: np.ndarray, mode: int, generations: int | None) -> None:
        n = len(LAYER_JOINTS[layer])
        j = np.ascontiguousarray(joints, dtype=np.float64)
        if j.shape != (n, 3):
            raise ValueError(f"layer {layer} takes ({n}, 3) joints, got {j.shape}")
        status = self._call(layer, j, mode, generations)
        if status != OK:
            raise NoValidPose(STATUS_TEXT[status])

    def hold(self, layer: int, angles: np.ndarray) -> np.ndarray:
        """Fix φ_layer (layers 1-3) to given (flex, abd) angles (10,), clipped to the limits,
        e.g. the last good pose's when the frame is over budget."""
        self._swarm.vec[0] = np.clip(angles, self._bounds[layer, 0], self._bounds[layer, 1])
        self._call(layer, self.joints[:5], 1, 0)
        return self.joints[LAYER_ROWS[layer]]

    def sync(self, pose: np.ndarray, layer: int) -> np.ndarray:
        """Make layers 0..``layer`` of the chain those of ``pose`` (52,), angles within their
        limits (a whole-hand fit's), so the next layer's swarm starts from it. Returns the
        joints of ``layer`` (camera mm, a view)."""
        _sync(layer, np.ascontiguousarray(pose, dtype=np.float64), tuple(self._chain), tuple(self._hand), self._x10)
        return self.joints[LAYER_ROWS[layer]]

    def angles(self, layer: int) -> np.ndarray:
        """(10,) (flex, abd) of each finger of ``layer`` in :attr:`pose`."""
        return self.pose[layer_slice(layer)].reshape(5, 3)[:, :2].reshape(10).copy()

    def energy_of(self, layer: int, x: np.ndarray, mu: np.ndarray | None = None) -> float:
        """E = P·Q of parameters ``x`` of ``layer`` against the chain fixed so far (tests, tools):
        layer 0's ``x`` is (ω, Δt) about the current palm; ``mu`` defaults to ``x`` (P = 1)."""
        D = 6 if layer == 0 else 10
        X = np.zeros((D, 1))
        X[:, 0] = x
        m = X[:, 0].copy() if mu is None else np.ascontiguousarray(mu, dtype=np.float64)
        work = np.empty((2, 1))
        _energy_kernel(layer, X, m, np.ascontiguousarray(self._bounds[layer, 3, :D]), tuple(self._chain),
                       tuple(self._hand), tuple(self._seen), tuple(self._fit), work)
        return math.exp(work[0, 0])


@kernel
def _energy_kernel(layer, X, mu, inv_sigma, chain, hand, seen, fit, work):
    _evaluate(layer, X, X.shape[1], mu, inv_sigma, Chain(*chain), Hand(*hand), Seen(*seen), Fit(*fit), work[1],
              work[0])


def palm_distance_grid(shape: HandShape, tau_mm: float, voxel_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Cached per (side, scale, τ, voxel): see :func:`_palm_distance_grid`."""
    key = (shape.side, float(shape.scale), tuple(np.ravel(shape.palm_scale)), float(tau_mm), float(voxel_mm))
    if key not in _GRIDS:
        _GRIDS[key] = _palm_distance_grid(shape, tau_mm, voxel_mm)
    return _GRIDS[key]


_GRIDS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _palm_distance_grid(shape: HandShape, tau_mm: float, voxel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The palm volume of ``shape`` (the renderer's round cones, at its side and scale) as a
    grid of |distance to its surface| in the hand frame, mm, clipped to ``tau_mm``: (grid
    (nx, ny, nz) float32, meta (origin xyz, 1/voxel)). Built once per hand shape."""
    from hhpe.replay.render import palm_primitives  # the renderer's hand, not its machinery
    prims = palm_primitives(shape.side, shape.palm_scale) * shape.scale
    a, ra, b, rb = prims[:, 0:3], prims[:, 3], prims[:, 4:7], prims[:, 7]
    lo = np.minimum(a - ra[:, None], b - rb[:, None]).min(0) - tau_mm
    hi = np.maximum(a + ra[:, None], b + rb[:, None]).max(0) + tau_mm
    axes = [np.arange(lo[i], hi[i] + voxel_mm, voxel_mm) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 1, 3)
    v = b - a
    t = np.clip(np.einsum("pki,ki->pk", g - a, v) / np.einsum("ki,ki->k", v, v), 0.0, 1.0)
    d = np.linalg.norm(g - (a + t[..., None] * v), axis=-1) - (ra + (rb - ra) * t)
    # The union's surface: outside, the nearest cone's; inside (any cone's d < 0), how deep.
    inside = d.min(1) < 0
    dist = np.where(inside, -np.where(d < 0, d, 0.0).min(1), d.min(1))
    grid = np.minimum(dist, tau_mm).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    unit = tau_mm / 255.0
    return (np.ascontiguousarray(np.rint(grid / unit), dtype=np.uint8),
            np.array([lo[0], lo[1], lo[2], 1.0 / voxel_mm, unit]))


def palm_scale(model: np.ndarray, observed: np.ndarray) -> float:
    """Umeyama's scale of ``observed`` relative to ``model`` (six points): the hand-scale cue."""
    R, _ = kabsch(model, observed)
    a, b = model - model.mean(0), observed - observed.mean(0)
    return float(np.sum(b * (a @ R.T)) / np.sum(a * a))


__all__ = ["DEFAULT_PSO", "NoValidPose", "PSOConfig", "PartialPSO", "palm_scale", "run_layer"]
