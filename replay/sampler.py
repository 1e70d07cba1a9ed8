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
    """(45,) finger angles (radians, φ1..φ3 layout) of a named gesture (``GESTURES`` or
    ``WIDE_GESTURES``)."""
    return _angles(*(GESTURES[name] if name in GESTURES else WIDE_GESTURES[name]))


def _angles(thumb, fingers) -> np.ndarray:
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


#: More whole-hand gestures for the wide articulation distribution (``sample_articulation_wide``;
#: ``GESTURES`` alone make the classic one, whose draws must not change), same layout.
WIDE_GESTURES: dict[str, tuple[tuple[float, float, float, float], np.ndarray]] = {
    "spread": ((-5, -45, 0, 0), _fingers(_OPEN, (26, 6, -22, -42))),
    "hyperextended": ((-20, -40, -10, -15), _fingers((-28, -4, -8), (14, 0, -12, -26))),
    "tip_pinch": ((45, -30, 30, 35), _fingers([(50, 55, 35), (10, 15, 10), (15, 20, 10), (20, 25, 15)],
                                               (4, 0, -6, -14))),
    "pinch_closed": ((40, -25, 30, 30), _fingers([(55, 60, 40), _FIST, _FIST, _FIST], (3, 0, 0, -5))),
    "tabletop": ((20, -30, 10, 10), _fingers((85, 0, 0), (4, 0, -4, -8))),
    "hook": ((10, -25, 10, 10), _fingers((0, 95, 70), (6, 0, -6, -12))),
    "thumb_tucked": ((50, 15, 60, 70), _fingers(_FIST, (0, 0, 0, -5))),
    "point_thumb_out": ((-15, -40, 0, 0), _fingers([_OPEN, _FIST, _FIST, _FIST], (8, 0, 0, -5))),
}
#: Finger states (flexion of the root, middle and distal joints, degrees) that
#: ``sample_articulation_wide`` composes hands of, finger by finger, and their weights.
FINGER_STATES: dict[str, tuple[tuple[float, float, float], float]] = {
    "straight": ((0, 0, 0), 2.0),
    "hyperextended": ((-25, -4, -8), 1.0),
    "relaxed": ((20, 30, 15), 2.0),
    "half": ((45, 50, 30), 1.5),
    "hook": ((0, 95, 70), 0.7),
    "tabletop": ((85, 0, 0), 0.5),
    "flexed": ((85, 100, 60), 2.0),
    "claw": ((-15, 80, 70), 0.5),
}
#: Thumb states (CMC flexion, CMC abduction, MCP and IP flexion, degrees) and their weights.
THUMB_STATES: dict[str, tuple[tuple[float, float, float, float], float]] = {
    "out": ((-10, -42, 0, 0), 1.5),
    "hyperextended": ((-22, -35, -12, -18), 0.7),
    "relaxed": ((15, -20, 15, 10), 2.0),
    "opposed": ((40, -35, 25, 25), 1.5),
    "across": ((45, 10, 50, 45), 1.2),
    "tucked": ((50, 15, 60, 75), 0.8),
}
#: The fingers' directions in the palm (index..pinky, degrees, radial positive) held together
#: and spread as far as the limits allow; a composed hand lies between the two.
_TOGETHER_DEG = np.array([2.0, 0.0, -2.0, -4.0])
_SPREAD_DEG = np.array([26.0, 6.0, -24.0, -42.0])
#: A composed hand holds its four fingers in one state this often (else each its own).
P_FINGERS_ALIKE = 0.35
#: The three kinds of hand ``sample_articulation_wide`` draws, and how often.
WIDE_KINDS = (("gesture", 0.3), ("composed", 0.45), ("random", 0.25))


_ALL_GESTURES = np.concatenate([_GESTURE_TABLE, np.stack([_angles(*g) for g in WIDE_GESTURES.values()])])
_FINGER_TABLE = np.deg2rad(np.array([v[0] for v in FINGER_STATES.values()]))     # (S, 3)
_FINGER_P = np.array([v[1] for v in FINGER_STATES.values()]) / sum(v[1] for v in FINGER_STATES.values())
_THUMB_TABLE = np.deg2rad(np.array([v[0] for v in THUMB_STATES.values()]))       # (T, 4)
_THUMB_P = np.array([v[1] for v in THUMB_STATES.values()]) / sum(v[1] for v in THUMB_STATES.values())


def sample_articulation_wide(rng: np.random.Generator, n: int, kinds: list[str] | None = None) -> np.ndarray:
    """(n, 45) finger angles within the limits, from a wider distribution than
    ``sample_articulation``'s (docs/renderer.md): each hand is

    - a *gesture* (30 %): a blend of two of ``GESTURES`` and ``WIDE_GESTURES`` (spread,
      hyperextended, pinches, tabletop, hook, ...) with 12° of flexion noise;
    - *composed* (45 %): each finger in its own ``FINGER_STATES`` state (all four in the same
      one for ``P_FINGERS_ALIKE`` of them) and the thumb in one of ``THUMB_STATES``, with 10° of
      noise, the fingers between held together and spread apart;
    - *random* (25 %): every angle uniform within its limits (hyperextension included), the
      distal joints coupled to the middle ones as in real fingers.

    Everything is clipped to ``POSE_LIMITS``. ``kinds``, when given, gets each hand's kind.
    """
    kind = rng.choice(len(WIDE_KINDS), size=n, p=[k[1] for k in WIDE_KINDS])
    a = np.zeros((n, 45))
    g = kind == 0
    if np.any(g):
        k = int(g.sum())
        pick = _ALL_GESTURES[rng.integers(0, len(_ALL_GESTURES), (k, 2))]
        w = rng.beta(0.6, 0.6, (k, 1))
        a[g] = w * pick[:, 0] + (1 - w) * pick[:, 1]
        a[g] += np.deg2rad(rng.normal(0, 1, (k, 45)) * np.where(_FLEX, 12.0, 5.0))
    c = kind == 1
    if np.any(c):
        k = int(c.sum())
        u = np.zeros((k, 3, 5, 3))
        state = rng.choice(len(_FINGER_TABLE), size=(k, 4), p=_FINGER_P)
        # Hands often hold their fingers alike (a fist, a flat hand, a claw).
        alike = rng.random(k) < P_FINGERS_ALIKE
        state[alike] = state[alike, :1]
        fingers = _FINGER_TABLE[state]                                                       # (k, 4, 3)
        u[:, :, 1:, 0] = np.transpose(fingers, (0, 2, 1))
        thumb = _THUMB_TABLE[rng.choice(len(_THUMB_TABLE), size=k, p=_THUMB_P)]             # (k, 4)
        u[:, 0, 0, 0:2] = thumb[:, 0:2]
        u[:, 1, 0, 0] = thumb[:, 2]
        u[:, 2, 0, 0] = thumb[:, 3]
        spread = rng.random((k, 1))
        direction = _TOGETHER_DEG + spread * (_SPREAD_DEG - _TOGETHER_DEG) + rng.normal(0, 4, (k, 4))
        u[:, 0, 1:, 1] = np.deg2rad(_LINE_DEG - direction)
        u = u.reshape(k, 45)
        u += np.deg2rad(rng.normal(0, 1, (k, 45)) * np.where(_FLEX, 10.0, 4.0))
        a[c] = u
    r = kind == 2
    if np.any(r):
        k = int(r.sum())
        u = rng.uniform(_LO, _HI, (k, 45)).reshape(k, 3, 5, 3)
        u[:, 2, 1:, 0] = u[:, 1, 1:, 0] * 0.67 + np.deg2rad(rng.normal(0, 8, (k, 4)))
        a[r] = u.reshape(k, 45)
    a[:, ~(_FLEX | _ABD)] = 0.0
    if kinds is not None:
        kinds.extend(WIDE_KINDS[i][0] for i in kind)
    return np.clip(a, _LO, _HI)


#: Articulation distributions by name (``sample_poses``'s ``articulation``).
ARTICULATIONS = ("classic", "wide")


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


def draw_uniform(rng: np.random.Generator, ranges, n: int) -> np.ndarray:
    """(n,) values uniform on ``ranges``: one (lo, hi) pair, or several such pairs (a value
    from each in proportion to its length)."""
    if np.ndim(ranges) == 1:
        return rng.uniform(*ranges, n)
    r = np.asarray(ranges, dtype=np.float64)
    which = rng.choice(len(r), size=n, p=(r[:, 1] - r[:, 0]) / np.sum(r[:, 1] - r[:, 0]))
    return rng.uniform(r[which, 0], r[which, 1])


def place_hand(rng: np.random.Generator, q: np.ndarray, intrinsics: Intrinsics, *,
               z_range=(300.0, 900.0), margin: float = 0.2,
               shape: HandShape = DEFAULT_SHAPE) -> np.ndarray:
    """(n, 3) wrist positions so the palm centre is at a depth in ``z_range`` (a (lo, hi) pair or
    several, ``draw_uniform``) and projects inside the image, ``margin`` (fraction of the size)
    away from its borders."""
    n = len(q)
    z = draw_uniform(rng, z_range, n)
    u = rng.uniform(margin, 1 - margin, n) * intrinsics.width
    v = rng.uniform(margin, 1 - margin, n) * intrinsics.height
    centre = intrinsics.backproject(np.column_stack([u, v, z]))
    return centre - quat_to_matrix(q) @ palm_centre_hand(shape)


def palm_centre_hand(shape: HandShape) -> np.ndarray:
    """(3,) the palm's centre in the hand frame (the mean of the wrist and the four finger roots), mm."""
    return shape.palm[[0, 2, 3, 4, 5]].mean(axis=0)


#: The wrist's flexion and deviation ranges (radians) of the classic sampler, and the wide one's:
#: the forearm at any angle the wrist allows (flexion 70°, extension 70°, radial deviation 20°,
#: ulnar 30°).
WRIST_CLASSIC = ((-0.6, 0.6), (-0.25, 0.3))
WRIST_WIDE = ((-1.22, 1.22), (-0.35, 0.52))


def sample_wrist(rng: np.random.Generator, n: int, ranges=WRIST_CLASSIC) -> np.ndarray:
    """(n, 2) wrist flexion and deviation (radians) that bend the forearm, uniform in ``ranges``."""
    return np.column_stack([rng.uniform(*ranges[0], n), rng.uniform(*ranges[1], n)])


#: The forearm must run away from the camera at least this much (z of its unit direction):
#: people hold a hand out in front of themselves, and the datasets' hands are nearest the camera.
MIN_FOREARM_AWAY = 0.1
#: Forearm length (fraction) when the hand's orientation points it at the camera anyway: the arm
#: leaves the view; we keep a stub rather than let it hide the hand.
FOREARM_STUB = 0.35


def arm_for_view(q: np.ndarray, wrist: np.ndarray, side: str = "right",
                 min_away: float = MIN_FOREARM_AWAY) -> tuple[np.ndarray, float]:
    """Forearm direction (in the hand frame of a ``side`` hand) and length factor for a hand at
    orientation ``q``.

    Uses the sampled wrist (flexion, deviation); if the forearm would point at the camera (the z
    of its direction below ``min_away``), the opposite flexion; if it still would, a stub
    (``FOREARM_STUB``).
    """
    from hhpe.replay.render import forearm_direction

    R = quat_to_matrix(q)
    best, best_z = None, -np.inf
    for flex in (wrist[0], -wrist[0]):
        d = forearm_direction(flex, wrist[1], side)
        z = float((R @ d)[2])
        if z > best_z:
            best, best_z = d, z
    return best, (1.0 if best_z >= min_away else FOREARM_STUB)


# -- scenes -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class SceneConfig:
    """Probabilities and ranges of the background. Distances mm; ``*_gap_mm``: how far behind
    the wrist a thing stands (ranges are drawn uniformly)."""

    p_wall: float = 0.9
    wall_depth: tuple[float, float] = (1100.0, 3000.0)
    wall_gap_mm: float = 400.0
    p_table: float = 0.4
    table_below_mm: tuple[float, float] = (150.0, 350.0)
    table_gap_mm: tuple[float, float] = (60.0, 300.0)
    p_body: float = 0.7
    body_gap_mm: tuple[float, float] = (150.0, 350.0)
    max_clutter: int = 3
    #: Distractors: up to ``max_distractors`` things at the hand's depth (``distractor_depth_mm``
    #: from the palm's centre), ``distractor_offset_mm`` beside it, each with ``p_distractor``.
    p_distractor: float = 0.0
    max_distractors: int = 2
    distractor_depth_mm: tuple[float, float] = (-80.0, 120.0)
    distractor_offset_mm: tuple[float, float] = (160.0, 380.0)
    #: Something between the camera and the hand (a pen, a cup, the other hand's finger).
    p_occluder: float = 0.0


DEFAULT_SCENE = SceneConfig()
NO_SCENE = SceneConfig(p_wall=0.0, p_table=0.0, p_body=0.0, max_clutter=0)


def sample_scene(rng: np.random.Generator, wrist_mm: np.ndarray, forearm_cam: np.ndarray,
                 intrinsics: Intrinsics, config: SceneConfig, palm_mm: np.ndarray | None = None) -> R.Scene:
    """A background for a hand whose wrist is at ``wrist_mm`` with its forearm along
    ``forearm_cam`` (unit, camera frame): wall, table, the rest of the body and clutter; with
    ``config``'s distractors and occluder, things at the depth of the palm's centre ``palm_mm``
    (default: the wrist) or in front of it.

    The upper arm is not included (it moves with the hand): draw ``upper_arm`` with the hand."""
    prims, plabels, planes, qlabels = [], [], [], []
    shoulder = None
    if rng.random() < config.p_wall:
        n = np.array([rng.normal(0, 0.1), rng.normal(0, 0.1), 1.0])
        n /= np.linalg.norm(n)
        zw = max(rng.uniform(*config.wall_depth), wrist_mm[2] + config.wall_gap_mm)
        planes.append([*n, n[2] * zw, 0.0])
        qlabels.append(R.WALL)
    if rng.random() < config.p_table:
        n = np.array([rng.normal(0, 0.08), 1.0, rng.normal(0, 0.15)])
        n /= np.linalg.norm(n)
        below = wrist_mm + np.array([0.0, rng.uniform(*config.table_below_mm), 0.0])
        # The table's near edge is behind the hand.
        planes.append([*n, float(n @ below), wrist_mm[2] + rng.uniform(*config.table_gap_mm)])
        qlabels.append(R.TABLE)
    if rng.random() < config.p_body:
        elbow = wrist_mm + forearm_cam * 260.0
        torso = np.array([elbow[0] + rng.uniform(-200, 200), elbow[1] + rng.uniform(0, 250),
                          max(elbow[2], wrist_mm[2]) + rng.uniform(*config.body_gap_mm)])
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
    centre = wrist_mm if palm_mm is None else np.asarray(palm_mm, dtype=np.float64)
    if config.p_distractor > 0:
        for _ in range(config.max_distractors):
            if rng.random() >= config.p_distractor:
                continue
            # Beside the hand, in the image plane, at about its depth: a blob the localiser
            # must tell from the hand (a cup, a head, the other hand's fist).
            a = rng.uniform(0, 2 * np.pi)
            c = centre + np.array([np.cos(a), np.sin(a), 0.0]) * rng.uniform(*config.distractor_offset_mm)
            c[2] = centre[2] + rng.uniform(*config.distractor_depth_mm)
            r = rng.uniform(25, 70)
            e = c + rng.normal(0, 1, 3) * np.array([1.0, 1.0, 0.3]) * rng.uniform(0, 120)
            prims.append([*c, r, *e, r * rng.uniform(0.6, 1.1)])
            plabels.append(R.DISTRACTOR)
    if config.p_occluder > 0 and rng.random() < config.p_occluder:
        # A thin thing across the hand, in front of it.
        c = centre + np.array([rng.normal(0, 25), rng.normal(0, 25), -rng.uniform(40, 150)])
        a = rng.uniform(0, 2 * np.pi)
        half = rng.uniform(40, 110)
        d = np.array([np.cos(a), np.sin(a), rng.normal(0, 0.3)]) * half
        r = rng.uniform(5, 16)
        prims.append([*(c - d), r, *(c + d), r])
        plabels.append(R.OCCLUDER)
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
                 z_range=(300.0, 900.0), shape: HandShape = DEFAULT_SHAPE, articulation: str = "classic",
                 kinds: list[str] | None = None, in_view: bool = False) -> np.ndarray:
    """(n, 52) independent random poses of ``shape``'s hand: articulation (``ARTICULATIONS``:
    ``sample_articulation`` or ``sample_articulation_wide``, which tells ``kinds``), orientation
    and position (``place_hand``; ``in_view``: placed again until every joint is in the image,
    ``keep_in_view``; drawn for a left hand, mirrored for a right one: see the module
    docstring)."""
    if articulation not in ARTICULATIONS:
        raise ValueError(f"unknown articulation {articulation!r} ({', '.join(ARTICULATIONS)})")
    pose = np.zeros((n, POSE_DIM))
    pose[:, 0:4] = sample_orientation(rng, n, regime)
    pose[:, 4:7] = place_hand(rng, pose[:, 0:4], intrinsics, z_range=z_range, shape=shape.with_side("left"))
    pose[:, 7:] = (sample_articulation(rng, n) if articulation == "classic"
                   else sample_articulation_wide(rng, n, kinds))
    if in_view:
        keep_in_view(rng, pose, intrinsics, z_range, shape.with_side("left"))
    return pose if shape.side == "left" else mirror_pose(pose)


#: ``keep_in_view``: how many placements a pose gets, and how far inside the image its joints must be.
IN_VIEW_TRIES = 10
IN_VIEW_MARGIN_PX = 4.0


def keep_in_view(rng: np.random.Generator, pose: np.ndarray, intrinsics: Intrinsics, z_range,
                 shape: HandShape) -> None:
    """Place each pose (n, 52) of ``shape`` again (``place_hand``, the same orientation and
    fingers) until its 21 joints and their mirror images in the camera's x all project at least
    ``IN_VIEW_MARGIN_PX`` inside the image, at most ``IN_VIEW_TRIES`` times (then the last
    placement stays). Mirror-symmetric, so a right hand's set stays the mirror image of the
    left's. In place."""
    from hhpe.models.hand import forward_kinematics

    K, m = intrinsics, IN_VIEW_MARGIN_PX
    half_w = min(K.cx, K.width - 1 - K.cx) - m
    for i in range(len(pose)):
        for _ in range(IN_VIEW_TRIES):
            uv = K.project(forward_kinematics(pose[i], shape))
            if np.all((np.abs(uv[:, 0] - K.cx) <= half_w) & (uv[:, 1] >= m) & (uv[:, 1] <= K.height - 1 - m)
                      & (uv[:, 2] > 0)):
                break
            pose[i, 4:7] = place_hand(rng, pose[i:i + 1, 0:4], K, z_range=z_range, shape=shape)[0]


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
