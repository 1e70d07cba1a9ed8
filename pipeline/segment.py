"""Hand localisation and the metric crop around it, as at run time (no ground truth).

1. Candidate blobs and their hand score. On a subsampled grid (every ``step``-th pixel), a grid
   pixel is *solid* when most of its step×step cell (``solid_fraction``) measures within
   ``continuity_mm / 2`` of it; flying pixels at a depth edge and speckle are not. Depth bins
   (10 mm) with ``min_support`` solid pixels seed flood fills, nearest bin first, over
   depth-continuous pixels (``continuity_mm``) within ``band_mm`` behind the bin; each pixel joins
   the first blob that reaches it. A blob of at least ``min_pixels`` grid pixels and at most
   ``max_area_m2`` (a wall, a body) is a candidate, scored as a hand by four factors in [0, 1]:

   - *area*: the metric area (each grid pixel covers (step·z/f)² mm²) of the solid pixels of its
     near part (within ``com_band_mm`` of its bin, the hand rather than the arm), over
     ``hand_area_cm2`` (a hand at its smallest: a fist, a hand edge-on), capped at 1;
   - *ends freely*: ``(1 + free) / 2``, where ``free`` is the share of the near part's outline
     that is a depth edge (no depth, or a jump) rather than a surface going on (a body or the arm
     the band cut, the image border). A hand held up ends in depth edges but at the wrist; a body,
     or an arm coming at the camera at the edge of the view, goes on;
   - *nearness*: ``exp(-(z - z_nearest) / depth_scale_mm)`` behind the nearest candidate (the hand
     is held in front of the body);
   - *not convex*: the near part's isoperimetric ratio, outline² / area in grid units, with its
     holes filled (outline: the 4-neighbour pixel sides facing the outside; area: its grid pixels
     and its holes; a hole is no depth inside the blob, such as a stereo sensor's texture holes,
     which would otherwise give a ball a hand's outline). A disc has about 64/π ≈ 20
     (8r sides around πr² pixels) and any convex blob 16–30; a hand, with its fingers and the
     notches between them, 50–200 (a fist with its wrist about 30–50). The factor rises linearly
     from ``convex_factor`` at ``convex_ratio`` to 1 at ``hand_ratio``: a cup, a ball, a head or
     the other hand's fist beside the hand, which may end as freely and lie as near, scores less
     than the hand. (Tracking's share of the best still compares area × ends freely alone, so a
     fist that is tracked stays tracked.)

   The best score wins. Pieces of one hand (fingers cut off the palm by a depth jump) have their
   centres within one crop cube of the winner's: the nearest of them gives the centre.
2. Tracking (``track``, a stream of frames): the candidate whose centre lies within
   ``track_radius_mm`` of the last frame's hand, with area × ends-freely at least
   ``track_min_score`` and a score at least ``track_share`` of the best, is taken instead (the hand
   stays the hand when another blob scores about as well); else the full search decides. A frame
   with no hand forgets it; :meth:`HandLocator.reset` too (a new stream, independent frames).
3. The centre: the mean of the chosen blob's near part, refined a few times as the mean of the
   valid pixels inside a metric cube around the current centre (the usual refinement of
   DeepPrior-style pipelines). The refinement takes the pixels of the chosen blob, of the piece
   that gives the centre, of smaller candidates in the cube (pieces of the hand, under
   ``hand_area_cm2``) and of fragments under ``min_pixels`` (or of no blob), never those of
   another thing big enough to be a candidate or a body (a head, a cup beside the hand).
   A hand is at the end of its arm: the near part is walked breadth first from where it is cut
   (beside the image border, or beside a depth-continuous surface outside it: the arm going on,
   a body), and its far end is the cell most steps away. When the near part's mean lies farther
   than ``arm_reach_mm`` from that end (a forearm lying in the near part, a hand pointing away
   with the forearm at the camera), the mean is on the arm: the centre is the mean of the near
   part within ``hand_reach_mm`` of the end, and the refinement stays within ``wrist_reach_mm``
   of it (``last_info["arm"]`` is 1).
4. The crop: the cube (``cube_mm`` on a side, centred on the hand) projected into the image,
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
    """Hand localisation settings (mm, pixels, cm²); the module docstring says how each is used."""

    z_min_mm: float = 150.0
    z_max_mm: float = 1500.0
    band_mm: float = 200.0       # a blob: depth-continuous pixels this far behind its seed bin
    com_band_mm: float = 120.0   # its near part (the hand, not the arm): pixels this far behind the seed bin
    continuity_mm: float = 40.0
    step: int = 4
    min_support: int = 3         # solid grid pixels in a depth bin for the bin to seed blobs
    min_pixels: int = 40         # grid pixels in a blob for it to be a candidate at all
    max_area_m2: float = 0.3     # a larger blob is a wall or a body, not a hand (hand + arm: < 0.15)
    cube_mm: float = 300.0
    refine_iters: int = 3
    # The hand score of a blob: area × ends freely × nearness × not convex (module docstring, 1.).
    solid_fraction: float = 0.5  # of a grid pixel's step×step cell within continuity/2 of it to be a
    #                              surface (a seed); flying pixels and speckle are not
    hand_area_cm2: float = 60.0  # near-part area of a whole hand at its smallest (a fist, a hand edge-on);
    #                              a smaller blob scores in proportion (speckle: a few cm²)
    depth_scale_mm: float = 150.0  # nearness: the score falls by 1/e per this much behind the nearest blob
    convex_ratio: float = 20.0   # not convex: outline²/area of a disc (the factor convex_factor) ...
    hand_ratio: float = 60.0     # ... and of an open hand (the factor 1); linear between, clipped
    convex_factor: float = 0.3
    # A hand at the end of its arm (module docstring, 3.): the near part's mean farther than this
    # from the near part's far end is on the arm (a palm's centre is 100-130 mm from the fingertips
    # of an adult hand, up to ~160 for the biggest) ...
    arm_reach_mm: float = 160.0
    hand_reach_mm: float = 120.0   # ... and the hand is then the near part within this of that end;
    wrist_reach_mm: float = 240.0  # the refinement after that stays within this of the end (the hand and
    #                                its wrist, as the cube holds them when the arm is not in the near part)
    # Tracking (module docstring, 2.): a stream looks near the last frame's hand first.
    track: bool = True
    track_radius_mm: float = 100.0  # how far the hand's centre moves between frames (3 m/s at 30 fps)
    track_min_score: float = 0.5    # area × ends-freely a blob there needs to be taken
    track_share: float = 0.7        # ... and its score this share of the best blob's: tracking breaks near-ties,
    #                                 it never holds on to something clearly less like a hand


DEFAULT_LOCATE = LocateConfig()

#: Depth bins of the seed order, mm.
BIN_MM = 10.0
#: What ``HandLocator.last_info`` holds, in this order (the chosen blob; ``blobs``: candidates scored).
INFO_FIELDS = ("score", "near_area_cm2", "free", "z_near_mm", "tracked", "pixels", "area_cm2", "blobs", "arm")


@kernel
def _solid_order(depth, z_min, z_max, cont, step, solid_fraction, label, seed_bin, order, bins):
    """Find the solid grid pixels (every ``step``-th pixel) in range and sort them by depth bin.

    A grid pixel is solid when at least ``solid_fraction`` of its step×step cell measures within
    ``cont / 2`` of it: a surface. Flying pixels at a depth edge and sparse speckle have cells of no
    depth or of other depths. Fills ``order`` with their flat indices ``gv * gw + gu``, bin after bin
    of ``BIN_MM``; bin b is ``order[bins[1, b]:bins[1, b + 1]]`` and holds ``bins[0, b]`` pixels.
    ``label`` is reset to -1 (no blob)."""
    H, W = depth.shape
    gh, gw = (H + step - 1) // step, (W + step - 1) // step
    nbins = bins.shape[1] - 1
    bins[:, :] = 0
    half = cont / 2.0
    for gv in range(gh):
        for gu in range(gw):
            label[gv, gu] = -1
            seed_bin[gv, gu] = -1
            d = float(depth[gv * step, gu * step])
            if not (z_min <= d < z_max):
                continue
            v0, u0 = gv * step, gu * step
            v1, u1 = min(v0 + step, H), min(u0 + step, W)
            same = 0
            for v in range(v0, v1):
                for u in range(u0, u1):
                    x = float(depth[v, u])
                    if x > 0 and abs(x - d) <= half:
                        same += 1
            b = min(int((d - z_min) / BIN_MM), nbins - 1)
            bins[0, b] += 1
            seed_bin[gv, gu] = b if same >= solid_fraction * (v1 - v0) * (u1 - u0) else -2 - b
    total = 0
    for b in range(nbins):
        bins[1, b] = total
        bins[2, b] = total
        total += bins[0, b]
    bins[1, nbins] = total
    for gv in range(gh):
        for gu in range(gw):
            b = seed_bin[gv, gu]
            if b != -1:
                b = b if b >= 0 else -2 - b
                order[bins[2, b]] = gv * gw + gu
                bins[2, b] += 1


#: Columns of the candidate table (one row per blob that passes the gates, in sweep order; ``_M``: its
#: near part's grid pixels).
_X, _Y, _Z, _ZNEAR, _N, _AREA, _NEAR, _EDGE, _CUT, _SCORE, _M, _K, _V0, _V1, _U0, _U1 = range(16)
_CANDIDATE_COLUMNS = 16


@kernel(inline="always")
def _neighbour(v, u, q):
    """The ``q``-th (0..3) 4-neighbour of grid pixel (v, u): up, down, left, right."""
    if q == 0:
        return v - 1, u
    if q == 1:
        return v + 1, u
    if q == 2:
        return v, u - 1
    return v, u + 1


# The localiser is two kernels, called one after the other (HandLocator.locate): the blobs, then the
# choice among them. They compile apart, each with its callees, so that a first run can compile them
# in two processes at once (hhpe.pipeline.warmup).
@kernel
def _blobs(depth, fx, fy, cx, cy, z_min, z_max, band, com_band, cont, step, min_support, min_pixels,
           max_area_mm2, solid_fraction, label, seed_bin, queue, order, bins, table, keep, out, info):
    """The candidate blobs into ``table`` (R, _CANDIDATE_COLUMNS: a row per blob that passes the
    gates, in sweep order); returns how many. ``label`` gets each grid pixel's blob, ``keep``
    (gh·gw,) int8 whether the refinement may take a blob's pixels; ``out`` and ``info`` are
    cleared."""
    H, W = depth.shape
    gh, gw = (H + step - 1) // step, (W + step - 1) // step
    nbins = bins.shape[1] - 1
    _solid_order(depth, z_min, z_max, cont, step, solid_fraction, label, seed_bin, order, bins)
    info[:] = 0.0
    out[:] = 0.0
    cell_mm2 = step * step / (fx * fy)   # × z²: the area a grid pixel covers at depth z
    rows = 0
    k = 0
    for b in range(nbins):
        if bins[0, b] < min_support:
            continue
        z_near = z_min + BIN_MM * b
        z_far = z_near + band
        z_com = z_near + com_band
        for j in range(bins[1, b], bins[1, b + 1]):
            sv, su = order[j] // gw, order[j] % gw
            if label[sv, su] >= 0:
                continue
            # Flood fill over depth-continuous neighbours within the band.
            head, tail = 0, 1
            queue[0, 0], queue[0, 1] = sv, su
            label[sv, su] = k
            m = 0
            bv0, bv1, bu0, bu1 = gh, -1, gw, -1
            sx = sy = sz = 0.0
            area = near_area = 0.0
            while head < tail:
                v, u = queue[head, 0], queue[head, 1]
                head += 1
                dv = float(depth[v * step, u * step])
                area += dv * dv
                if dv < z_com:
                    m += 1
                    bv0, bv1, bu0, bu1 = min(bv0, v), max(bv1, v), min(bu0, u), max(bu1, u)
                    sx += (u * step - cx) * dv / fx
                    sy += (v * step - cy) * dv / fy
                    sz += dv
                    if seed_bin[v, u] >= 0:
                        near_area += dv * dv
                for q in range(4):
                    nv, nu = _neighbour(v, u, q)
                    if nv < 0 or nv >= gh or nu < 0 or nu >= gw or label[nv, nu] >= 0:
                        continue
                    dn = float(depth[nv * step, nu * step])
                    if dn < z_near or dn >= z_far or abs(dn - dv) > cont:
                        continue
                    label[nv, nu] = k
                    queue[tail, 0], queue[tail, 1] = nv, nu
                    tail += 1
            n = tail
            area *= cell_mm2
            near_area *= cell_mm2
            # Fragments too small to be judged on their own (a finger cut off, speckle) may join the
            # hand's refinement; a blob big enough to be a thing of its own (a candidate, a body) may not.
            keep[k] = 1 if n < min_pixels else 0
            if n < min_pixels or m == 0 or area > max_area_mm2:
                k += 1
                continue
            # Ends freely: the share of the near part's outline that is a depth edge (no depth, or a
            # jump), not a surface that goes on (the arm, a body cut by the band) or the image border.
            edge = cut = 0
            for i in range(tail):
                v, u = queue[i, 0], queue[i, 1]
                dv = float(depth[v * step, u * step])
                if dv >= z_com:
                    continue
                for q in range(4):
                    nv, nu = _neighbour(v, u, q)
                    if nv < 0 or nv >= gh or nu < 0 or nu >= gw:
                        cut += 1
                        continue
                    dn = float(depth[nv * step, nu * step])
                    if label[nv, nu] == k and dn < z_com:
                        continue
                    if dn <= 0 or abs(dn - dv) > cont:
                        edge += 1
                    else:
                        cut += 1
            if rows == table.shape[0]:
                k += 1
                continue
            t = table[rows]
            t[_X], t[_Y], t[_Z] = sx / m, sy / m, sz / m
            t[_ZNEAR], t[_N], t[_AREA], t[_NEAR], t[_EDGE], t[_CUT] = z_near, n, area, near_area, edge, cut
            t[_M], t[_K] = m, k
            t[_V0], t[_V1], t[_U0], t[_U1] = bv0, bv1, bu0, bu1
            rows += 1
            k += 1
    return rows


@kernel
def _choose(depth, fx, fy, cx, cy, com_band, cont, step, cube_half, iters, hand_area_mm2, depth_scale,
            convex_ratio, hand_ratio, convex_factor, arm_reach, hand_reach, wrist_reach, tracking, last,
            track_radius, track_min_score, track_share, rows, label, seed_bin, queue, table, keep, out, info):
    """Centre (x, y, z) mm of the best-scoring of ``_blobs``' ``rows`` candidates into ``out``;
    returns its grid pixels (0: none).

    ``last`` (3,) mm: the hand's centre in the previous frame, used when ``tracking``. ``seed_bin``
    and ``queue`` are scratch from here on. ``info`` (len(INFO_FIELDS),) describes the chosen one."""
    H, W = depth.shape
    # Score every candidate: near-part area (up to a hand's) × how freely it ends × how near it is.
    best = best_t = -1.0
    pick = pick_t = -1
    for j in range(rows):
        r = table[j]
        free = r[_EDGE] / max(r[_EDGE] + r[_CUT], 1.0)
        # A hand touching the body loses much of its free outline: the outline alone at most halves.
        shape = min(r[_NEAR] / hand_area_mm2, 1.0) * 0.5 * (1.0 + free)
        ratio = (r[_EDGE] + r[_CUT]) ** 2 / max(r[_M], 1.0)
        if ratio > convex_ratio:     # filling holes only shortens the outline and adds area
            ratio = _filled_ratio(depth, step, label, int(r[_K]), r[_ZNEAR] + com_band, int(r[_V0]), int(r[_V1]),
                                  int(r[_U0]), int(r[_U1]), seed_bin, queue)
        t = min(max((ratio - convex_ratio) / max(hand_ratio - convex_ratio, 1e-9), 0.0), 1.0)
        not_convex = convex_factor + (1.0 - convex_factor) * t
        score = shape * not_convex * np.exp(-(r[_ZNEAR] - table[0, _ZNEAR]) / depth_scale)
        r[_SCORE] = score
        if score > best:
            best, pick = score, j
        if tracking and shape > best_t:
            dx, dy, dz = r[_X] - last[0], r[_Y] - last[1], r[_Z] - last[2]
            if dx * dx + dy * dy + dz * dz <= track_radius * track_radius:
                best_t, pick_t = shape, j
    info[7] = rows
    tracked = False
    if pick_t >= 0 and best_t >= track_min_score and table[pick_t, _SCORE] >= track_share * best:
        pick, tracked = pick_t, True
    if pick < 0:
        return 0
    # Pieces of one hand (fingers cut off the palm by a depth jump) have centres within one crop cube:
    # the nearest of them (of two in one bin, the bigger) gives the centre, as it did in training.
    w = table[pick]
    rep = pick
    for j in range(rows):
        r = table[j]
        if abs(r[_X] - w[_X]) > cube_half or abs(r[_Y] - w[_Y]) > cube_half or abs(r[_Z] - w[_Z]) > cube_half:
            continue
        q = table[rep]
        if r[_ZNEAR] < q[_ZNEAR] or (r[_ZNEAR] == q[_ZNEAR] and r[_N] > q[_N]):
            rep = j
    r = table[rep]
    out[0], out[1], out[2] = r[_X], r[_Y], r[_Z]
    info[0], info[1], info[2] = w[_SCORE], w[_NEAR] / 100.0, w[_EDGE] / max(w[_EDGE] + w[_CUT], 1.0)
    info[3], info[4], info[5], info[6] = r[_ZNEAR], 1.0 if tracked else 0.0, r[_N], w[_AREA] / 100.0
    n_out = int(r[_N])
    z_com = r[_ZNEAR] + com_band
    # The refinement takes the winner, the piece that gives the centre and the smaller pieces in
    # the cube (fingers cut off), never another thing big enough to be judged on its own (a head,
    # a cup beside the hand, the body behind it).
    keep[int(w[_K])] = 1
    keep[int(r[_K])] = 1
    for j in range(rows):
        q = table[j]
        if abs(q[_X] - w[_X]) <= cube_half and abs(q[_Y] - w[_Y]) <= cube_half and \
                abs(q[_Z] - w[_Z]) <= cube_half and q[_NEAR] < hand_area_mm2:
            keep[int(q[_K])] = 1
    # A hand is at the end of its arm: when the near part's mean lies farther than ``arm_reach`` from
    # the near part's far end (the cell farthest, along the blob, from where it is cut: the arm going
    # on behind the near part, the image border), the mean is on the arm; the hand is the near part
    # within ``hand_reach`` of that end.
    arm = _arm_end(depth, fx, fy, cx, cy, step, cont, int(r[_K]), z_com, int(r[_V0]), int(r[_V1]), int(r[_U0]),
                   int(r[_U1]), label, seed_bin, queue, out, arm_reach, hand_reach)
    info[8] = 1.0 if arm else 0.0
    end_x, end_y, end_z = out[3], out[4], out[5]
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
                if d <= 0 or abs(d - zc) > cube_half or d >= z_com:
                    continue
                lab = label[v // step, u // step]
                if lab >= 0 and keep[lab] == 0:
                    continue
                x = (u - cx) * d / fx
                y = (v - cy) * d / fy
                if abs(x - out[0]) > cube_half or abs(y - out[1]) > cube_half:
                    continue
                if arm and (x - end_x) ** 2 + (y - end_y) ** 2 + (d - end_z) ** 2 > wrist_reach * wrist_reach:
                    continue
                n += 1
                sx += x
                sy += y
                sz += d
        if n == 0:
            break
        out[0], out[1], out[2] = sx / n, sy / n, sz / n
    return n_out


@kernel
def _filled_ratio(depth, step, label, k, z_com, v0, v1, u0, u1, mark, queue):
    """Outline² / area (grid units) of blob ``k``'s near part (cells nearer than ``z_com``, inside the
    box rows ``v0..v1``, columns ``u0..u1``) with its holes filled.

    Holes (no depth inside the blob: a stereo sensor's texture holes, dropouts) would add outline
    and make a ball as "non-convex" as a hand; a hole is a cell of the box outside the near part
    that the box's border does not reach, 4-connected, through other such cells. ``mark`` (gh, gw)
    int32 and ``queue`` (gh·gw, 2) are scratch."""
    for gv in range(v0, v1 + 1):
        for gu in range(u0, u1 + 1):
            if label[gv, gu] == k and float(depth[gv * step, gu * step]) < z_com:
                mark[gv, gu] = 1
            else:
                mark[gv, gu] = 0
    # The outside: what the box's border reaches (mark 2); what stays 0 is a hole.
    tail = 0
    for gv in range(v0, v1 + 1):
        for gu in range(u0, u1 + 1):
            if mark[gv, gu] == 0 and (gv == v0 or gv == v1 or gu == u0 or gu == u1):
                mark[gv, gu] = 2
                queue[tail, 0], queue[tail, 1] = gv, gu
                tail += 1
    head = 0
    while head < tail:
        v, u = queue[head, 0], queue[head, 1]
        head += 1
        for q in range(4):
            nv, nu = _neighbour(v, u, q)
            if v0 <= nv <= v1 and u0 <= nu <= u1 and mark[nv, nu] == 0:
                mark[nv, nu] = 2
                queue[tail, 0], queue[tail, 1] = nv, nu
                tail += 1
    outline = 0
    for gv in range(v0, v1 + 1):
        for gu in range(u0, u1 + 1):
            if mark[gv, gu] != 1:
                continue
            for q in range(4):
                nv, nu = _neighbour(gv, gu, q)
                if nv < v0 or nv > v1 or nu < u0 or nu > u1 or mark[nv, nu] == 2:
                    outline += 1
    area = (v1 - v0 + 1) * (u1 - u0 + 1) - tail     # the near part and its holes
    return outline * outline / max(area, 1)


@kernel
def _arm_end(depth, fx, fy, cx, cy, step, cont, k, z_com, v0, v1, u0, u1, label, hops, queue, out, arm_reach,
             hand_reach):
    """Move ``out[:3]`` (blob ``k``'s near-part mean, mm) onto the hand when it lies on the arm.

    The near part (cells of ``label == k`` nearer than ``z_com``, within rows ``v0..v1`` and columns
    ``u0..u1``) is walked breadth first from
    where it is cut (a cell beside the image border, or beside a depth-continuous surface outside
    the near part: the arm going on, a body it touches). Its far end is the cell most steps away.
    When the mean lies farther than ``arm_reach`` mm from that end, ``out[:3]`` becomes the mean of
    the near part within ``hand_reach`` mm of it and True is returned; ``out[3:6]`` holds the end.
    A near part that is nowhere cut, or whose mean is near its end, is left as it is (False).
    ``hops`` (gh, gw) int32 and ``queue`` (gh·gw, 2) are scratch."""
    gh, gw = label.shape
    for gv in range(v0, v1 + 1):
        for gu in range(u0, u1 + 1):
            inside = label[gv, gu] == k and float(depth[gv * step, gu * step]) < z_com
            hops[gv, gu] = -1 if inside else -2
    tail = 0
    for gv in range(v0, v1 + 1):
        for gu in range(u0, u1 + 1):
            if hops[gv, gu] != -1:
                continue
            dv = float(depth[gv * step, gu * step])
            for q in range(4):
                nv, nu = _neighbour(gv, gu, q)
                if nv < 0 or nv >= gh or nu < 0 or nu >= gw:
                    cut = True
                else:
                    dn = float(depth[nv * step, nu * step])
                    out_near = nv < v0 or nv > v1 or nu < u0 or nu > u1 or hops[nv, nu] == -2
                    cut = out_near and dn > 0 and abs(dn - dv) <= cont
                if cut:
                    hops[gv, gu] = 0
                    queue[tail, 0], queue[tail, 1] = gv, gu
                    tail += 1
                    break
    if tail == 0:
        return False
    head = 0
    far = 0
    while head < tail:
        v, u = queue[head, 0], queue[head, 1]
        far = head
        head += 1
        for q in range(4):
            nv, nu = _neighbour(v, u, q)
            if v0 <= nv <= v1 and u0 <= nu <= u1 and hops[nv, nu] == -1:
                hops[nv, nu] = hops[v, u] + 1
                queue[tail, 0], queue[tail, 1] = nv, nu
                tail += 1
    v, u = queue[far, 0], queue[far, 1]
    d = float(depth[v * step, u * step])
    ex, ey, ez = (u * step - cx) * d / fx, (v * step - cy) * d / fy, d
    out[3], out[4], out[5] = ex, ey, ez
    if (out[0] - ex) ** 2 + (out[1] - ey) ** 2 + (out[2] - ez) ** 2 <= arm_reach * arm_reach:
        return False
    n = 0
    sx = sy = sz = 0.0
    for gv in range(v0, v1 + 1):
        for gu in range(u0, u1 + 1):
            if hops[gv, gu] == -2:
                continue
            d = float(depth[gv * step, gu * step])
            x, y = (gu * step - cx) * d / fx, (gv * step - cy) * d / fy
            if (x - ex) ** 2 + (y - ey) ** 2 + (d - ez) ** 2 <= hand_reach * hand_reach:
                n += 1
                sx += x
                sy += y
                sz += d
    out[0], out[1], out[2] = sx / n, sy / n, sz / n     # n >= 1: the end itself
    return True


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
    """Finds the hand and crops it; owns its scratch buffers (one per thread, one per stream).

    It remembers where the hand was (with ``config.track``): call :meth:`reset` when the frames
    that follow are not a continuation of the last ones (a new stream, a jump in a replay, frames
    drawn independently).
    """

    def __init__(self, config: LocateConfig = DEFAULT_LOCATE, size: int = 64) -> None:
        self.config = config
        self.size = size
        self._label = np.zeros((1, 1), dtype=np.int32)
        self._seed_bin = np.zeros((1, 1), dtype=np.int32)
        self._queue = np.zeros((1, 2), dtype=np.int64)
        self._order = np.zeros(1, dtype=np.int64)
        nbins = int((config.z_max_mm - config.z_min_mm) / BIN_MM) + 1
        self._bins = np.zeros((3, nbins + 1), dtype=np.int64)
        self._table = np.zeros((1, _CANDIDATE_COLUMNS))
        self._keep = np.zeros(1, dtype=np.int8)
        self._out = np.zeros(6)
        self._info = np.zeros(len(INFO_FIELDS))
        self._last = np.zeros(3)
        self._has_last = False

    def reset(self) -> None:
        """Forget where the hand was: the next frame is searched in full."""
        self._has_last = False

    @property
    def last_info(self) -> dict[str, float]:
        """What the last :meth:`locate` chose (``INFO_FIELDS``: its score, near-part area cm²,
        ends-freely share, seed depth mm, whether the tracked search gave it, grid pixels,
        area cm², candidates scored, 1 when the hand was found at the end of an arm); all 0 but
        ``blobs`` when it found no hand."""
        return dict(zip(INFO_FIELDS, self._info.tolist(), strict=True))

    def locate(self, depth_mm: np.ndarray, intrinsics: Intrinsics) -> np.ndarray | None:
        """Centre of the hand (3,) mm, camera frame, or None when there is no hand.

        Raises:
            DepthFrameError: ``depth_mm`` is not a uint16 image of the intrinsics' size (:func:`check_depth`).
        """
        check_depth(depth_mm, intrinsics)
        c = self.config
        H, W = depth_mm.shape
        gh, gw = (H + c.step - 1) // c.step, (W + c.step - 1) // c.step
        if self._label.shape != (gh, gw):
            self._label = np.zeros((gh, gw), dtype=np.int32)
            self._seed_bin = np.zeros((gh, gw), dtype=np.int32)
            self._queue = np.zeros((gh * gw, 2), dtype=np.int64)
            self._order = np.zeros(gh * gw, dtype=np.int64)
            self._table = np.zeros((gh * gw // max(c.min_pixels, 1) + 1, _CANDIDATE_COLUMNS))
            self._keep = np.zeros(gh * gw + 1, dtype=np.int8)
        K = intrinsics
        tracking = c.track and self._has_last
        rows = _blobs(depth_mm, K.fx, K.fy, K.cx, K.cy, c.z_min_mm, c.z_max_mm, c.band_mm, c.com_band_mm,
                      c.continuity_mm, c.step, c.min_support, c.min_pixels, c.max_area_m2 * 1e6, c.solid_fraction,
                      self._label, self._seed_bin, self._queue, self._order, self._bins, self._table, self._keep,
                      self._out, self._info)
        n = _choose(depth_mm, K.fx, K.fy, K.cx, K.cy, c.com_band_mm, c.continuity_mm, c.step, c.cube_mm / 2,
                    c.refine_iters, c.hand_area_cm2 * 100.0, c.depth_scale_mm, c.convex_ratio, c.hand_ratio,
                    c.convex_factor, c.arm_reach_mm, c.hand_reach_mm, c.wrist_reach_mm, tracking, self._last,
                    c.track_radius_mm, c.track_min_score, c.track_share, rows, self._label, self._seed_bin,
                    self._queue, self._table, self._keep, self._out, self._info)
        centre = self._out[:3]
        if n == 0 or not np.all(np.isfinite(centre)) or centre[2] <= 0:
            self._has_last = False
            return None
        self._last[:] = centre
        self._has_last = True
        return centre.copy()

    def crop(self, depth_mm: np.ndarray, intrinsics: Intrinsics, centre_mm: np.ndarray,
             out: np.ndarray | None = None, fine: np.ndarray | None = None,
             cube_mm: float | None = None) -> HandCrop:
        """The normalised cube crop around ``centre_mm`` (into ``out``, else a new ``size``² array);
        with ``fine`` (an (F, F) float32 array), the same cube also at F×F, as ``HandCrop.fine``.
        ``cube_mm``: the cube's side (default ``config.cube_mm``; a bigger hand, a bigger cube)."""
        if out is None:
            out = np.empty((self.size, self.size), dtype=np.float32)
        K = intrinsics
        c = np.asarray(centre_mm, dtype=np.float64)
        cube = self.config.cube_mm if cube_mm is None else float(cube_mm)
        crop_cube(depth_mm, K.fx, K.fy, K.cx, K.cy, c, cube / 2, out)
        if fine is not None:
            crop_cube(depth_mm, K.fx, K.fy, K.cx, K.cy, c, cube / 2, fine)
        return HandCrop(c, out, cube, K, fine)

    def __call__(self, depth_mm: np.ndarray, intrinsics: Intrinsics) -> HandCrop | None:
        centre = self.locate(depth_mm, intrinsics)
        return None if centre is None else self.crop(depth_mm, intrinsics, centre)
