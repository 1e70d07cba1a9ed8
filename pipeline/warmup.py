"""A first run's one-time costs: compiling the numba kernels an estimator uses, before its first frame.

numba compiles a kernel on its first call and keeps it in its on-disk cache; a fresh install
(an empty cache) compiles every kernel the first frame needs (docs/benchmarks.md, "Cold start",
has what each costs). :func:`warm_up` runs an estimator once on :func:`warmup_frame`, a drawn
hand that every stage takes (the localiser finds it, the cascade and the PSO run on it), so the
kernels compile (or load from the cache) before the stream starts, whatever the source: a camera
whose first frames have no hand compiles nothing mid-stream. The kernels are typed by the
estimator's own arrays, so what compiles here is exactly what real frames call (tested).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import HhpeError

#: The warm-up frame's camera (NYU's Kinect, 640×480) and the hand's distance, mm.
WARMUP_INTRINSICS = Intrinsics(fx=588.0, fy=588.0, cx=320.0, cy=240.0, width=640, height=480)
WARMUP_DEPTH_MM = 450.0
_PALM_RADIUS_MM = 40.0
_FINGER_LENGTH_MM = 75.0
_FINGER_WIDTH_MM = 17.0
#: The fingers' directions, degrees from straight up (the thumb the first, to the side).
_FINGER_ANGLES_DEG = (-75.0, -30.0, -10.0, 10.0, 30.0)


def warmup_frame() -> tuple[np.ndarray, Intrinsics]:
    """A depth frame (480, 640) uint16 mm of a hand-like shape facing the camera at
    ``WARMUP_DEPTH_MM``: a palm disc and five fingers, nothing behind it (0: no depth)."""
    k = WARMUP_INTRINSICS
    depth = np.zeros(k.shape, dtype=np.uint16)
    px = k.fx / WARMUP_DEPTH_MM   # pixels per mm at the hand's depth
    cu, cv = k.cx, k.cy + 40.0
    z = int(WARMUP_DEPTH_MM)
    cv2.circle(depth, (round(cu), round(cv)), round(_PALM_RADIUS_MM * px), z, thickness=-1)
    for angle in _FINGER_ANGLES_DEG:
        a = math.radians(angle)
        du, dv = math.sin(a), -math.cos(a)
        base = (cu + du * _PALM_RADIUS_MM * 0.8 * px, cv + dv * _PALM_RADIUS_MM * 0.8 * px)
        tip = (base[0] + du * _FINGER_LENGTH_MM * px, base[1] + dv * _FINGER_LENGTH_MM * px)
        cv2.line(depth, (round(base[0]), round(base[1])), (round(tip[0]), round(tip[1])), z - 10,
                 thickness=round(_FINGER_WIDTH_MM * px))
    return depth, k


def warm_up(estimator) -> None:
    """Run ``estimator`` (any callable the stream takes) once on :func:`warmup_frame`: its kernels
    compile or load now. Then its ``reset()``, where it has one: the drawn hand teaches it nothing."""
    depth, k = warmup_frame()
    try:
        estimator(depth, k)
    except HhpeError:   # a variant that refuses the drawn hand has compiled what it reached
        pass
    reset = getattr(estimator, "reset", None)
    if reset is not None:
        reset()
