"""numba kernels of the synthetic depth renderer: ray-cast round cones and planes, sensor models.

Everything is in the camera frame (x right, y down, z forward, mm). A *round cone* is the convex
hull of two spheres (centre a, radius ra; centre b, radius rb): a tapered capsule. Kernels are
small and pure; ``hhpe.replay.render`` wraps them.
"""

from __future__ import annotations

import math

import numpy as np

from hhpe.models._numba import kernel
from hhpe.models.rotation_kernels import quat_to_matrix_nb

# Row layout of the primitive table: ax, ay, az, ra, bx, by, bz, rb.
PRIM_COLS = 8
NO_HIT = np.float32(np.inf)


@kernel
def _cone_hit(ox, oy, oz, rr, m0, m1, m5, m7, ra, rb, bax, bay, baz, dx, dy, dz):
    """Distance along the unit ray d (origin at the camera) to a round cone, or -1 (Quilez)."""
    m2 = bax * dx + bay * dy + baz * dz
    m3 = dx * ox + dy * oy + dz * oz                 # d · (o - a), with o - a = -a
    m6 = dx * (ox - bax) + dy * (oy - bay) + dz * (oz - baz)  # d · (o - b)
    d2 = m0 - rr * rr
    k2 = d2 - m2 * m2
    k1 = d2 * m3 - m1 * m2 + m2 * rr * ra
    k0 = d2 * m5 - m1 * m1 + m1 * rr * ra * 2.0 - m0 * ra * ra
    h = k1 * k1 - k0 * k2
    if h < 0.0:
        return -1.0
    if k2 != 0.0:
        t = (-math.sqrt(h) - k1) / k2
        y = m1 - ra * rr + t * m2
        if 0.0 < y < d2:
            return t
    h1 = m3 * m3 - m5 + ra * ra
    h2 = m6 * m6 - m7 + rb * rb
    if h1 < 0.0 and h2 < 0.0:
        return -1.0
    r = 1e30
    if h1 > 0.0:
        r = -m3 - math.sqrt(h1)
    if h2 > 0.0:
        r = min(r, -m6 - math.sqrt(h2))
    return r


@kernel
def _sphere_bounds(cx_, cy_, cz, r, fx, fy, cx, cy):
    """Conservative pixel box of a sphere; empty box if it reaches behind the camera."""
    zn = cz - r
    if zn < 1.0:
        return 1, 0, 1, 0
    zf = cz + r
    u0 = cx + fx * min((cx_ - r) / zn, (cx_ - r) / zf)
    u1 = cx + fx * max((cx_ + r) / zn, (cx_ + r) / zf)
    v0 = cy + fy * min((cy_ - r) / zn, (cy_ - r) / zf)
    v1 = cy + fy * max((cy_ + r) / zn, (cy_ + r) / zf)
    return int(math.floor(u0)), int(math.ceil(u1)), int(math.floor(v0)), int(math.ceil(v1))


@kernel
def ray_table(fx, fy, cx, cy, H, W):
    """(H, W, 3) unit ray directions of every pixel."""
    rays = np.empty((H, W, 3), dtype=np.float32)
    for v in range(H):
        ry = (v - cy) / fy
        for u in range(W):
            rx = (u - cx) / fx
            inv = 1.0 / math.sqrt(rx * rx + ry * ry + 1.0)
            rays[v, u, 0] = rx * inv
            rays[v, u, 1] = ry * inv
            rays[v, u, 2] = inv
    return rays


@kernel
def clear_with_planes(planes, plane_labels, fx, fy, cx, cy, zbuf, labels):
    """Reset ``zbuf`` (H, W) float32 (mm along z, inf = empty) and ``labels`` (H, W) uint8, then
    draw ``planes`` (Q, 5: n, d with n·p = d, and z_near: the plane is only there at depths
    z >= z_near, so a table can start behind the hand) with their ``plane_labels``."""
    H, W = zbuf.shape
    for v in range(H):
        ry = (v - cy) / fy
        for u in range(W):
            rx = (u - cx) / fx
            best = np.inf
            lab = 0
            for q in range(planes.shape[0]):
                den = planes[q, 0] * rx + planes[q, 1] * ry + planes[q, 2]
                if den != 0.0:
                    z = planes[q, 3] / den
                    if planes[q, 4] <= z < best and z > 0.0:
                        best = z
                        lab = plane_labels[q]
            zbuf[v, u] = best
            labels[v, u] = lab


@kernel
def _row_span(p0u, p0v, p1u, p1v, rho, v):
    """Columns where row ``v`` meets the rectangle around the 2-D segment p0 → p1 grown by rho."""
    tu, tv = p1u - p0u, p1v - p0v
    n = math.sqrt(tu * tu + tv * tv)
    if n < 1e-9:
        tu, tv = 1.0, 0.0
    else:
        tu, tv = tu / n, tv / n
    nu, nv = -tv, tu
    cu = (p0u - rho * tu + rho * nu, p1u + rho * tu + rho * nu, p1u + rho * tu - rho * nu,
          p0u - rho * tu - rho * nu)
    cv = (p0v - rho * tv + rho * nv, p1v + rho * tv + rho * nv, p1v + rho * tv - rho * nv,
          p0v - rho * tv - rho * nv)
    lo, hi = np.inf, -np.inf
    for i in range(4):
        j = (i + 1) % 4
        ya, yb = cv[i], cv[j]
        if (ya - v) * (yb - v) <= 0.0:
            if ya == yb:
                lo = min(lo, cu[i], cu[j])
                hi = max(hi, cu[i], cu[j])
            else:
                x = cu[i] + (v - ya) * (cu[j] - cu[i]) / (yb - ya)
                lo = min(lo, x)
                hi = max(hi, x)
    return lo, hi


@kernel
def draw_cones(prims, prim_labels, fx, fy, cx, cy, rays, zbuf, labels):
    """Z-buffer ``prims`` (P, 8) round cones with ``prim_labels`` into ``zbuf``/``labels``.

    ``rays``: ``ray_table`` of the same camera. Only pixels inside a conservative rectangle
    around each cone's projection are tested. Returns the pixel box (u0, u1, v0, v1) touched.
    """
    H, W = zbuf.shape
    bu0, bu1, bv0, bv1 = W, 0, H, 0
    for p in range(prims.shape[0]):
        ax, ay, az, ra = prims[p, 0], prims[p, 1], prims[p, 2], prims[p, 3]
        bx, by, bz, rb = prims[p, 4], prims[p, 5], prims[p, 6], prims[p, 7]
        a0, a1, a2, a3 = _sphere_bounds(ax, ay, az, ra, fx, fy, cx, cy)
        b0, b1, b2, b3 = _sphere_bounds(bx, by, bz, rb, fx, fy, cx, cy)
        if a0 > a1 or b0 > b1:
            continue  # reaches behind the camera: not rendered
        u0 = max(min(a0, b0), 0)
        u1 = min(max(a1, b1) + 1, W)
        v0 = max(min(a2, b2), 0)
        v1 = min(max(a3, b3) + 1, H)
        if u0 >= u1 or v0 >= v1:
            continue
        bu0, bu1, bv0, bv1 = min(bu0, u0), max(bu1, u1), min(bv0, v0), max(bv1, v1)
        # Each sphere projects inside its box, so inside the box's circumcircle.
        pau, pav = 0.5 * (a0 + a1), 0.5 * (a2 + a3)
        pbu, pbv = 0.5 * (b0 + b1), 0.5 * (b2 + b3)
        rho = 0.5 * max(math.hypot(a1 - a0, a3 - a2), math.hypot(b1 - b0, b3 - b2)) + 1.0
        bax, bay, baz = bx - ax, by - ay, bz - az
        ox, oy, oz = -ax, -ay, -az
        rr = ra - rb
        m0 = bax * bax + bay * bay + baz * baz
        m1 = bax * ox + bay * oy + baz * oz
        m5 = ox * ox + oy * oy + oz * oz
        m7 = (ox - bax) ** 2 + (oy - bay) ** 2 + (oz - baz) ** 2
        lab = prim_labels[p]
        for v in range(v0, v1):
            lo, hi = _row_span(pau, pav, pbu, pbv, rho, float(v))
            if lo > hi:
                continue
            for u in range(max(u0, int(math.floor(lo))), min(u1, int(math.ceil(hi)) + 1)):
                dz = rays[v, u, 2]
                t = _cone_hit(ox, oy, oz, rr, m0, m1, m5, m7, ra, rb, bax, bay, baz,
                              rays[v, u, 0], rays[v, u, 1], dz)
                if t > 0.0:
                    z = t * dz
                    if z < zbuf[v, u]:
                        zbuf[v, u] = z
                        labels[v, u] = lab
    return bu0, bu1, bv0, bv1


@kernel
def hand_cones(pose, joints, palm_hand, radii, forearm_hand, scale, forearm_r0, forearm_r1,
               forearm_len, out):
    """Fill ``out`` (9 + 15 + 1, 8) with the hand's round cones, camera frame, mm.

    ``palm_hand`` (9, 8): palm cones in the hand frame at scale 1; ``radii`` (4, 5): finger radii
    per layer (scaled); ``forearm_hand``: unit forearm direction in the hand frame. Fingertip
    labels are the end of the finger, so the last sphere sits one radius back from the tip.
    """
    R = np.empty((3, 3))
    quat_to_matrix_nb(pose[0], pose[1], pose[2], pose[3], R)
    P = palm_hand.shape[0]
    for p in range(P):
        for e in range(2):
            o = 4 * e
            for i in range(3):
                out[p, o + i] = scale * (R[i, 0] * palm_hand[p, o] + R[i, 1] * palm_hand[p, o + 1]
                                         + R[i, 2] * palm_hand[p, o + 2]) + pose[4 + i]
            out[p, o + 3] = scale * palm_hand[p, o + 3]
    for b in range(15):
        layer, f = b // 5 + 1, b % 5
        a, c = 5 * (layer - 1) + f + 1, 5 * layer + f + 1
        ra, rb = radii[layer - 1, f], radii[layer, f]
        back = 0.0
        if layer == 3:
            L = math.sqrt((joints[c, 0] - joints[a, 0]) ** 2 + (joints[c, 1] - joints[a, 1]) ** 2
                          + (joints[c, 2] - joints[a, 2]) ** 2)
            back = rb / L if L > 1e-9 else 0.0
        for i in range(3):
            out[P + b, i] = joints[a, i]
            out[P + b, 4 + i] = joints[c, i] - back * (joints[c, i] - joints[a, i])
        out[P + b, 3] = ra
        out[P + b, 7] = rb
    q = P + 15
    for i in range(3):
        d = R[i, 0] * forearm_hand[0] + R[i, 1] * forearm_hand[1] + R[i, 2] * forearm_hand[2]
        out[q, i] = joints[0, i] + 5.0 * scale * d
        out[q, 4 + i] = joints[0, i] + forearm_len * scale * d
    out[q, 3] = forearm_r0 * scale
    out[q, 7] = forearm_r1 * scale


# -- sensor models ----------------------------------------------------------------------------

@kernel
def _next_u64(state):
    # splitmix64: tiny, fast and good enough for sensor noise; state is a 1-element uint64 array.
    state[0] += np.uint64(0x9E3779B97F4A7C15)
    z = state[0]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@kernel
def _uniform(state):
    return (_next_u64(state) >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@kernel
def sensor(zbuf, out, normal_table, depth_lut, seed, focal_px, baseline_mm, subpixel, sigma_disp,
           shadow_side, edge_mm, p_edge_drop, p_edge_fly, p_dropout, min_mm, max_mm, box, region):
    """Turn an ideal z-buffer into a depth-sensor frame (uint16 mm, 0 = no depth) in ``out``.

    - occlusion shadows: a pixel the projector (structured light, ``shadow_side`` = +1: projector
      to the right) or the second camera (stereo, -1: to the left) cannot see gets no depth;
    - disparity noise ``sigma_disp`` px and quantisation to ``1/subpixel`` px (0: none), so depth
      noise and depth steps grow with z²; ``shadow_side`` 0: no shadows;
    - along depth discontinuities larger than ``edge_mm`` (inside ``box``, the primitives' pixel
      box): missing pixels with probability ``p_edge_drop`` and flying pixels (a mix of the two
      depths) with probability ``p_edge_fly``;
    - random dropouts with probability ``p_dropout``; range limits ``min_mm``/``max_mm``.
    ``depth_lut`` (``depth_lut_for``) maps a quantised disparity index to its depth (0 outside the
    range); with ``subpixel`` 0 depth is rounded directly. Deterministic for a given ``seed``.
    Only pixels inside ``region`` (u0, u1, v0, v1) are written (the rest of ``out`` is kept):
    the caller passes the whole image, or the part a moving hand can change.
    """
    H, W = zbuf.shape
    state = np.empty(1, dtype=np.uint64)
    state[0] = np.uint64(seed) ^ np.uint64(0x5DEECE66D)
    fb = focal_px * baseline_mm
    mask = np.uint64(normal_table.shape[0] - 1)  # the table's size is a power of two
    nlut = depth_lut.shape[0]
    # Pass 1, row by row: shadows (a scan in disparity space, from the side of the emitter or
    # second camera), dropouts, disparity noise, quantisation, range limits.
    lcg = np.uint64(seed) | np.uint64(1)
    drop = np.uint64(p_dropout * 4294967296.0)
    ru0, ru1, rv0, rv1 = max(region[0], 0), min(region[1], W), max(region[2], 0), min(region[3], H)
    for v in range(rv0, rv1):
        m = np.inf if shadow_side > 0 else -np.inf
        for k in range(W):
            u = W - 1 - k if shadow_side > 0 else k
            if (shadow_side > 0 and u < ru0) or (shadow_side <= 0 and u >= ru1):
                break  # the scan has passed the region: nothing left to write
            inside = ru0 <= u < ru1
            z = zbuf[v, u]
            if not (z < np.inf):
                if inside:
                    out[v, u] = 0
                continue
            d = fb / z
            shadowed = False
            if shadow_side > 0:
                xp = u - d
                if xp > m + 0.5:
                    shadowed = True
                else:
                    m = min(m, xp)
            elif shadow_side < 0:
                xp = u + d
                if xp < m - 0.5:
                    shadowed = True
                else:
                    m = max(m, xp)
            if not inside:
                continue
            if shadowed:
                out[v, u] = 0
                continue
            lcg = lcg * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
            r = lcg >> np.uint64(16)
            if (r >> np.uint64(16)) & np.uint64(0xFFFFFFFF) < drop:
                out[v, u] = 0
                continue
            d += sigma_disp * normal_table[r & mask]
            if subpixel > 0.0:
                idx = int(math.floor(d * subpixel + 0.5))
                out[v, u] = depth_lut[idx] if 0 < idx < nlut else 0
                continue
            if d <= 0.0:
                out[v, u] = 0
                continue
            zq = fb / d
            if zq < min_mm or zq > max_mm:
                out[v, u] = 0
            else:
                out[v, u] = np.uint16(zq + 0.5)
    # Pass 2: silhouettes inside the box: missing and flying pixels.
    if p_edge_drop <= 0.0 and p_edge_fly <= 0.0:
        return
    u0 = max(box[0] - 1, 1)
    u1 = min(box[1] + 1, W - 1)
    v0 = max(box[2] - 1, 1)
    v1 = min(box[3] + 1, H - 1)
    for v in range(v0, v1):
        for u in range(u0, u1):
            z = zbuf[v, u]
            if not (z < np.inf) or out[v, u] == 0:
                continue
            far = z
            for k in range(4):
                if k == 0:
                    zn = zbuf[v, u - 1]
                elif k == 1:
                    zn = zbuf[v, u + 1]
                elif k == 2:
                    zn = zbuf[v - 1, u]
                else:
                    zn = zbuf[v + 1, u]
                if zn > far:
                    far = zn
            if far - z <= edge_mm:
                continue
            x = _uniform(state)
            if x < p_edge_drop:
                out[v, u] = 0
            elif x < p_edge_drop + p_edge_fly and far < max_mm:
                w = _uniform(state)
                out[v, u] = np.uint16(z + w * (far - z) + 0.5)


def depth_lut_for(focal_px: float, baseline_mm: float, subpixel: float, min_mm: float,
                  max_mm: float) -> np.ndarray:
    """Depth (uint16 mm, 0 outside [min_mm, max_mm]) of each quantised disparity index
    ``round(disparity_px * subpixel)``."""
    if subpixel <= 0:
        return np.zeros(1, dtype=np.uint16)
    fb = focal_px * baseline_mm
    n = int(np.ceil(fb / min_mm * subpixel)) + 2
    idx = np.arange(n, dtype=np.float64)
    with np.errstate(divide="ignore"):
        z = fb * subpixel / idx
    lut = np.where((z >= min_mm) & (z <= max_mm), np.floor(z + 0.5), 0.0)
    return lut.astype(np.uint16)


@kernel
def stamp_holes(out, labels, centres, radii, label_lo, label_hi):
    """Zero discs (``centres`` (K, 2) u, v px; ``radii`` (K,) px) on pixels whose label is in
    [label_lo, label_hi]: specular or dark patches the sensor cannot measure."""
    H, W = out.shape
    for k in range(centres.shape[0]):
        cu, cv, r = centres[k, 0], centres[k, 1], radii[k]
        for v in range(max(int(cv - r), 0), min(int(cv + r) + 1, H)):
            for u in range(max(int(cu - r), 0), min(int(cu + r) + 1, W)):
                if (u - cu) ** 2 + (v - cv) ** 2 <= r * r and label_lo <= labels[v, u] <= label_hi:
                    out[v, u] = 0


# -- sensor effects beyond triangulation (render.SensorModel's effect fields; off by default) ----

@kernel
def _normal(state, normal_table):
    mask = np.uint64(normal_table.shape[0] - 1)
    return normal_table[_next_u64(state) & mask]


@kernel
def depth_noise(out, seed, normal_table, sigma0_mm, sigma_per_m):
    """Add Gaussian depth noise of ``sigma0_mm + sigma_per_m · z / 1000`` mm to every measured
    pixel of ``out`` (uint16 mm): a time-of-flight camera's phase noise grows with distance (not
    with z² as a triangulating sensor's). 0 stays 0; results are kept in 1..65535."""
    H, W = out.shape
    state = np.empty(1, dtype=np.uint64)
    state[0] = np.uint64(seed) ^ np.uint64(0x2545F4914F6CDD1D)
    for v in range(H):
        for u in range(W):
            z = float(out[v, u])
            if z <= 0.0:
                continue
            x = z + (sigma0_mm + sigma_per_m * z * 0.001) * _normal(state, normal_table)
            out[v, u] = np.uint16(min(max(x + 0.5, 1.0), 65535.0))


@kernel
def multipath(zbuf, out, radius, gap_mm, full_mm, bias_mm):
    """Time-of-flight multipath: light that reaches a surface by way of a nearby surface travels
    further, so a pixel in a concavity looks farther. A pixel whose ideal depth ``zbuf`` lies
    ``h`` behind the mean ideal depth of its (2·radius+1)² neighbourhood (those within ``gap_mm``
    of it) is pushed back by ``bias_mm · min(1, h / full_mm)``: the wall around a hand, the palm
    under a raised finger, the crease between fingers. Flat surfaces at any slope (mean = own
    depth) and convex ones (mean behind) read true. Writes ``out`` (uint16 mm)."""
    H, W = zbuf.shape
    for v in range(H):
        for u in range(W):
            z = zbuf[v, u]
            if not (z < np.inf) or out[v, u] == 0:
                continue
            acc = 0.0
            n = 0
            for dv in range(-radius, radius + 1):
                vv = v + dv
                if vv < 0 or vv >= H:
                    continue
                for du in range(-radius, radius + 1):
                    uu = u + du
                    if 0 <= uu < W:
                        q = zbuf[vv, uu]
                        if abs(q - z) < gap_mm:
                            acc += q
                            n += 1
            h = z - acc / n
            if h > 0.0:
                out[v, u] = np.uint16(min(float(out[v, u]) + bias_mm * min(1.0, h / full_mm) + 0.5, 65535.0))


@kernel
def edge_blur(src, out, sigma_px, range_mm):
    """Edge-preserving smoothing (a device's spatial filter): each measured pixel becomes the
    Gaussian-weighted (``sigma_px``) mean of the measured pixels within 2σ whose depth is within
    ``range_mm`` of its own. ``src`` and ``out`` (uint16 mm) must be different arrays."""
    H, W = src.shape
    r = max(int(math.ceil(2.0 * sigma_px)), 1)
    inv = 1.0 / (2.0 * sigma_px * sigma_px)
    for v in range(H):
        for u in range(W):
            z = float(src[v, u])
            if z <= 0.0:
                out[v, u] = 0
                continue
            acc = 0.0
            wsum = 0.0
            for dv in range(-r, r + 1):
                vv = v + dv
                if vv < 0 or vv >= H:
                    continue
                for du in range(-r, r + 1):
                    uu = u + du
                    if uu < 0 or uu >= W:
                        continue
                    x = float(src[vv, uu])
                    if x > 0.0 and abs(x - z) <= range_mm:
                        w = math.exp(-(du * du + dv * dv) * inv)
                        acc += w * x
                        wsum += w
            out[v, u] = np.uint16(acc / wsum + 0.5)


@kernel
def edge_mask(zbuf, edge_mm, mask):
    """``mask`` (H, W) uint8: 1 where a 4-neighbour's ideal depth differs by more than ``edge_mm``
    (either side of a depth edge), else 0. Returns how many pixels are marked."""
    H, W = zbuf.shape
    count = 0
    for v in range(H):
        for u in range(W):
            z = zbuf[v, u]
            m = 0
            for k in range(4):
                vv, uu = v, u
                if k == 0:
                    vv = v - 1
                elif k == 1:
                    vv = v + 1
                elif k == 2:
                    uu = u - 1
                else:
                    uu = u + 1
                if 0 <= vv < H and 0 <= uu < W:
                    zn = zbuf[vv, uu]
                    if z < np.inf or zn < np.inf:
                        if not (abs(zn - z) <= edge_mm):   # inf − finite, or a jump
                            m = 1
            mask[v, u] = m
            count += m
    return count


@kernel
def edge_effects(zbuf, src, out, mask, seed, edge_mm, grow_px, band_px, p_band, fly_px, p_fly, halo_px,
                 halo_mm):
    """Silhouette effects of real depth sensors around every depth edge (``mask``, ``edge_mask``),
    from the ideal depths ``zbuf`` and the sensed depths ``src`` into ``out`` (uint16 mm; a
    different array). For a pixel whose nearest nearer surface (ideal depth more than ``edge_mm``
    in front of its own) is ``dn`` px away (Chebyshev) and nearest farther surface ``df`` px away:

    - ``grow_px`` > 0 (the nearer surface fattens, as block matching does): ``dn <= grow_px``
      takes that surface's sensed depth; ``grow_px`` < 0 (it thins): ``df <= -grow_px`` gets no
      depth;
    - a band of dropouts on the far side of the edge (coded light): ``dn <=`` a width drawn per
      pixel in [band_px / 2, band_px], with probability ``p_band``;
    - flying pixels on the far side (time of flight: a pixel sees both surfaces): ``dn <= fly_px``
      with probability ``p_fly``, a depth between the two;
    - a halo: within ``halo_px`` of either side of the edge the depth is pushed back by up to
      ``halo_mm`` (falling linearly with the distance).
    Pixels no edge can reach are copied. Deterministic for ``seed``."""
    H, W = zbuf.shape
    state = np.empty(1, dtype=np.uint64)
    state[0] = np.uint64(seed) ^ np.uint64(0x632BE59BD9B4E019)
    R = max(max(abs(grow_px), int(math.ceil(band_px))), max(fly_px, halo_px))
    # Integral image of the edge mask: a pixel with no edge within R is copied as it is.
    S = np.zeros((H + 1, W + 1), dtype=np.int32)
    for v in range(H):
        row = 0
        for u in range(W):
            row += mask[v, u]
            S[v + 1, u + 1] = S[v, u + 1] + row
    for v in range(H):
        for u in range(W):
            out[v, u] = src[v, u]
            v0, v1 = max(v - R, 0), min(v + R + 1, H)
            u0, u1 = max(u - R, 0), min(u + R + 1, W)
            if R == 0 or S[v1, u1] - S[v0, u1] - S[v1, u0] + S[v0, u0] == 0:
                continue
            z = zbuf[v, u]
            dn = R + 1
            df = R + 1
            zn = 0.0
            for vv in range(v0, v1):
                for uu in range(u0, u1):
                    d = max(abs(vv - v), abs(uu - u))
                    q = zbuf[vv, uu]
                    if q < z - edge_mm and d < dn:
                        dn = d
                        zn = float(src[vv, uu]) if src[vv, uu] > 0 else q
                    elif q > z + edge_mm and d < df:
                        df = d
            if not (z < np.inf) and dn > R:
                continue   # no surface here and none nearer close by
            x = float(src[v, u])
            if grow_px > 0 and dn <= grow_px:
                out[v, u] = np.uint16(zn + 0.5)
                continue
            if grow_px < 0 and df <= -grow_px:
                out[v, u] = 0
                continue
            if band_px > 0.0 and dn <= R and dn <= band_px * (0.5 + 0.5 * _uniform(state)):
                if _uniform(state) < p_band:
                    out[v, u] = 0
                    continue
            if fly_px > 0 and dn <= fly_px and x > 0.0 and _uniform(state) < p_fly:
                w = _uniform(state)
                out[v, u] = np.uint16(zn + w * (x - zn) + 0.5)
                continue
            if halo_px > 0 and x > 0.0:
                d = min(dn, df)
                if d <= halo_px:
                    out[v, u] = np.uint16(min(x + halo_mm * (halo_px + 1 - d) / halo_px + 0.5, 65535.0))


@kernel
def oblique_holes(zbuf, out, fx, fy, seed, cos_min, p_max, edge_mm):
    """Holes where the surface turns away from the camera: too little of the emitted light
    comes back. The surface normal is taken from the ideal depths' gradient; where the cosine
    between it and the viewing axis is below ``cos_min`` a pixel has no depth with probability
    ``p_max · (cos_min − cos) / cos_min``. Pixels at a depth edge (a neighbour more than
    ``edge_mm`` away) are left to the edge effects."""
    H, W = zbuf.shape
    state = np.empty(1, dtype=np.uint64)
    state[0] = np.uint64(seed) ^ np.uint64(0x9E6C63D0676A9A99)
    for v in range(1, H - 1):
        for u in range(1, W - 1):
            z = zbuf[v, u]
            if not (z < np.inf) or out[v, u] == 0:
                continue
            l, r, t, b = zbuf[v, u - 1], zbuf[v, u + 1], zbuf[v - 1, u], zbuf[v + 1, u]
            if not (abs(l - z) <= edge_mm and abs(r - z) <= edge_mm and abs(t - z) <= edge_mm
                    and abs(b - z) <= edge_mm):
                continue
            # dz per mm across the surface: a pixel spans z / f mm there.
            gx = (r - l) * 0.5 * fx / z
            gy = (b - t) * 0.5 * fy / z
            c = 1.0 / math.sqrt(1.0 + gx * gx + gy * gy)
            if c < cos_min and _uniform(state) < p_max * (cos_min - c) / cos_min:
                out[v, u] = 0


@kernel
def smooth_field(seed, cell_px, H, W):
    """(H, W) a smooth random field in [0, 1]: uniform values on a grid of ``cell_px`` px,
    interpolated bilinearly (blotches about a cell wide). Deterministic for ``seed``."""
    gh, gw = int(H / cell_px) + 2, int(W / cell_px) + 2
    state = np.empty(1, dtype=np.uint64)
    state[0] = np.uint64(seed) ^ np.uint64(0xD1B54A32D192ED03)
    g = np.empty((gh, gw))
    for i in range(gh):
        for j in range(gw):
            g[i, j] = _uniform(state)
    field = np.empty((H, W), dtype=np.float32)
    for v in range(H):
        fv = v / cell_px
        i = int(fv)
        a = fv - i
        for u in range(W):
            fu = u / cell_px
            j = int(fu)
            b = fu - j
            field[v, u] = ((1 - a) * ((1 - b) * g[i, j] + b * g[i, j + 1])
                           + a * ((1 - b) * g[i + 1, j] + b * g[i + 1, j + 1]))
    return field
