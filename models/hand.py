"""The 21-joint hand model of the paper (Sec. 3 and 6, Fig. 2): topology, shape, kinematics.

Topology (data, reused by the renderer, the PSO, the Rerun annotation and the wire format):
21 joints in four layers. Layer 0 is the wrist (j = 0) and the five finger roots (j = 1..5,
thumb to pinky); layers 1-3 are the next joint along each finger, the tip in layer 3. The index
of joint ``j`` of layer ``l`` is ``S_lj = 5·l + j`` (the wrist is 0).

Frames and units: millimetres. The hand frame is right-handed, with its origin at the wrist:
+x towards the thumb (radial), +y towards the middle finger's root (distal) and +z = x × y. By
the right-hand rule (thumb along x, index finger along y, the middle finger bends along z), z
points out of the **palm** of a right hand (palmar) and out of the back of a left hand (dorsal).
The geometry below (``DEFAULT_PALM_MM``, the root frames, the renderer's palm volume) is a
*right* hand: the thumb's root lies on the palm side (z > 0) and the fingers flex towards +z.
A left hand (``HandShape(side="left")``) is its mirror image through the palm plane: every
hand-frame z negated (``HandShape.palm`` and ``root_frames`` apply it), the same pose
parameters then mean the same anatomical motion, and ``mirror_pose`` maps a pose of one hand to
the pose of the other whose joints are its mirror image in the camera's x.

Pose parameters (the paper's φ, Sec. 6), a flat vector of ``POSE_DIM = 52`` values:

- φ0 = ``pose[0:7]``: unit quaternion (w, x, y, z) ``camera_from_hand`` and the wrist position
  (x, y, z) in the camera frame (mm).
- φl (l = 1..3) = ``pose[7 + 15(l-1) : 7 + 15 l]``: five bone rotations, thumb to pinky, each
  three Euler angles (flexion, abduction, twist) in radians. Bone l of a finger runs from its
  layer l-1 joint to its layer l joint; its rotation is relative to the bone from layer l-2 to
  l-1 (the wrist → root bone for l = 1). ``R_local = Rx(flexion) @ Rz(abduction) @ Ry(twist)``
  in the parent bone's frame (y along the bone, z palmar for a right hand): flexion curls
  towards the palm, positive abduction turns towards the little finger (−x). For a left hand
  the same angles give the mirror-image motion (its frames carry the mirror, see
  ``HandShape.root_frames``).

Twist (axial bone rotation) cannot be observed from joint positions; its anatomical limits are
[0, 0], which makes inverse kinematics unique. Forward kinematics keeps every bone length exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from hhpe.models.rotation import kabsch, matrix_to_quat, quat_normalize, quat_to_matrix, rot_x, rot_y, rot_z

N_JOINTS = 21
N_LAYERS = 4
N_FINGERS = 5
POSE_DIM = 7 + 3 * 15

FINGER_NAMES = ("thumb", "index", "middle", "ring", "pinky")


class Joint(IntEnum):
    """Our joint order: ``S_lj = 5·l + j``; thumb root is the CMC, finger roots the MCPs."""

    WRIST = 0
    THUMB_CMC = 1
    INDEX_MCP = 2
    MIDDLE_MCP = 3
    RING_MCP = 4
    PINKY_MCP = 5
    THUMB_MCP = 6
    INDEX_PIP = 7
    MIDDLE_PIP = 8
    RING_PIP = 9
    PINKY_PIP = 10
    THUMB_IP = 11
    INDEX_DIP = 12
    MIDDLE_DIP = 13
    RING_DIP = 14
    PINKY_DIP = 15
    THUMB_TIP = 16
    INDEX_TIP = 17
    MIDDLE_TIP = 18
    RING_TIP = 19
    PINKY_TIP = 20


JOINT_NAMES: tuple[str, ...] = tuple(j.name.lower() for j in Joint)


def joint_index(layer: int, finger: int) -> int:
    """``S_lj`` of the paper: layer 0..3, finger j = 1..5 (0 = the wrist, layer 0 only)."""
    if finger == 0:
        if layer != 0:
            raise ValueError(f"only layer 0 has a joint j = 0 (the wrist), not layer {layer}")
        return 0
    if not (0 <= layer < N_LAYERS and 1 <= finger <= N_FINGERS):
        raise ValueError(f"no joint for layer {layer}, finger {finger}")
    return 5 * layer + finger


#: Layer of each joint, (21,) int.
JOINT_LAYER = np.array([0] + [(i - 1) // 5 for i in range(1, N_JOINTS)], dtype=np.int64)
#: Finger of each joint: 0 for the wrist, 1..5 thumb..pinky.
JOINT_FINGER = np.array([0] + [(i - 1) % 5 + 1 for i in range(1, N_JOINTS)], dtype=np.int64)
#: Parent of each joint (-1 for the wrist): roots hang from the wrist, layer l from layer l-1.
JOINT_PARENT = np.array([-1] + [0 if i <= 5 else i - 5 for i in range(1, N_JOINTS)], dtype=np.int64)
#: Bones as (parent, child) pairs, 20 of them: five palm bones, then layers 1..3.
BONES: tuple[tuple[int, int], ...] = tuple((int(JOINT_PARENT[c]), c) for c in range(1, N_JOINTS))
#: Joints of each layer.
LAYER_JOINTS: tuple[tuple[int, ...], ...] = (
    (0, 1, 2, 3, 4, 5),
    (6, 7, 8, 9, 10),
    (11, 12, 13, 14, 15),
    (16, 17, 18, 19, 20),
)
#: Each layer's joints as rows of the (N_JOINTS, 3) joints: they are consecutive.
LAYER_ROWS: tuple[slice, ...] = tuple(slice(j[0], j[-1] + 1) for j in LAYER_JOINTS)


def layer_slice(layer: int) -> slice:
    """Where φ_layer lives in the flat pose vector."""
    if layer == 0:
        return slice(0, 7)
    if not 1 <= layer <= 3:
        raise ValueError(f"layer must be 0..3, got {layer}")
    return slice(7 + 15 * (layer - 1), 7 + 15 * layer)


# -- default adult right hand, mm, in the hand frame (x radial, y distal, z palmar) --------

#: The hands a model can be: ``right`` (the geometry below) or ``left`` (its mirror image).
HAND_SIDES = ("right", "left")

#: Layer-0 joints (wrist, thumb CMC, index..pinky MCP), rigid in the hand frame. The thumb's
#: root stands out of the palm (z > 0); the ring and little fingers' roots curve slightly to it.
DEFAULT_PALM_MM = np.array([
    [0.0, 0.0, 0.0],      # wrist
    [24.0, 26.0, 10.0],   # thumb CMC
    [23.0, 86.0, 0.0],    # index MCP
    [0.0, 90.0, 0.0],     # middle MCP
    [-19.0, 84.0, 1.0],   # ring MCP
    [-35.0, 74.0, 3.0],   # pinky MCP
])
#: Bone lengths, (3 layers, 5 fingers): bone l runs from the layer l-1 joint to the layer l joint.
DEFAULT_BONE_MM = np.array([
    [44.0, 42.0, 46.0, 43.0, 34.0],   # thumb metacarpal; proximal phalanges
    [32.0, 25.0, 29.0, 27.0, 20.0],   # thumb proximal; middle phalanges
    [29.0, 23.0, 25.0, 24.0, 21.0],   # thumb distal; distal phalanges (to the tip)
])
#: Finger radius at each joint for rendering, (4 layers, 5 fingers) mm.
DEFAULT_RADIUS_MM = np.array([
    [12.5, 10.0, 10.5, 9.8, 8.8],
    [10.5, 9.0, 9.5, 8.8, 7.8],
    [9.5, 8.2, 8.6, 8.0, 7.0],
    [8.0, 7.2, 7.5, 7.0, 6.2],
])
#: Fixed twist of the thumb's root frame about the wrist → CMC axis (right hand; negative turns
#: its palmar z towards the index finger): the thumb nail faces sideways, so its flexion curls
#: it across the palm.
THUMB_ROOT_TWIST_RAD = np.deg2rad(-70.0)


@dataclass(frozen=True)
class HandShape:
    """Bone lengths and palm geometry of one hand, mm.

    ``scale`` scales the whole hand; ``bone_scale`` (3, 5) scales each finger bone on top of it;
    ``palm_scale`` (3,) scales the palm's layer-0 joints (and the renderer's palm volume) along the
    hand frame's axes on top of it: x the palm's width, y its length, z its thickness (the
    thumb's root stands further out of a thicker palm).
    ``side``: ``right`` (the arrays as given: a right hand, z palmar) or ``left`` (their mirror
    image through the palm plane, z negated in ``palm`` and ``root_frames``).
    """

    palm_mm: np.ndarray = field(default_factory=lambda: DEFAULT_PALM_MM.copy())
    bone_mm: np.ndarray = field(default_factory=lambda: DEFAULT_BONE_MM.copy())
    radius_mm: np.ndarray = field(default_factory=lambda: DEFAULT_RADIUS_MM.copy())
    scale: float = 1.0
    bone_scale: np.ndarray = field(default_factory=lambda: np.ones((3, 5)))
    side: str = "right"
    palm_scale: np.ndarray = field(default_factory=lambda: np.ones(3))

    def __post_init__(self) -> None:
        if self.side not in HAND_SIDES:
            raise ValueError(f"HandShape.side must be 'right' or 'left', got {self.side!r}")
        for name, shape in (("palm_mm", (6, 3)), ("bone_mm", (3, 5)), ("radius_mm", (4, 5)),
                            ("bone_scale", (3, 5)), ("palm_scale", (3,))):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"HandShape.{name} must have shape {shape}, got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"HandShape.{name} has non-finite values")
            object.__setattr__(self, name, value)
        if not (np.isfinite(self.scale) and 0.2 < self.scale < 5.0):
            raise ValueError(f"HandShape.scale must be in (0.2, 5), got {self.scale}")
        if np.any(self.bone_mm * self.bone_scale <= 0):
            raise ValueError("HandShape bone lengths must be positive")
        if np.any(self.palm_scale <= 0):
            raise ValueError(f"HandShape.palm_scale must be positive, got {self.palm_scale}")
        frames = _root_frames(self.palm_mm * self.palm_scale)
        if self.side == "left":
            frames = frames * np.array([1.0, 1.0, -1.0])[:, None]   # mirror_z @ frame
        frames.flags.writeable = False
        object.__setattr__(self, "_root_frames", frames)

    def scaled(self, scale: float) -> HandShape:
        """The same hand with a different global scale."""
        return replace(self, scale=float(scale))

    def with_side(self, side: str) -> HandShape:
        """The same hand as a right or a left one (``HAND_SIDES``)."""
        return self if side == self.side else replace(self, side=side)

    @property
    def z_sign(self) -> float:
        """+1 for a right hand, -1 for a left one: hand-frame z of this hand relative to the
        right-hand geometry (multiply a right hand's hand-frame z by it)."""
        return 1.0 if self.side == "right" else -1.0

    @property
    def palm(self) -> np.ndarray:
        """(6, 3) layer-0 joints in the hand frame, mm, scales (and a left hand's mirror) applied."""
        return self.palm_mm * self.palm_scale * (self.scale * np.array([1.0, 1.0, self.z_sign]))

    @property
    def bones(self) -> np.ndarray:
        """(3, 5) bone lengths, mm, scales applied."""
        return self.bone_mm * self.bone_scale * self.scale

    @property
    def radii(self) -> np.ndarray:
        """(4, 5) finger radii at each layer's joint, mm, scale applied."""
        return self.radius_mm * self.scale

    def root_frames(self) -> np.ndarray:
        """(5, 3, 3) frame of each wrist → root bone in the hand frame (columns x, y, z).

        y runs along the bone; x is the hand's x made orthogonal to it, z = x × y; the thumb's
        frame is twisted by ``THUMB_ROOT_TWIST_RAD`` about its y axis. For a left hand each frame
        is the right hand's mirrored in z (``diag(1, 1, -1) @ F``, an improper matrix): a chain of
        proper rotations after it places the mirror image of the right hand's joints, so forward
        and inverse kinematics need no case of their own. Computed once (read-only).
        """
        return self._root_frames


def _root_frames(palm_mm: np.ndarray) -> np.ndarray:
    # Scale-free: frames depend only on directions.
    frames = np.empty((5, 3, 3))
    for f in range(5):
        y = palm_mm[f + 1] - palm_mm[0]
        y = y / np.linalg.norm(y)
        x = np.array([1.0, 0.0, 0.0]) - y[0] * y
        x /= np.linalg.norm(x)
        z = np.cross(x, y)
        frames[f] = np.stack([x, y, z], axis=1)
    frames[0] = frames[0] @ rot_y(THUMB_ROOT_TWIST_RAD)
    return frames


DEFAULT_SHAPE = HandShape()


# -- anatomical limits --------------------------------------------------------------------------

def _direction_limits_to_abduction(palm_mm: np.ndarray) -> np.ndarray:
    """Abduction limits of the fingers' first bones from limits on their direction in the palm."""
    # Angle of the wrist → MCP line, radial positive; positive abduction turns ulnar.
    line = np.rad2deg(np.arctan2(palm_mm[2:, 0], palm_mm[2:, 1]))
    # Allowed finger direction relative to the hand's y axis, radial positive (degrees).
    direction = np.array([[-12.0, 28.0], [-18.0, 18.0], [-28.0, 12.0], [-45.0, 8.0]])
    return np.stack([line - direction[:, 1], line - direction[:, 0]], axis=1)


def _default_limits() -> np.ndarray:
    """(POSE_DIM, 2) lower/upper bounds; quaternion and position rows are unbounded."""
    lim = np.full((POSE_DIM, 2), [-np.inf, np.inf])
    deg = np.zeros((3, 5, 3, 2))  # layer, finger, (flex, abd, twist), (lo, hi)
    # Thumb: CMC→MCP (metacarpal), MCP→IP, IP→tip.
    deg[0, 0] = [[-25, 55], [-45, 20], [0, 0]]
    deg[1, 0] = [[-15, 65], [-12, 12], [0, 0]]
    deg[2, 0] = [[-20, 85], [-6, 6], [0, 0]]
    abd = _direction_limits_to_abduction(DEFAULT_PALM_MM)
    for f in range(1, 5):
        deg[0, f] = [[-30, 95], abd[f - 1], [0, 0]]
        deg[1, f] = [[-5, 110], [-6, 6], [0, 0]]
        deg[2, f] = [[-10, 90], [-6, 6], [0, 0]]
    lim[7:] = np.deg2rad(deg.reshape(45, 2))
    return lim


#: Anatomical limits of every pose parameter, (52, 2), radians for angles.
POSE_LIMITS = _default_limits()


def clamp_pose(pose: np.ndarray) -> np.ndarray:
    """Pose(s) with angles clipped to ``POSE_LIMITS`` and the quaternion normalised."""
    pose = np.array(pose, dtype=np.float64, copy=True)
    pose[..., 7:] = np.clip(pose[..., 7:], POSE_LIMITS[7:, 0], POSE_LIMITS[7:, 1])
    q = pose[..., 0:4]
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    pose[..., 0:4] = np.where(n > 0, q / np.where(n > 0, n, 1), [1.0, 0, 0, 0])
    return pose


def within_limits(pose: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Whether each pose's angles are inside ``POSE_LIMITS`` and its quaternion is unit."""
    pose = np.asarray(pose, dtype=np.float64)
    a = pose[..., 7:]
    ok = np.all((a >= POSE_LIMITS[7:, 0] - tol) & (a <= POSE_LIMITS[7:, 1] + tol), axis=-1)
    return ok & (np.abs(np.linalg.norm(pose[..., 0:4], axis=-1) - 1.0) < 1e-6)


# -- kinematics ---------------------------------------------------------------------------------

def local_rotation(angles: np.ndarray) -> np.ndarray:
    """(..., 3) (flexion, abduction, twist) → (..., 3, 3) ``Rx(flex) @ Rz(abd) @ Ry(twist)``."""
    angles = np.asarray(angles, dtype=np.float64)
    return rot_x(angles[..., 0]) @ rot_z(angles[..., 1]) @ rot_y(angles[..., 2])


def forward_kinematics(pose: np.ndarray, shape: HandShape = DEFAULT_SHAPE) -> np.ndarray:
    """L(φ): pose(s) (..., 52) → joints (..., 21, 3) in the camera frame, mm.

    Bone lengths and the palm are exactly those of ``shape``; the quaternion is normalised.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape[-1] != POSE_DIM:
        raise ValueError(f"pose must have {POSE_DIM} values in its last axis, got {pose.shape}")
    batch = pose.shape[:-1]
    R = quat_to_matrix(pose[..., 0:4])
    t = pose[..., 4:7]
    joints = np.empty((*batch, N_JOINTS, 3))
    joints[..., 0:6, :] = np.einsum("...ij,pj->...pi", R, shape.palm) + t[..., None, :]
    frames = R[..., None, :, :] @ shape.root_frames()            # (..., 5, 3, 3)
    angles = pose[..., 7:].reshape(*batch, 3, 5, 3)
    bones = shape.bones
    for layer in range(1, 4):
        frames = frames @ local_rotation(angles[..., layer - 1, :, :])
        prev = joints[..., 5 * layer - 4: 5 * layer + 1, :]
        joints[..., 5 * layer + 1: 5 * layer + 6, :] = prev + frames[..., :, 1] * bones[layer - 1][:, None]
    return joints


def fit_palm(joints: np.ndarray, shape: HandShape = DEFAULT_SHAPE) -> np.ndarray:
    """φ0 by Kabsch (Sec. 6): the rigid palm model fitted to six layer-0 joints, (..., 7)."""
    joints = np.asarray(joints, dtype=np.float64)
    R, t = kabsch(np.broadcast_to(shape.palm, (*joints.shape[:-2], 6, 3)), joints[..., 0:6, :])
    return np.concatenate([matrix_to_quat(R), t], axis=-1)


def inverse_kinematics(joints: np.ndarray, shape: HandShape = DEFAULT_SHAPE) -> np.ndarray:
    """Joints (..., 21, 3) → pose (..., 52): Kabsch for the palm, bone rotations for the fingers.

    Each bone rotation is recovered from the directions of the bone and its parent frame;
    twist is set to 0 (unobservable). For joints made by ``forward_kinematics`` with the same
    shape, ``forward_kinematics(inverse_kinematics(j)) == j`` up to rounding. Angles are not
    clipped: use ``clamp_pose`` to enforce the limits.
    """
    joints = np.asarray(joints, dtype=np.float64)
    if joints.shape[-2:] != (N_JOINTS, 3):
        raise ValueError(f"joints must have shape (..., 21, 3), got {joints.shape}")
    batch = joints.shape[:-2]
    pose = np.zeros((*batch, POSE_DIM))
    pose[..., 0:7] = fit_palm(joints, shape)
    R = quat_to_matrix(pose[..., 0:4])
    frames = R[..., None, :, :] @ shape.root_frames()
    for layer in range(1, 4):
        d = joints[..., 5 * layer + 1: 5 * layer + 6, :] - joints[..., 5 * layer - 4: 5 * layer + 1, :]
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        d = d / np.where(n > 0, n, 1.0)
        v = np.einsum("...fji,...fj->...fi", frames, d)            # direction in the parent frame
        abd = np.arcsin(np.clip(-v[..., 0], -1.0, 1.0))
        flex = np.arctan2(v[..., 2], v[..., 1])
        angles = np.stack([flex, abd, np.zeros_like(flex)], axis=-1)
        pose[..., layer_slice(layer)] = angles.reshape(*batch, 15)
        frames = frames @ local_rotation(angles)
    return pose


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """(..., 21, 3) → (..., 20) lengths of ``BONES``, mm."""
    joints = np.asarray(joints)
    parent = np.array([b[0] for b in BONES])
    child = np.array([b[1] for b in BONES])
    return np.linalg.norm(joints[..., child, :] - joints[..., parent, :], axis=-1)


def reference_bone_lengths(shape: HandShape = DEFAULT_SHAPE) -> np.ndarray:
    """(20,) bone lengths of ``shape`` in ``BONES`` order, mm."""
    palm = np.linalg.norm(shape.palm[1:] - shape.palm[0], axis=-1)
    return np.concatenate([palm, shape.bones.reshape(-1)])


def mirror_x(points: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """Mirror points in the camera's x (left hand ↔ right hand): (..., 3) → a new (..., 3) array
    of ``dtype``, x → −x. The one mirror of points: the estimator's (:mod:`hhpe.pipeline.mirror`)
    maps its joints back with it too."""
    out = np.array(points, dtype=dtype, copy=True)
    out[..., 0] *= -1.0
    return out




def mirror_pose(pose: np.ndarray) -> np.ndarray:
    """The pose (..., 52) of the other hand whose joints are the mirror image in the camera's x:
    ``forward_kinematics(mirror_pose(p), s.with_side(other)) == mirror_x(forward_kinematics(p, s))``.

    The rotation becomes ``diag(-1, 1, 1) @ R @ diag(1, 1, -1)`` (a proper rotation again: the
    camera's mirror and the hand frame's), the wrist ``x → −x``; the finger angles stay (they
    mean the same anatomical motion on either hand). An involution.

    That rotation is ``Rx(π) @ R @ Rz(π)`` (each diagonal is minus a half turn), so its
    quaternion is ``i ⊗ q ⊗ k = -(y, z, w, x)`` for ``q = (w, x, y, z)``: a permutation, made
    canonical (no matrices; this runs for every mirrored frame).
    """
    pose = np.array(pose, dtype=np.float64, copy=True)
    pose[..., 0:4] = quat_normalize(pose[..., [2, 3, 0, 1]])
    pose[..., 4] = -pose[..., 4]
    return pose


def chirality(joints: np.ndarray, min_bend_mm: float = 20.0) -> np.ndarray:
    """The handedness of labelled joints (..., 21, 3), +1 for a right hand, -1 for a left one,
    NaN where the fingers are too straight to tell; any frame of reference, mirrors excluded.

    ``sign((a × b) · f)`` with a = little finger's root → index root, b = wrist → middle root and
    f = the four fingers' bend (the sum of each tip minus its layer-1 joint), less its part along
    b: fingers flex towards the palm, and by the right-hand rule a × b points out of a right
    hand's palm. NaN when |f| < ``min_bend_mm``. A tight fist's distal phalanges point back
    towards the back of the hand, so it can read as the other hand: average over frames.
    """
    j = np.asarray(joints, dtype=np.float64)
    a = j[..., Joint.INDEX_MCP, :] - j[..., Joint.PINKY_MCP, :]
    b = j[..., Joint.MIDDLE_MCP, :] - j[..., Joint.WRIST, :]
    f = (j[..., 17:21, :] - j[..., 7:11, :]).sum(axis=-2)
    bn = b / np.linalg.norm(b, axis=-1, keepdims=True)
    f = f - np.sum(f * bn, axis=-1, keepdims=True) * bn
    s = np.sign(np.sum(np.cross(a, b) * f, axis=-1))
    return np.where(np.linalg.norm(f, axis=-1) >= min_bend_mm, s, np.nan)
