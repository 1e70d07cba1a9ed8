"""Pose, view and scene samplers for the synthetic renderer, and smooth random sequences.

All samplers take a ``numpy.random.Generator`` and are deterministic for its seed.
Angles in degrees in the gesture table, radians everywhere else; lengths mm; camera frame.

Right and left hands: the view and scene distributions are mirror-symmetric (x → −x in the
camera). They are drawn for a left hand, and a right hand's draw is the exact mirror image of
that (``hhpe.models.hand.mirror_pose``, ``Scene.mirrored``): frame i of a right-hand set is the
mirror image of frame i of the same set drawn with ``hand=left``, on which the shipped networks
were trained (their manifest says ``"hand": "left"``), so the two can be compared frame by frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import (
    DEFAULT_PALM_MM,
    DEFAULT_SHAPE,
    POSE_DIM,
    POSE_LIMITS,
    HandShape,
    clamp_pose,
    mirror_pose,
)
from hhpe.models.rotation import (
    quat_from_axis_angle,
    quat_mul,
    quat_random,
    quat_slerp,
    quat_to_matrix,
)
from hhpe.replay import render as R

# -- articulation ---------------------------------------------------------------------------

_LINE_DEG = np.rad2deg(np.arctan2(DEFAULT_PALM_MM[2:, 0], DEFAULT_PALM_MM[2:, 1]))


def _fingers(flex, spread_deg=(12.0, 0.0, -10.0, -22.0)):
    """(4, 4): per finger (index..pinky) flex1, flex2, flex3 and the direction in the palm."""
    flex = np.broadcast_to(np.asarray(flex, dtype=float).reshape(-1, 3), (4, 3))
    return np.column_stack([flex, spread_deg])


_OPEN = (0, 0, 0)
_FIST = (85, 100, 60)
_CURL = (20, 30, 15)
#: Gestures: thumb (flex1, abd1, flex2, flex3) and fingers (index..pinky) (flex1..3, direction),
#: degrees. Directions are the finger's angle in the palm plane, radial positive.
GESTURES: dict[str, tuple[tuple[float, float, float, float], np.ndarray]] = {
    "open": ((0, -20, 0, 0), _fingers(_OPEN)),
    "flat": ((10, -5, 5, 5), _fingers(_OPEN, (2, 0, -2, -4))),
    "relaxed": ((15, -20, 15, 10), _fingers(_CURL, (6, 0, -5, -12))),
    "fist": ((35, -25, 50, 45), _fingers(_FIST, (0, 0, 0, -5))),
    "point": ((30, -20, 40, 30), _fingers([_OPEN, _FIST, _FIST, _FIST], (5, 0, 0, -5))),
    "pinch": ((40, -35, 20, 20), _fingers([(45, 50, 30), _CURL, _CURL, _CURL], (5, 0, -5, -12))),
    "ok": ((45, -35, 25, 30), _fingers([(40, 70, 45), _OPEN, _OPEN, _OPEN], (5, 0, -10, -22))),
    "v": ((30, -20, 40, 30), _fingers([_OPEN, _OPEN, _FIST, _FIST], (16, -10, 0, -5))),
    "thumbs_up": ((-10, -30, 0, 0), _fingers(_FIST, (0, 0, 0, -5))),
    "claw": ((25, -30, 40, 40), _fingers((20, 80, 70), (12, 0, -10, -22))),
    "three": ((35, -25, 50, 45), _fingers([_OPEN, _OPEN, _OPEN, _FIST], (12, 0, -10, -5))),
    "four": ((35, -25, 50, 45), _fingers(_OPEN, (12, 0, -10, -22))),
    "rock": ((35, -25, 50, 45), _fingers([_OPEN, _FIST, _FIST, _OPEN], (12, 0, 0, -22))),
    "gun": ((0, -30, 0, 0), _fingers([_OPEN, _FIST, _FIST, _FIST], (5, 0, 0, -5))),
    "call": ((0, -30, 0, 0), _fingers([_FIST, _FIST, _FIST, _OPEN], (0, 0, 0, -22))),
}


def gesture_angles(name: str) -> np.ndarray:
    """(45,) finger angles (radians, φ1..φ3 layout) of a named gesture."""
    thumb, fingers = GESTURES[name]
    a = np.zeros((3, 5, 3))
    a[0, 0, 0:2] = thumb[0], thumb[1]
    a[1, 0, 0] = thumb[2]
    a[2, 0, 0] = thumb[3]
    a[0, 1:, 0] = fingers[:, 0]
    a[0, 1:, 1] = _LINE_DEG - fingers[:, 3]
    a[1, 1:, 0] = fingers[:, 1]
    a[2, 1:, 0] = fingers[:, 2]
    return np.deg2rad(a.reshape(45))


_GESTURE_TABLE = np.stack([gesture_angles(g) for g in GESTURES])
_LO, _HI = POSE_LIMITS[7:, 0], POSE_LIMITS[7:, 1]
_FLEX = np.zeros((3, 5, 3), dtype=bool)
_FLEX[:, :, 0] = True
_FLEX = _FLEX.reshape(45)
_ABD = np.zeros((3, 5, 3), dtype=bool)
_ABD[:, :, 1] = True
_ABD = _ABD.reshape(45)


def sample_articulation(rng: np.random.Generator, n: int, *, p_random: float = 0.25,
                        flex_noise_deg: float = 9.0, abd_noise_deg: float = 4.0) -> np.ndarray:
    """(n, 45) finger angles within the limits.

    Mostly a blend of two gestures of the library plus noise; with probability ``p_random`` a
    random articulation (uniform flexion within the limits, DIP coupled to PIP as in real hands).
    """
    g = _GESTURE_TABLE[rng.integers(0, len(_GESTURE_TABLE), (n, 2))]
    w = rng.beta(0.6, 0.6, (n, 1))
    a = w * g[:, 0] + (1 - w) * g[:, 1]
    a += np.deg2rad(rng.normal(0, 1, (n, 45)) * np.where(_FLEX, flex_noise_deg, abd_noise_deg))
    rand = rng.random(n) < p_random
    if np.any(rand):
        k = int(rand.sum())
        u = rng.uniform(_LO, _HI, (k, 45))
        u = u.reshape(k, 3, 5, 3)
        # DIP flexion ≈ 2/3 of PIP flexion for the four fingers (tendon coupling).
        u[:, 2, 1:, 0] = u[:, 1, 1:, 0] * 0.67 + np.deg2rad(rng.normal(0, 8, (k, 4)))
        u[:, :, :, 1] = np.where(np.arange(3)[None, :, None] == 0, u[:, :, :, 1],
                                 u[:, :, :, 1] * 0.3)
        a[rand] = u.reshape(k, 45)
    a[:, ~(_FLEX | _ABD)] = 0.0
    return np.clip(a, _LO, _HI)


# -- views ------------------------------------------------------------------------------------

#: A right hand's palm towards the camera, fingers up (Rx(180°)): hand x (the thumb's side)
#: → +x_cam, y → −y_cam, z (palmar) → −z_cam. Its thumb is on the image's right.
FRONTAL_Q = np.array([0.0, 1.0, 0.0, 0.0])
#: The same for a left hand (Rz(180°)): hand x → −x_cam, y → −y_cam, z (dorsal) → +z_cam.
FRONTAL_LEFT_Q = np.array([0.0, 0.0, 0.0, 1.0])


def sample_orientation(rng: np.random.Generator, n: int, regime: str) -> np.ndarray:
    """(n, 4) ``camera_from_hand`` quaternions of a left hand (``mirror_pose`` gives a right
    hand's; the distributions are mirror-symmetric).

    ``"nyu"``: mostly frontal, in-plane rotation within ±60° about the camera axis and up to 45°
    out of plane. ``"full"``: any orientation (uniform on SO(3)), as MSRC in the paper.
    """
    if regime == "full":
        return quat_random(rng, n)
    if regime != "nyu":
        raise ValueError(f"unknown view regime {regime!r} (nyu, full)")
    roll = rng.uniform(-np.pi / 3, np.pi / 3, n)
    tilt_axis_angle = rng.uniform(0, 2 * np.pi, n)
    tilt = np.deg2rad(45.0) * np.sqrt(rng.random(n))
    axis = np.column_stack([np.cos(tilt_axis_angle), np.sin(tilt_axis_angle), np.zeros(n)])
    q_tilt = quat_from_axis_angle(axis, tilt)
    q_roll = quat_from_axis_angle(np.tile([0.0, 0.0, 1.0], (n, 1)), roll)
    return quat_mul(q_roll, quat_mul(q_tilt, np.broadcast_to(FRONTAL_LEFT_Q, (n, 4))))


def place_hand(rng: np.random.Generator, q: np.ndarray, intrinsics: Intrinsics, *,
               z_range: tuple[float, float] = (300.0, 900.0), margin: float = 0.2,
               shape: HandShape = DEFAULT_SHAPE) -> np.ndarray:
    """(n, 3) wrist positions so the palm centre is at a depth in ``z_range`` and projects
    inside the image, ``margin`` (fraction of the size) away from its borders."""
    n = len(q)
    z = rng.uniform(*z_range, n)
    u = rng.uniform(margin, 1 - margin, n) * intrinsics.width
    v = rng.uniform(margin, 1 - margin, n) * intrinsics.height
    centre = intrinsics.backproject(np.column_stack([u, v, z]))
    return centre - quat_to_matrix(q) @ shape.palm[[0, 2, 3, 4, 5]].mean(axis=0)


def sample_wrist(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2) wrist flexion and deviation (radians) that bend the forearm."""
    return np.column_stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-0.25, 0.3, n)])


#: The forearm must run away from the camera at least this much (z of its unit direction):
#: people hold a hand out in front of themselves, and the datasets' hands are nearest the camera.
MIN_FOREARM_AWAY = 0.1
#: Forearm length (fraction) when the hand's orientation points it at the camera anyway: the arm
#: leaves the view; we keep a stub rather than let it hide the hand.
FOREARM_STUB = 0.35


def arm_for_view(q: np.ndarray, wrist: np.ndarray, side: str = "right") -> tuple[np.ndarray, float]:
    """Forearm direction (in the hand frame of a ``side`` hand) and length factor for a hand at
    orientation ``q``.

    Uses the sampled wrist (flexion, deviation); if the forearm would point at the camera, the
    opposite flexion; if it still would, a stub (``FOREARM_STUB``).
    """
    from hhpe.replay.render import forearm_direction

    R = quat_to_matrix(q)
    best, best_z = None, -np.inf
    for flex in (wrist[0], -wrist[0]):
        d = forearm_direction(flex, wrist[1], side)
        z = float((R @ d)[2])
        if z > best_z:
            best, best_z = d, z
    return best, (1.0 if best_z >= MIN_FOREARM_AWAY else FOREARM_STUB)


# -- scenes -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class SceneConfig:
    """Probabilities and ranges of the background. Distances mm."""

    p_wall: float = 0.9
    wall_depth: tuple[float, float] = (1100.0, 3000.0)
    p_table: float = 0.4
    p_body: float = 0.7
    max_clutter: int = 3


DEFAULT_SCENE = SceneConfig()
NO_SCENE = SceneConfig(p_wall=0.0, p_table=0.0, p_body=0.0, max_clutter=0)


def sample_scene(rng: np.random.Generator, wrist_mm: np.ndarray, forearm_cam: np.ndarray,
                 intrinsics: Intrinsics, config: SceneConfig) -> R.Scene:
    """A background for a hand whose wrist is at ``wrist_mm`` with its forearm along
    ``forearm_cam`` (unit, camera frame): wall, table, the rest of the body and clutter.

    The upper arm is not included (it moves with the hand): draw ``upper_arm`` with the hand."""
    prims, plabels, planes, qlabels = [], [], [], []
    shoulder = None
    if rng.random() < config.p_wall:
        n = np.array([rng.normal(0, 0.1), rng.normal(0, 0.1), 1.0])
        n /= np.linalg.norm(n)
        zw = max(rng.uniform(*config.wall_depth), wrist_mm[2] + 400.0)
        planes.append([*n, n[2] * zw, 0.0])
        qlabels.append(R.WALL)
    if rng.random() < config.p_table:
        n = np.array([rng.normal(0, 0.08), 1.0, rng.normal(0, 0.15)])
        n /= np.linalg.norm(n)
        below = wrist_mm + np.array([0.0, rng.uniform(150.0, 350.0), 0.0])
        # The table's near edge is behind the hand.
        planes.append([*n, float(n @ below), wrist_mm[2] + rng.uniform(60.0, 300.0)])
        qlabels.append(R.TABLE)
    if rng.random() < config.p_body:
        elbow = wrist_mm + forearm_cam * 260.0
        torso = np.array([elbow[0] + rng.uniform(-200, 200), elbow[1] + rng.uniform(0, 250),
                          max(elbow[2], wrist_mm[2]) + rng.uniform(150, 350)])
        r = rng.uniform(140, 190)
        prims.append([*torso, r, *(torso + [0.0, 450.0, 0.0]), r * 1.05])
        plabels.append(R.BODY)
        head = torso - [rng.uniform(-40, 40), r + 140.0, 0.0]
        prims.append([*head, 95.0, *head, 95.0])
        plabels.append(R.BODY)
        shoulder = torso + [0.0, -80.0, 0.0]
    for _ in range(rng.integers(0, config.max_clutter + 1)):
        # Clutter stands behind the hand (the hand is the nearest thing, as in the datasets).
        for _try in range(10):
            uvz = [rng.uniform(0, intrinsics.width), rng.uniform(0, intrinsics.height),
                   rng.uniform(wrist_mm[2] + 200.0, max(wrist_mm[2] + 400.0, 2200.0))]
            c = intrinsics.backproject(np.array(uvz))
            if np.linalg.norm(c - wrist_mm) > 250.0:
                break
        else:
            continue
        r = rng.uniform(20, 90)
        e = c + rng.normal(0, 1, 3) * rng.uniform(0, 150)
        e[2] = max(e[2], c[2])
        prims.append([*c, r, *e, r * rng.uniform(0.5, 1.2)])
        plabels.append(R.CLUTTER)
    return R.Scene(
        prims=np.array(prims, dtype=np.float64).reshape(-1, 8),
        prim_labels=np.array(plabels, dtype=np.uint8),
        planes=np.array(planes, dtype=np.float64).reshape(-1, 5),
        plane_labels=np.array(qlabels, dtype=np.uint8),
        shoulder_mm=shoulder,
        seed=int(rng.integers(0, 2**62)),
    )


def upper_arm(scene: R.Scene, elbow_mm: np.ndarray) -> np.ndarray:
    """(K, 8) the upper arm from ``elbow_mm`` to the shoulder of ``scene``'s body (K = 0 or 1)."""
    if scene.shoulder_mm is None:
        return np.zeros((0, 8))
    return np.array([[*elbow_mm, 33.0, *scene.shoulder_mm, 45.0]])


# -- whole samples ----------------------------------------------------------------------------

def sample_poses(rng: np.random.Generator, n: int, intrinsics: Intrinsics, *, regime: str,
                 z_range: tuple[float, float] = (300.0, 900.0),
                 shape: HandShape = DEFAULT_SHAPE) -> np.ndarray:
    """(n, 52) independent random poses of ``shape``'s hand: articulation, orientation and
    position (drawn for a left hand, mirrored for a right one: see the module docstring)."""
    pose = np.zeros((n, POSE_DIM))
    pose[:, 0:4] = sample_orientation(rng, n, regime)
    pose[:, 4:7] = place_hand(rng, pose[:, 0:4], intrinsics, z_range=z_range, shape=shape.with_side("left"))
    pose[:, 7:] = sample_articulation(rng, n)
    return pose if shape.side == "left" else mirror_pose(pose)


def _smooth(t: np.ndarray) -> np.ndarray:
    return t * t * (3 - 2 * t)


def interpolate_keyframes(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses between keyframe poses ``a`` and ``b`` (52,) at ``t`` in [0, 1] (n,), eased:
    slerp for the rotation, smoothstep for position and angles. Velocity is zero at keyframes."""
    s = _smooth(np.asarray(t, dtype=np.float64))
    out = np.empty((len(s), POSE_DIM))
    out[:, 0:4] = quat_slerp(np.broadcast_to(a[0:4], (len(s), 4)), np.broadcast_to(b[0:4], (len(s), 4)), s)
    out[:, 4:] = a[4:] + s[:, None] * (b[4:] - a[4:])
    return clamp_pose(out)
