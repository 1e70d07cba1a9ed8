"""The whole hand model fitted to 21 joints at once: the pose φ whose joints L(φ) are nearest,
in least squares, to given ones (a cascade's), every bone length exact and every angle within
its limits.

Why: placing each layer's joints one after the other (a finger's bone from the joint already
placed towards the CNN's next joint, as the partial PSO and ``inverse_kinematics`` do) carries
every error of a parent joint into its children. A fit of all of φ to all 21 joints shares the
errors out instead: the palm's pose is pulled by the fingers too, and each finger's angles by
all three of its joints.

The fit minimises Σ_j w_j |L(φ)_j − target_j|² over the 36 free parameters (the palm's
rotation, as exp(ω) about the current one, and its wrist; each finger's flexion and abduction of
its three bones: twist is fixed by its limits [0, 0]):

- first the palm alone: with the fingers' angles held, the hand's joints in its own frame are
  fixed, and the rigid motion that maps them best onto the targets is a weighted Kabsch fit;
- then Levenberg-Marquardt on all parameters at once (the Jacobian analytic, every step
  clipped to the limits and kept only if it lowers the sum). A finger's joints move with the
  palm's parameters and their own finger's only, so the normal equations skip the zero blocks.

numba, scalar loops, and no allocation beyond the palm's 3×3 SVD: the caller owns every buffer (:class:`PoseFitter`).
"""

from __future__ import annotations

import math

import numpy as np

from hhpe.models._numba import kernel
from hhpe.models.hand import DEFAULT_SHAPE, N_JOINTS, POSE_DIM, POSE_LIMITS, HandShape
from hhpe.models.hand_kernels import _local_rotation, fk_batch, shape_arrays
from hhpe.models.rotation_kernels import matrix_to_quat_nb, quat_to_matrix_nb, rodrigues_nb

#: Levenberg-Marquardt's starting damping and its growth on a rejected step.
LM_DAMPING = 1e-3
LM_GROWTH = 10.0
#: The free parameters: the palm's rotation (3) and wrist (3), then each finger's flexion and
#: abduction of its three bones (twist is fixed by its limits), finger-major: parameter
#: 6 + 6f + 2(l-1) + {0, 1} is pose index FREE[6f + 2(l-1) + {0, 1}].
FREE = np.array([7 + 15 * (l - 1) + 3 * f + a for f in range(5) for l in range(1, 4) for a in range(2)],
                dtype=np.int64)
N_PARAMS = 6 + len(FREE)


@kernel
def _solve_spd(A, b, n, x):
    """x = A⁻¹ b for a symmetric positive definite ``A`` (n, n) by Cholesky, in place of A; False if not SPD."""
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if s <= 0.0:
            return False
        A[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s / A[j, j]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= A[i, k] * x[k]
        x[i] = s / A[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= A[k, i] * x[k]
        x[i] = s / A[i, i]
    return True


@kernel
def _palm_step(target, w, pose, palm, root_frames, bones, P, H, M, R, t, q):
    """The rigid palm motion that best maps the hand-frame joints (fingers' angles held) onto
    ``target``, weighted Kabsch, written into pose[0:7]."""
    P[0, 0], P[0, 1], P[0, 2], P[0, 3], P[0, 4], P[0, 5], P[0, 6] = 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for k in range(7, POSE_DIM):
        P[0, k] = pose[k]
    fk_batch(P, palm, root_frames, bones, H)
    sw = 0.0
    cm0 = cm1 = cm2 = co0 = co1 = co2 = 0.0
    for j in range(N_JOINTS):
        sw += w[j]
        cm0 += w[j] * H[0, j, 0]
        cm1 += w[j] * H[0, j, 1]
        cm2 += w[j] * H[0, j, 2]
        co0 += w[j] * target[j, 0]
        co1 += w[j] * target[j, 1]
        co2 += w[j] * target[j, 2]
    cm0, cm1, cm2, co0, co1, co2 = cm0 / sw, cm1 / sw, cm2 / sw, co0 / sw, co1 / sw, co2 / sw
    for i in range(3):
        for k in range(3):
            M[i, k] = 0.0
    for j in range(N_JOINTS):
        a0, a1, a2 = H[0, j, 0] - cm0, H[0, j, 1] - cm1, H[0, j, 2] - cm2
        b0, b1, b2 = target[j, 0] - co0, target[j, 1] - co1, target[j, 2] - co2
        M[0, 0] += w[j] * a0 * b0
        M[0, 1] += w[j] * a0 * b1
        M[0, 2] += w[j] * a0 * b2
        M[1, 0] += w[j] * a1 * b0
        M[1, 1] += w[j] * a1 * b1
        M[1, 2] += w[j] * a1 * b2
        M[2, 0] += w[j] * a2 * b0
        M[2, 1] += w[j] * a2 * b1
        M[2, 2] += w[j] * a2 * b2
    U, _, Vt = np.linalg.svd(M)
    d = 1.0 if np.linalg.det(U) * np.linalg.det(Vt) > 0 else -1.0
    for i in range(3):
        for k in range(3):
            R[i, k] = Vt[0, i] * U[k, 0] + Vt[1, i] * U[k, 1] + d * Vt[2, i] * U[k, 2]
    t[0] = co0 - (R[0, 0] * cm0 + R[0, 1] * cm1 + R[0, 2] * cm2)
    t[1] = co1 - (R[1, 0] * cm0 + R[1, 1] * cm1 + R[1, 2] * cm2)
    t[2] = co2 - (R[2, 0] * cm0 + R[2, 1] * cm1 + R[2, 2] * cm2)
    matrix_to_quat_nb(R, q)
    for k in range(4):
        pose[k] = q[k]
    for k in range(3):
        pose[4 + k] = t[k]


@kernel
def _apply(base, x, step, out, lo, hi, M, R, T, q):
    """``out`` (52,) = pose ``base`` moved by ``step`` × parameters ``x`` (N_PARAMS,): the palm
    rotated by exp(ω) (ω = x[0:3], in the hand's frame), the wrist moved by x[3:6] (mm), the
    fingers' free angles by x[6:], clipped to [lo, hi]."""
    for k in range(POSE_DIM):
        out[k] = base[k]
    quat_to_matrix_nb(base[0], base[1], base[2], base[3], R)
    rodrigues_nb(step * x[0], step * x[1], step * x[2], M)
    for i in range(3):
        for j in range(3):
            T[i, j] = R[i, 0] * M[0, j] + R[i, 1] * M[1, j] + R[i, 2] * M[2, j]
    matrix_to_quat_nb(T, q)
    for k in range(4):
        out[k] = q[k]
    for i in range(3):
        out[4 + i] = base[4 + i] + step * x[3 + i]
    for p in range(N_PARAMS - 6):
        k = FREE[p]
        out[k] = min(max(base[k] + step * x[6 + p], lo[k]), hi[k])


@kernel
def jacobian(pose, w, palm, root_frames, bones, joints, Jac, F, L, T):
    """The joints L(φ) of ``pose`` into ``joints`` (21, 3), and ∂(√w_j · joint_j)/∂(parameter)
    into ``Jac`` (63, N_PARAMS), analytically: a parameter turning about axis a through pivot o
    moves each joint p after it by a × (p − o); the palm's ω_k turns everything about R·e_k
    through the wrist; the wrist's shift moves everything. A finger's columns are written for its
    own joints only (the rest of ``Jac`` is not touched; the normal equations skip it).
    Buffers: ``F``, ``L``, ``T`` (3, 3)."""
    quat_to_matrix_nb(pose[0], pose[1], pose[2], pose[3], F)
    tx, ty, tz = pose[4], pose[5], pose[6]
    for p in range(6):
        for i in range(3):
            joints[p, i] = F[i, 0] * palm[p, 0] + F[i, 1] * palm[p, 1] + F[i, 2] * palm[p, 2] + pose[4 + i]
    for i in range(3):
        for j in range(3):
            T[i, j] = F[i, j]      # T: the palm's rotation R, kept for its columns below
    for f in range(5):
        for i in range(3):
            for j in range(3):
                F[i, j] = (T[i, 0] * root_frames[f, 0, j] + T[i, 1] * root_frames[f, 1, j]
                           + T[i, 2] * root_frames[f, 2, j])
        # A left hand's frames are mirrors (det −1): F·[v]× = −[F·v]×·F, so its axes turn the other way.
        rf = root_frames[f]
        det = (rf[0, 0] * (rf[1, 1] * rf[2, 2] - rf[1, 2] * rf[2, 1])
               - rf[0, 1] * (rf[1, 0] * rf[2, 2] - rf[1, 2] * rf[2, 0])
               + rf[0, 2] * (rf[1, 0] * rf[2, 1] - rf[1, 1] * rf[2, 0]))
        sgn = 1.0 if det > 0.0 else -1.0
        for layer in range(1, 4):
            k = 7 + 15 * (layer - 1) + 3 * f
            par = 5 * (layer - 1) + f + 1          # the bone's first joint (its pivot)
            c = par + 5
            col = 6 + 6 * f + 2 * (layer - 1)
            # flexion turns about F·x; abduction about F·Rx(flex)·z
            fx0, fx1, fx2 = sgn * F[0, 0], sgn * F[1, 0], sgn * F[2, 0]
            cf, sf = math.cos(pose[k]), math.sin(pose[k])
            ab0 = sgn * (-sf * F[0, 1] + cf * F[0, 2])
            ab1 = sgn * (-sf * F[1, 1] + cf * F[1, 2])
            ab2 = sgn * (-sf * F[2, 1] + cf * F[2, 2])
            _local_rotation(pose[k], pose[k + 1], pose[k + 2], L)
            for i in range(3):
                r0 = F[i, 0] * L[0, 0] + F[i, 1] * L[1, 0] + F[i, 2] * L[2, 0]
                r1 = F[i, 0] * L[0, 1] + F[i, 1] * L[1, 1] + F[i, 2] * L[2, 1]
                r2 = F[i, 0] * L[0, 2] + F[i, 1] * L[1, 2] + F[i, 2] * L[2, 2]
                F[i, 0], F[i, 1], F[i, 2] = r0, r1, r2
            b = bones[layer - 1, f]
            for i in range(3):
                joints[c, i] = joints[par, i] + b * F[i, 1]
            # this bone's joint is placed; the joints after it come in the next layers, so the
            # columns of (flex, abd) of every layer up to this one are written for joint c now
            sw = math.sqrt(w[c])
            for up in range(1, layer + 1):
                o = 5 * (up - 1) + f + 1
                cu = 6 + 6 * f + 2 * (up - 1)
                if up == layer:
                    a0, a1, a2, d0, d1, d2 = fx0, fx1, fx2, ab0, ab1, ab2
                else:
                    a0, a1, a2 = Jac[0, cu], Jac[1, cu], Jac[2, cu]          # stored below
                    d0, d1, d2 = Jac[0, cu + 1], Jac[1, cu + 1], Jac[2, cu + 1]
                v0 = joints[c, 0] - joints[o, 0]
                v1 = joints[c, 1] - joints[o, 1]
                v2 = joints[c, 2] - joints[o, 2]
                Jac[3 * c, cu] = sw * (a1 * v2 - a2 * v1)
                Jac[3 * c + 1, cu] = sw * (a2 * v0 - a0 * v2)
                Jac[3 * c + 2, cu] = sw * (a0 * v1 - a1 * v0)
                Jac[3 * c, cu + 1] = sw * (d1 * v2 - d2 * v1)
                Jac[3 * c + 1, cu + 1] = sw * (d2 * v0 - d0 * v2)
                Jac[3 * c + 2, cu + 1] = sw * (d0 * v1 - d1 * v0)
            # rows 0-2 (the wrist's) of a finger column are zero in the Jacobian; they hold the
            # bone's axes until the finger is done
            Jac[0, col], Jac[1, col], Jac[2, col] = fx0, fx1, fx2
            Jac[0, col + 1], Jac[1, col + 1], Jac[2, col + 1] = ab0, ab1, ab2
        for cu in range(6 + 6 * f, 12 + 6 * f):
            Jac[0, cu] = Jac[1, cu] = Jac[2, cu] = 0.0
    for j in range(N_JOINTS):
        sw = math.sqrt(w[j])
        v0, v1, v2 = joints[j, 0] - tx, joints[j, 1] - ty, joints[j, 2] - tz
        for kk in range(3):
            a0, a1, a2 = T[0, kk], T[1, kk], T[2, kk]
            Jac[3 * j, kk] = sw * (a1 * v2 - a2 * v1)
            Jac[3 * j + 1, kk] = sw * (a2 * v0 - a0 * v2)
            Jac[3 * j + 2, kk] = sw * (a0 * v1 - a1 * v0)
        for i in range(3):
            for kk in range(3):
                Jac[3 * j + i, 3 + kk] = sw if i == kk else 0.0


@kernel(inline="always")
def _cost(joints, target, w):
    """Σ_j w_j |joints_j − target_j|² (mm²)."""
    c = 0.0
    for j in range(N_JOINTS):
        for i in range(3):
            d = joints[j, i] - target[j, i]
            c += w[j] * d * d
    return c


@kernel
def fit_pose_kernel(target, w, pose, lo, hi, palm, root_frames, bones, iters,
                    P, H, M, R, T, t, q, Jac, A, g, dx):
    """Fit ``pose`` (52,) in place to ``target`` (21, 3), joint weights ``w`` (21,), its angles
    within [``lo``, ``hi``] (52,): the palm by Kabsch, then ``iters`` Levenberg-Marquardt steps
    on all N_PARAMS parameters at once (module docstring). The rest are the caller's buffers
    (:class:`PoseFitter`). Returns the weighted sum of squares (mm²) of the final pose."""
    _palm_step(target, w, pose, palm, root_frames, bones, P[0:1], H[0:1], M, R, t, q)
    n = N_PARAMS
    lam = LM_DAMPING
    # P[0], H[0]: the pose and its joints; P[1], H[1]: a trial step's
    for k in range(POSE_DIM):
        P[0, k] = pose[k]
    fk_batch(P[0:1], palm, root_frames, bones, H[0:1])
    cost = _cost(H[0], target, w)
    for _ in range(iters):
        jacobian(P[0], w, palm, root_frames, bones, H[0], Jac, M, R, T)
        # Normal equations, skipping the zeros: a finger's joint moves with the palm's six
        # parameters and its own finger's six only.
        for a in range(n):
            g[a] = 0.0
            for b in range(n):
                A[a, b] = 0.0
        for j in range(N_JOINTS):
            sw = math.sqrt(w[j])
            f = (j - 1) % 5 if j > 5 else -1
            for i in range(3):
                r = 3 * j + i
                res = sw * (H[0, j, i] - target[j, i])
                for ca in range(12 if f >= 0 else 6):
                    a = ca if ca < 6 else 6 + 6 * f + ca - 6
                    ja = Jac[r, a]
                    g[a] -= ja * res
                    for cb in range(12 if f >= 0 else 6):
                        b = cb if cb < 6 else 6 + 6 * f + cb - 6
                        A[a, b] += ja * Jac[r, b]
        # Held this step: an angle that moves no weighted joint, and one at a limit that the
        # descent pushes further out (the projected step would be clipped back and rejected).
        for p in range(n - 6):
            k = FREE[p]
            if (A[6 + p, 6 + p] == 0.0 or (P[0, k] <= lo[k] and g[6 + p] < 0.0)
                    or (P[0, k] >= hi[k] and g[6 + p] > 0.0)):
                for b in range(n):
                    A[6 + p, b] = 0.0
                    A[b, 6 + p] = 0.0
                A[6 + p, 6 + p] = 1.0
                g[6 + p] = 0.0
        for a in range(n):
            A[a, a] += lam * A[a, a] + 1e-9
        if not _solve_spd(A, g, n, dx):
            break
        _apply(P[0], dx, 1.0, P[1], lo, hi, M, R, T, q)
        fk_batch(P[1:2], palm, root_frames, bones, H[1:2])
        c = _cost(H[1], target, w)
        if c < cost:
            cost = c
            lam = lam / LM_GROWTH
            for k in range(POSE_DIM):
                P[0, k] = P[1, k]
            for j in range(N_JOINTS):
                for i in range(3):
                    H[0, j, i] = H[1, j, i]
        else:
            lam = lam * LM_GROWTH
    for k in range(POSE_DIM):
        pose[k] = P[0, k]
    return cost


class PoseFitter:
    """The fit of the module docstring for one hand shape, with its buffers (one per thread).

    ``fit(target, pose0)`` → (pose (52,), joints (21, 3), rms_mm): ``pose0`` a starting pose
    within the limits (e.g. the partial PSO's), ``target`` (21, 3) camera frame mm, finite.
    """

    def __init__(self, shape: HandShape = DEFAULT_SHAPE, *, iters: int = 8,
                 weights: np.ndarray | None = None) -> None:
        if iters < 1:
            raise ValueError(f"PoseFitter needs iters >= 1, got {iters}")
        self.iters = int(iters)
        self.weights = np.ones(N_JOINTS) if weights is None else np.ascontiguousarray(weights, dtype=np.float64)
        if self.weights.shape != (N_JOINTS,) or not np.all(self.weights > 0):
            raise ValueError(f"PoseFitter weights must be {N_JOINTS} positive numbers, got {weights!r}")
        self.lo = np.ascontiguousarray(POSE_LIMITS[:, 0])
        self.hi = np.ascontiguousarray(POSE_LIMITS[:, 1])
        self.set_shape(shape)
        n = N_PARAMS
        self.pose = np.zeros(POSE_DIM)
        self.joints = np.zeros((1, N_JOINTS, 3))
        self._P = np.zeros((2, POSE_DIM))
        self._H = np.zeros((2, N_JOINTS, 3))
        self._m33 = np.zeros((3, 3, 3))   # M, R, T
        self._v3 = np.zeros(3)
        self._q = np.zeros(4)
        self._jac = np.zeros((3 * N_JOINTS, n))
        self._A = np.zeros((n, n))
        self._vn = np.zeros((2, n))       # g, dx

    def set_shape(self, shape: HandShape) -> None:
        """The hand model the fit uses (e.g. after a hand-scale estimate)."""
        self.shape = shape
        self._palm, self._frames, self._bones = shape_arrays(shape)

    def fit(self, target: np.ndarray, pose0: np.ndarray, weights: np.ndarray | None = None,
            ) -> tuple[np.ndarray, np.ndarray, float]:
        w = self.weights if weights is None else weights
        target = np.ascontiguousarray(target, dtype=np.float64)
        if target.shape != (N_JOINTS, 3) or not np.all(np.isfinite(target)):
            raise ValueError(f"PoseFitter.fit: target must be finite ({N_JOINTS}, 3), got shape {target.shape}")
        self.pose[:] = pose0
        m = self._m33
        v = self._vn
        cost = fit_pose_kernel(target, w, self.pose, self.lo, self.hi, self._palm, self._frames, self._bones,
                               self.iters, self._P, self._H, m[0], m[1], m[2], self._v3, self._q,
                               self._jac, self._A, v[0], v[1])
        self.joints[0] = self._H[0]
        return self.pose, self.joints[0], math.sqrt(cost / float(w.sum()))


__all__ = ["PoseFitter", "fit_pose_kernel"]
