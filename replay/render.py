"""Synthetic labelled depth frames: a hand of tapered capsules, a palm volume, a forearm (with
its sleeve, ``ArmShape``), an optional scene (wall, table, the rest of the body, clutter,
distractors), ray-cast in numba, then a sensor model (structured light as NYU's Kinect, active
stereo as an OAK-D, or any ``SensorModel``: coded light, time of flight, passive stereo, whose
extra effects are described in docs/renderer.md).

Labels are exact: the joints that placed the geometry, plus a per-pixel part image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import DEFAULT_SHAPE, HandShape
from hhpe.models.hand_kernels import forward_kinematics_nb
from hhpe.replay import render_kernels as rk

# Part labels of the label image (uint8). 1..20: the bone ending at joint k (hand.BONES order,
# child index); PALM_FILL: the extra palm volume; then arm, body and scene.
PALM_FILL = 21
FOREARM = 22
SLEEVE = 23
BODY = 30
TABLE = 31
WALL = 32
CLUTTER = 33
DISTRACTOR = 34  # something at the hand's depth, beside it
OCCLUDER = 35    # something between the camera and the hand
HAND_LABELS = (1, PALM_FILL)  # inclusive range of labels that are the hand itself

#: The palm volume of a right hand in the hand frame (x radial, y distal, z palmar), mm at scale
#: 1: round cones (a, ra, b, rb) and their labels. It is rigid, like the six layer-0 joints it
#: surrounds; a left hand's is its mirror image (z negated, ``palm_primitives``).
PALM_PRIMS_HAND_MM = np.array([
    # metacarpals from the carpus to the MCPs (labelled as the palm bone of their finger)
    [14.0, 15.0, 0.0, 13.0, 23.0, 86.0, 0.0, 10.0],
    [2.0, 15.0, 0.0, 13.0, 0.0, 90.0, 0.0, 10.5],
    [-10.0, 15.0, 1.0, 12.5, -19.0, 84.0, 1.0, 9.8],
    [-20.0, 15.0, 2.0, 12.0, -35.0, 74.0, 3.0, 8.8],
    # thenar eminence up to the thumb CMC, on the palm side
    [12.0, 10.0, 6.0, 15.0, 24.0, 26.0, 10.0, 12.5],
    # carpus across the wrist, hypothenar along the little-finger side
    [15.0, 8.0, 0.0, 15.0, -15.0, 8.0, 0.0, 15.0],
    [-20.0, 20.0, 4.0, 13.0, -30.0, 60.0, 4.0, 11.0],
    # mid-palm and the knuckle row with the web, slightly distal to the MCPs
    [20.0, 50.0, 2.0, 13.0, -28.0, 45.0, 3.0, 12.0],
    [22.0, 92.0, 1.0, 10.5, -34.0, 79.0, 4.0, 9.0],
])
_PALM_PRIMS_LEFT_HAND_MM = PALM_PRIMS_HAND_MM * np.array([1.0, 1.0, -1.0, 1.0, 1.0, 1.0, -1.0, 1.0])


def palm_primitives(side: str, palm_scale: np.ndarray | None = None) -> np.ndarray:
    """(9, 8) the palm volume of a ``right`` or ``left`` hand in its hand frame, mm at scale 1.

    ``palm_scale`` (``HandShape.palm_scale``: width, length, thickness) stretches the cones'
    centres along the hand frame's x, y and z, as it does the layer-0 joints, and their radii by
    the thickness (a round cone's radius is the palm's half thickness there)."""
    prims = PALM_PRIMS_HAND_MM if side == "right" else _PALM_PRIMS_LEFT_HAND_MM
    if palm_scale is None or np.all(palm_scale == 1.0):
        return prims
    w, l, t = (float(x) for x in palm_scale)
    return prims * np.array([w, l, t, t, w, l, t, t])


_PALM_PRIM_LABELS = np.array([2, 3, 4, 5, 1, 21, 21, 21, 21], dtype=np.uint8)
FOREARM_RADIUS_MM = (21.0, 30.0)
FOREARM_LENGTH_MM = 260.0
#: Multipath (render_kernels.multipath): surfaces within this depth of a pixel send it indirect
#: light; a pixel this far behind its neighbourhood's mean gets the sensor's whole bias.
MULTIPATH_GAP_MM = 80.0
MULTIPATH_FULL_MM = 25.0


@dataclass(frozen=True)
class SensorModel:
    """A depth sensor's error model (see ``render_kernels.sensor``). Lengths mm, disparities px."""

    name: str
    baseline_mm: float
    subpixel: float
    sigma_disp_px: float
    shadow_side: int
    edge_mm: float = 20.0
    p_edge_drop: float = 0.3
    p_edge_fly: float = 0.2
    p_dropout: float = 0.0005
    min_mm: float = 200.0
    max_mm: float = 8000.0
    holes_per_frame: float = 1.5
    hole_radius_px: tuple[float, float] = (1.0, 3.5)
    # Effects of other sensors (render_kernels: depth_noise, multipath, edge_blur, edge_effects,
    # oblique_holes, texture_holes), applied in that order after the above; all off by default.
    tof_sigma_mm: float = 0.0        # time of flight: depth noise tof_sigma_mm + tof_sigma_per_m · z/m
    tof_sigma_per_m: float = 0.0
    multipath_mm: float = 0.0        # time of flight: concave neighbourhoods pushed back by up to this
    multipath_px: int = 4
    blur_px: float = 0.0             # the device's edge-preserving smoothing, σ px
    blur_mm: float = 20.0
    grow_px: int = 0                 # nearer surfaces fatten (> 0) or thin (< 0) at depth edges, px
    band_px: float = 0.0             # coded light: dropouts on the far side of a depth edge, px wide
    p_band: float = 0.0
    fly_px: int = 0                  # time of flight: flying pixels on the far side of an edge, px
    p_fly: float = 0.0
    halo_px: int = 0                 # depth pushed back by up to halo_mm within halo_px of an edge
    halo_mm: float = 0.0
    oblique_cos: float = 0.0         # holes where the surface's cosine to the view is below this ...
    p_oblique: float = 0.0           # ... with this probability at grazing angles
    texture_holes: float = 0.0       # passive stereo: the share of surface without texture to match
    texture_cell_px: float = 12.0

    @property
    def has_effects(self) -> bool:
        """Whether any effect beyond the triangulation model is on."""
        return bool(self.tof_sigma_mm or self.tof_sigma_per_m or self.multipath_mm or self.blur_px
                    or self.grow_px or self.band_px or self.fly_px or self.halo_px or self.p_oblique
                    or self.texture_holes)


#: Structured light (Kinect v1, NYU): projector 75 mm to the right, 1/8 px disparity steps.
KINECT = SensorModel("structured-light", baseline_mm=75.0, subpixel=8.0, sigma_disp_px=0.07,
                     shadow_side=+1, p_edge_drop=0.35, p_edge_fly=0.15, max_mm=5000.0)
#: Active stereo (OAK-D): second camera 75 mm to the left, 3 subpixel bits, fatter edges.
OAK_STEREO = SensorModel("active-stereo", baseline_mm=75.0, subpixel=8.0, sigma_disp_px=0.12,
                         shadow_side=-1, p_edge_drop=0.25, p_edge_fly=0.35, p_dropout=0.002,
                         holes_per_frame=3.0)
#: No sensor effects: the ideal z-buffer rounded to mm (for tests and label checks).
IDEAL = SensorModel("ideal", baseline_mm=75.0, subpixel=0.0, sigma_disp_px=0.0, shadow_side=0,
                    p_edge_drop=0.0, p_edge_fly=0.0, p_dropout=0.0, max_mm=65535.0,
                    holes_per_frame=0.0)

SENSORS: dict[str, SensorModel] = {"kinect": KINECT, "oak": OAK_STEREO, "ideal": IDEAL}

_NORMAL_TABLE_SIZE = 1 << 14
_NORMAL_TABLE = np.array([NormalDist().inv_cdf((i + 0.5) / _NORMAL_TABLE_SIZE)
                          for i in range(_NORMAL_TABLE_SIZE)], dtype=np.float64)


@dataclass(frozen=True)
class Scene:
    """Everything but the hand: round cones (K, 8) and planes (Q, 5: nx, ny, nz, d, z_near;
    n·p = d for depths z >= z_near)."""

    prims: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))
    prim_labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.uint8))
    planes: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    plane_labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.uint8))
    shoulder_mm: np.ndarray | None = None
    seed: int = 0  # seeds the sensor noise of a cached background (Renderer.render(cache_scene=True))

    def mirrored(self) -> Scene:
        """The same scene mirrored in the camera's x (x → −x; a plane's normal likewise)."""
        prims = self.prims.copy()
        prims[:, [0, 4]] *= -1.0
        planes = self.planes.copy()
        planes[:, 0] *= -1.0
        shoulder = None if self.shoulder_mm is None else self.shoulder_mm * np.array([-1.0, 1.0, 1.0])
        return Scene(prims, self.prim_labels, planes, self.plane_labels, shoulder, self.seed)


EMPTY_SCENE = Scene()
#: Noise realisations kept for a cached static background (see Renderer.render).
BACKGROUND_NOISE_BANK = 4
_STRAIGHT_FOREARM = np.array([0.0, -1.0, 0.0])


@dataclass(frozen=True)
class ArmShape:
    """The forearm and what covers it, mm at hand scale 1 (the renderer multiplies by the hand's
    ``scale``), as round cones along the forearm's axis from the wrist.

    ``radius_mm``: the forearm's radius at the wrist and at the elbow (its taper);
    ``width_mm``: how far two more cones, beside the axis along the hand's radial (x) direction,
    stand off it at the wrist and at the elbow: a forearm is wider than it is thick, the wrist
    most (0: a round forearm, the default); ``sleeve_from_mm``: where a sleeve begins, measured
    along the forearm from the wrist (None: a bare arm), ``sleeve_mm`` how much thicker than the
    arm it is, ``cuff_mm`` how much more its first ``CUFF_LENGTH_MM`` stand out (a cuff).
    The default is the classic renderer's round forearm."""

    radius_mm: tuple[float, float] = FOREARM_RADIUS_MM
    width_mm: tuple[float, float] = (0.0, 0.0)
    sleeve_from_mm: float | None = None
    sleeve_mm: float = 0.0
    cuff_mm: float = 0.0


CLASSIC_ARM = ArmShape()
CUFF_LENGTH_MM = 30.0
#: The forearm's cones begin this far (mm at scale 1) from the wrist, inside the carpus.
_FOREARM_START_MM = 5.0


def arm_cones(pose: np.ndarray, joints_mm: np.ndarray, forearm_dir_hand: np.ndarray, shape: HandShape,
              arm: ArmShape, forearm_length: float) -> tuple[np.ndarray, np.ndarray]:
    """(K, 8) round cones (camera frame, mm) and (K,) labels that ``arm`` adds to the forearm the
    renderer draws on the axis (``hand_cones``): the two cones beside it (``width_mm``) and the
    sleeve with its cuff. K = 0 for the classic arm."""
    from hhpe.models.rotation import quat_to_matrix

    R = quat_to_matrix(np.asarray(pose[0:4], dtype=np.float64))
    s = shape.scale
    d = R @ np.asarray(forearm_dir_hand, dtype=np.float64)
    side = R[:, 0] - (R[:, 0] @ d) * d        # the hand's radial axis, across the forearm
    side /= max(float(np.linalg.norm(side)), 1e-9)
    wrist = np.asarray(joints_mm[0], dtype=np.float64)
    a0, a1 = _FOREARM_START_MM * s, FOREARM_LENGTH_MM * forearm_length * s
    r0, r1 = arm.radius_mm[0] * s, arm.radius_mm[1] * s
    e0, e1 = arm.width_mm[0] * s, arm.width_mm[1] * s
    flanks = () if e0 == e1 == 0.0 else (-1.0, 1.0)
    cones, labels = [], []
    for k in flanks:
        cones.append([*(wrist + a0 * d + k * e0 * side), r0, *(wrist + a1 * d + k * e1 * side), r1])
        labels.append(FOREARM)
    if arm.sleeve_from_mm is not None and arm.sleeve_from_mm * s < a1:
        extra = arm.sleeve_mm * s
        # A round cone's end is a sphere: its centre one radius past where the sleeve begins, so
        # the sleeve's rounded edge starts there.
        b0 = min(max(arm.sleeve_from_mm * s, a0) + r0 + extra + arm.cuff_mm * s, a1)
        t = (b0 - a0) / max(a1 - a0, 1e-9)
        rb, eb = r0 + t * (r1 - r0), e0 + t * (e1 - e0)
        cuff_end = min(b0 + CUFF_LENGTH_MM * s, a1)
        tc = (cuff_end - a0) / max(a1 - a0, 1e-9)
        rc, ec = r0 + tc * (r1 - r0), e0 + tc * (e1 - e0)
        for k in (0.0, *flanks):
            cones.append([*(wrist + b0 * d + k * eb * side), rb + extra, *(wrist + a1 * d + k * e1 * side),
                          r1 + extra])
            labels.append(SLEEVE)
            if arm.cuff_mm > 0.0:
                cuff = extra + arm.cuff_mm * s
                cones.append([*(wrist + b0 * d + k * eb * side), rb + cuff, *(wrist + cuff_end * d + k * ec * side),
                              rc + cuff])
                labels.append(SLEEVE)
    return np.array(cones, dtype=np.float64).reshape(-1, 8), np.array(labels, dtype=np.uint8)


@dataclass(frozen=True)
class Rendered:
    """One rendered frame: ``depth_mm`` (H, W) uint16, ``labels`` (H, W) uint8 part image,
    ``joints_mm`` (21, 3) float32 camera frame."""

    depth_mm: np.ndarray
    labels: np.ndarray
    joints_mm: np.ndarray


def forearm_direction(wrist_flex_rad: float, wrist_dev_rad: float, side: str = "right") -> np.ndarray:
    """Unit vector from the wrist along the forearm, in the hand frame of a ``right`` or ``left``
    hand, for a wrist bent by ``wrist_flex_rad`` (palmar flexion positive: the hand bends
    towards its palm, so the forearm leaves towards the back, −z of a right hand) and
    ``wrist_dev_rad`` (ulnar deviation positive): ``Rz(-dev) @ Rx(flex) @ (0, -1, 0)``, its z
    negated for a left hand."""
    cf, sf = math.cos(wrist_flex_rad), math.sin(wrist_flex_rad)
    cd, sd = math.cos(wrist_dev_rad), math.sin(wrist_dev_rad)
    # Rx(flex) @ (0, -1, 0) = (0, -cf, -sf); then Rz(-dev).
    return np.array([-sd * cf, -cd * cf, -sf if side == "right" else sf])


class Renderer:
    """Renders labelled depth frames for one camera and sensor.

    Keeps its z-buffer between calls (no per-frame allocation but the output arrays); not
    thread-safe: use one Renderer per thread.
    """

    def __init__(self, intrinsics: Intrinsics, sensor: SensorModel = KINECT) -> None:
        self.intrinsics = intrinsics
        self.sensor = sensor
        self._zbuf = np.empty(intrinsics.shape, dtype=np.float32)
        self._labels = np.empty(intrinsics.shape, dtype=np.uint8)
        K = intrinsics
        self._rays = rk.ray_table(K.fx, K.fy, K.cx, K.cy, K.height, K.width)
        self._lut = rk.depth_lut_for(K.fx, sensor.baseline_mm, sensor.subpixel, sensor.min_mm,
                                     sensor.max_mm)
        self._bg_scene: Scene | None = None
        self._bg_zbuf = self._bg_labels = None
        self._bg_bank: list[np.ndarray] = []
        self._bg_sensor: SensorModel | None = None
        self._luts: dict[tuple, np.ndarray] = {}
        self._n_palm = len(PALM_PRIMS_HAND_MM)
        self._hand = np.empty((self._n_palm + 15 + 1, 8))
        self._hand_labels = np.concatenate([_PALM_PRIM_LABELS, np.arange(6, 21), [FOREARM]]).astype(np.uint8)
        self._no_labels = np.zeros(0, dtype=np.uint8)

    def hand_primitives(self, pose: np.ndarray, joints_mm: np.ndarray, forearm_dir_hand: np.ndarray,
                        shape: HandShape = DEFAULT_SHAPE, forearm_length: float = 1.0,
                        arm: ArmShape = CLASSIC_ARM) -> np.ndarray:
        """(P, 8) round cones of palm, fingers and forearm, camera frame, mm (the renderer's
        buffer, overwritten by the next call).

        ``pose``: (52,) the pose that produced ``joints_mm`` (21, 3) with ``shape``;
        ``forearm_dir_hand``: unit vector from the wrist along the forearm in the hand frame
        of ``shape``'s side (``forearm_direction``); ``forearm_length``: fraction of ``FOREARM_LENGTH_MM``;
        ``arm``: the forearm's radii (the cones beside it and a sleeve are ``arm_cones``).
        """
        rk.hand_cones(np.asarray(pose, dtype=np.float64), np.asarray(joints_mm, dtype=np.float64),
                      palm_primitives(shape.side, shape.palm_scale), shape.radii,
                      np.asarray(forearm_dir_hand, dtype=np.float64), shape.scale, arm.radius_mm[0],
                      arm.radius_mm[1], FOREARM_LENGTH_MM * forearm_length, self._hand)
        return self._hand

    def model_depth(self, prims: np.ndarray) -> np.ndarray:
        """The ideal z-buffer of ``prims`` (P, 8) round cones alone, camera frame, mm: (H, W)
        float32 depth along z, inf where no cone is; no scene, no sensor (what a perfect camera
        sees of the model). The renderer's buffer, overwritten by the next call."""
        K = self.intrinsics
        if len(self._no_labels) != len(prims):
            self._no_labels = np.zeros(len(prims), dtype=np.uint8)
        self._zbuf.fill(np.inf)
        rk.draw_cones(np.ascontiguousarray(prims, dtype=np.float64), self._no_labels, K.fx, K.fy, K.cx, K.cy,
                      self._rays, self._zbuf, self._labels)
        return self._zbuf

    def _sense(self, depth: np.ndarray, seed: np.uint64, box: np.ndarray, region: np.ndarray,
               sensor: SensorModel | None = None) -> None:
        s, K = sensor or self.sensor, self.intrinsics
        rk.sensor(self._zbuf, depth, _NORMAL_TABLE, self._lut_of(s), seed, K.fx, s.baseline_mm, s.subpixel,
                  s.sigma_disp_px, s.shadow_side, s.edge_mm, s.p_edge_drop, s.p_edge_fly, s.p_dropout,
                  s.min_mm, s.max_mm, box, region)

    def _lut_of(self, s: SensorModel) -> np.ndarray:
        if s is self.sensor:
            return self._lut
        key = (s.baseline_mm, s.subpixel, s.min_mm, s.max_mm)
        if key not in self._luts:
            if len(self._luts) > 64:
                self._luts.clear()
            self._luts[key] = rk.depth_lut_for(self.intrinsics.fx, *key)
        return self._luts[key]

    def _effects(self, depth: np.ndarray, s: SensorModel, seed: int) -> None:
        """The sensor's effects beyond triangulation (``SensorModel``'s effect fields), in place."""
        K = self.intrinsics
        seeds = np.random.SeedSequence([seed, 7]).generate_state(5, dtype=np.uint64)
        if s.tof_sigma_mm or s.tof_sigma_per_m:
            rk.depth_noise(depth, seeds[0], _NORMAL_TABLE, s.tof_sigma_mm, s.tof_sigma_per_m)
        if s.multipath_mm:
            rk.multipath(self._zbuf, depth, int(s.multipath_px), MULTIPATH_GAP_MM, MULTIPATH_FULL_MM, s.multipath_mm)
        if s.blur_px:
            src = depth.copy()
            rk.edge_blur(src, depth, s.blur_px, s.blur_mm)
        if s.grow_px or s.band_px or s.fly_px or s.halo_px:
            mask = np.empty(K.shape, dtype=np.uint8)
            if rk.edge_mask(self._zbuf, s.edge_mm, mask):
                src = depth.copy()
                rk.edge_effects(self._zbuf, src, depth, mask, seeds[1], s.edge_mm, int(s.grow_px), s.band_px,
                                s.p_band, int(s.fly_px), s.p_fly, int(s.halo_px), s.halo_mm)
        if s.p_oblique:
            rk.oblique_holes(self._zbuf, depth, K.fx, K.fy, seeds[2], s.oblique_cos, s.p_oblique, s.edge_mm)
        if s.texture_holes:
            field = rk.smooth_field(seeds[3], s.texture_cell_px, K.height, K.width)
            depth[field < np.quantile(field, s.texture_holes)] = 0
        if s.max_mm < 65535:
            depth[depth > s.max_mm] = 0

    def _cache_background(self, scene: Scene, sensor: SensorModel) -> None:
        K = self.intrinsics
        self._bg_scene = scene
        self._bg_sensor = sensor
        self._bg_zbuf = self._zbuf.copy()
        self._bg_labels = self._labels.copy()
        everything = np.array([0, K.width, 0, K.height], dtype=np.int64)
        rng = np.random.default_rng(scene.seed)
        bank = []
        for _ in range(BACKGROUND_NOISE_BANK):
            d = np.empty(K.shape, dtype=np.uint16)
            self._sense(d, np.uint64(rng.integers(1, 2**63)), everything, everything, sensor)
            bank.append(d)
        self._bg_bank = bank

    def _hand_region(self, box: np.ndarray, prims: np.ndarray, s: SensorModel) -> np.ndarray:
        """Pixels the hand (drawn inside ``box``) can change: the box, widened on the shadow side
        by the largest disparity of its nearest point, plus a pixel for silhouette effects."""
        K = self.intrinsics
        if box[0] >= box[1]:
            return np.array([0, 0, 0, 0], dtype=np.int64)
        z_near = max(float(np.min(prims[:, [2, 6]] - prims[:, [3, 7]])), 1.0)
        shadow = int(np.ceil(K.fx * s.baseline_mm / z_near)) + 2 if s.shadow_side else 0
        u0 = box[0] - 2 - (shadow if s.shadow_side > 0 else 0)
        u1 = box[1] + 2 + (shadow if s.shadow_side < 0 else 0)
        return np.array([u0, u1, box[2] - 2, box[3] + 2], dtype=np.int64)

    def render(self, pose: np.ndarray, *, shape: HandShape = DEFAULT_SHAPE,
               forearm_dir_hand: np.ndarray = _STRAIGHT_FOREARM, forearm_length: float = 1.0,
               scene: Scene = EMPTY_SCENE,
               extra_prims: np.ndarray | None = None, extra_labels: np.ndarray | None = None,
               cache_scene: bool = False, seed: int = 0, with_labels: bool = True,
               arm: ArmShape = CLASSIC_ARM, sensor: SensorModel | None = None) -> Rendered:
        """Render the hand of ``shape`` in ``pose`` (52,) in front of ``scene``.

        ``extra_prims`` (K, 8) with ``extra_labels`` are drawn with the hand (things that move
        with it, such as the upper arm). ``arm``: the forearm's shape and sleeve (``ArmShape``).
        ``sensor``: this frame's sensor model instead of the renderer's (same camera).
        ``cache_scene``: keep the z-buffer of ``scene`` and reuse
        it while the same Scene object is passed (static backgrounds of a sequence); its sensor
        noise then comes from ``BACKGROUND_NOISE_BANK`` realisations seeded by ``scene.seed``,
        picked at random each frame, and only the region the hand and its shadow can reach gets
        fresh noise (the effects beyond triangulation, ``SensorModel.has_effects``, are applied
        to the whole frame each time).
        Edge effects of the sensor apply around the hand. Deterministic for ``seed``.
        The returned arrays are new (safe to keep), except ``labels`` when ``with_labels`` is
        False (then it is the renderer's buffer, overwritten by the next call).
        """
        pose = np.asarray(pose, dtype=np.float64)
        joints = forward_kinematics_nb(pose, shape)
        hand = self.hand_primitives(pose, joints, forearm_dir_hand, shape, forearm_length, arm)
        K = self.intrinsics
        s = sensor or self.sensor
        cached = scene is self._bg_scene and s is self._bg_sensor
        if cached:
            self._zbuf[...] = self._bg_zbuf
            self._labels[...] = self._bg_labels
        else:
            rk.clear_with_planes(scene.planes, scene.plane_labels, K.fx, K.fy, K.cx, K.cy,
                                 self._zbuf, self._labels)
            rk.draw_cones(scene.prims, scene.prim_labels, K.fx, K.fy, K.cx, K.cy, self._rays,
                          self._zbuf, self._labels)
            if cache_scene:
                self._cache_background(scene, s)
                cached = True
        if arm is not CLASSIC_ARM:
            more, more_labels = arm_cones(pose, joints, forearm_dir_hand, shape, arm, forearm_length)
            if len(more):
                extra_prims = more if extra_prims is None else np.concatenate([extra_prims, more])
                extra_labels = more_labels if extra_labels is None else np.concatenate([extra_labels, more_labels])
        if extra_prims is not None and len(extra_prims):
            prims = np.concatenate([hand, extra_prims])
            prim_labels = np.concatenate([self._hand_labels, extra_labels])
        else:
            prims, prim_labels = hand, self._hand_labels
        box = np.array(rk.draw_cones(prims, prim_labels, K.fx, K.fy, K.cx, K.cy, self._rays,
                                     self._zbuf, self._labels), dtype=np.int64)
        rng = np.random.default_rng(seed)
        noise_seed = np.uint64(rng.integers(1, 2**63))
        if cached:
            # The static background's sensor noise comes from a bank of realisations made when it
            # was cached; only the part of the image the hand and its shadow can touch is new.
            depth = self._bg_bank[rng.integers(len(self._bg_bank))].copy()
            region = self._hand_region(box, prims, s)
        else:
            depth = np.empty(K.shape, dtype=np.uint16)
            region = np.array([0, K.width, 0, K.height], dtype=np.int64)
        self._sense(depth, noise_seed, box, region, s)
        if s.has_effects:
            self._effects(depth, s, seed)
        n_holes = rng.poisson(s.holes_per_frame) if s.holes_per_frame > 0 else 0
        if n_holes and box[0] < box[1]:
            centres = np.column_stack([rng.uniform(box[0], box[1], n_holes),
                                       rng.uniform(box[2], box[3], n_holes)])
            radii = rng.uniform(*s.hole_radius_px, n_holes)
            rk.stamp_holes(depth, self._labels, centres, radii, HAND_LABELS[0], HAND_LABELS[1])
        labels = self._labels.copy() if with_labels else self._labels
        return Rendered(depth, labels, joints.astype(np.float32))
