"""Synthetic labelled depth frames: a hand of tapered capsules, a palm volume, a forearm, an
optional scene (wall, table, the rest of the body, clutter), ray-cast in numba, then a sensor
model (structured light as NYU's Kinect, or active stereo as an OAK-D).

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
BODY = 30
TABLE = 31
WALL = 32
CLUTTER = 33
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


def palm_primitives(side: str) -> np.ndarray:
    """(9, 8) the palm volume of a ``right`` or ``left`` hand in its hand frame, mm at scale 1."""
    return PALM_PRIMS_HAND_MM if side == "right" else _PALM_PRIMS_LEFT_HAND_MM


_PALM_PRIM_LABELS = np.array([2, 3, 4, 5, 1, 21, 21, 21, 21], dtype=np.uint8)
FOREARM_RADIUS_MM = (21.0, 30.0)
FOREARM_LENGTH_MM = 260.0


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
        self._n_palm = len(PALM_PRIMS_HAND_MM)
        self._hand = np.empty((self._n_palm + 15 + 1, 8))
        self._hand_labels = np.concatenate([_PALM_PRIM_LABELS, np.arange(6, 21), [FOREARM]]).astype(np.uint8)
        self._no_labels = np.zeros(0, dtype=np.uint8)

    def hand_primitives(self, pose: np.ndarray, joints_mm: np.ndarray, forearm_dir_hand: np.ndarray,
                        shape: HandShape = DEFAULT_SHAPE, forearm_length: float = 1.0) -> np.ndarray:
        """(P, 8) round cones of palm, fingers and forearm, camera frame, mm (the renderer's
        buffer, overwritten by the next call).

        ``pose``: (52,) the pose that produced ``joints_mm`` (21, 3) with ``shape``;
        ``forearm_dir_hand``: unit vector from the wrist along the forearm in the hand frame
        of ``shape``'s side (``forearm_direction``); ``forearm_length``: fraction of ``FOREARM_LENGTH_MM``.
        """
        rk.hand_cones(np.asarray(pose, dtype=np.float64), np.asarray(joints_mm, dtype=np.float64),
                      palm_primitives(shape.side), shape.radii, np.asarray(forearm_dir_hand, dtype=np.float64),
                      shape.scale, FOREARM_RADIUS_MM[0], FOREARM_RADIUS_MM[1], FOREARM_LENGTH_MM * forearm_length,
                      self._hand)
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

    def _sense(self, depth: np.ndarray, seed: np.uint64, box: np.ndarray, region: np.ndarray) -> None:
        s, K = self.sensor, self.intrinsics
        rk.sensor(self._zbuf, depth, _NORMAL_TABLE, self._lut, seed, K.fx, s.baseline_mm, s.subpixel,
                  s.sigma_disp_px, s.shadow_side, s.edge_mm, s.p_edge_drop, s.p_edge_fly, s.p_dropout,
                  s.min_mm, s.max_mm, box, region)

    def _cache_background(self, scene: Scene) -> None:
        K = self.intrinsics
        self._bg_scene = scene
        self._bg_zbuf = self._zbuf.copy()
        self._bg_labels = self._labels.copy()
        everything = np.array([0, K.width, 0, K.height], dtype=np.int64)
        rng = np.random.default_rng(scene.seed)
        bank = []
        for _ in range(BACKGROUND_NOISE_BANK):
            d = np.empty(K.shape, dtype=np.uint16)
            self._sense(d, np.uint64(rng.integers(1, 2**63)), everything, everything)
            bank.append(d)
        self._bg_bank = bank

    def _hand_region(self, box: np.ndarray, prims: np.ndarray) -> np.ndarray:
        """Pixels the hand (drawn inside ``box``) can change: the box, widened on the shadow side
        by the largest disparity of its nearest point, plus a pixel for silhouette effects."""
        K, s = self.intrinsics, self.sensor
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
               cache_scene: bool = False, seed: int = 0, with_labels: bool = True) -> Rendered:
        """Render the hand of ``shape`` in ``pose`` (52,) in front of ``scene``.

        ``extra_prims`` (K, 8) with ``extra_labels`` are drawn with the hand (things that move
        with it, such as the upper arm). ``cache_scene``: keep the z-buffer of ``scene`` and reuse
        it while the same Scene object is passed (static backgrounds of a sequence); its sensor
        noise then comes from ``BACKGROUND_NOISE_BANK`` realisations seeded by ``scene.seed``,
        picked at random each frame, and only the region the hand and its shadow can reach gets
        fresh noise.
        Edge effects of the sensor apply around the hand. Deterministic for ``seed``.
        The returned arrays are new (safe to keep), except ``labels`` when ``with_labels`` is
        False (then it is the renderer's buffer, overwritten by the next call).
        """
        pose = np.asarray(pose, dtype=np.float64)
        joints = forward_kinematics_nb(pose, shape)
        hand = self.hand_primitives(pose, joints, forearm_dir_hand, shape, forearm_length)
        K = self.intrinsics
        s = self.sensor
        cached = scene is self._bg_scene
        if cached:
            self._zbuf[...] = self._bg_zbuf
            self._labels[...] = self._bg_labels
        else:
            rk.clear_with_planes(scene.planes, scene.plane_labels, K.fx, K.fy, K.cx, K.cy,
                                 self._zbuf, self._labels)
            rk.draw_cones(scene.prims, scene.prim_labels, K.fx, K.fy, K.cx, K.cy, self._rays,
                          self._zbuf, self._labels)
            if cache_scene:
                self._cache_background(scene)
                cached = True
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
            region = self._hand_region(box, prims)
        else:
            depth = np.empty(K.shape, dtype=np.uint16)
            region = np.array([0, K.width, 0, K.height], dtype=np.int64)
        self._sense(depth, noise_seed, box, region)
        n_holes = rng.poisson(s.holes_per_frame) if s.holes_per_frame > 0 else 0
        if n_holes and box[0] < box[1]:
            centres = np.column_stack([rng.uniform(box[0], box[1], n_holes),
                                       rng.uniform(box[2], box[3], n_holes)])
            radii = rng.uniform(*s.hole_radius_px, n_holes)
            rk.stamp_holes(depth, self._labels, centres, radii, HAND_LABELS[0], HAND_LABELS[1])
        labels = self._labels.copy() if with_labels else self._labels
        return Rendered(depth, labels, joints.astype(np.float32))
