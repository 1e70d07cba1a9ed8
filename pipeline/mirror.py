"""Mirroring a depth frame in the camera's x: how networks trained on one hand estimate the other.

A right hand seen in a mirror is a left hand. Flipping a depth image horizontally (column
u → W−1−u) and setting ``cx' = W−1−cx`` gives exactly the image the same camera would see of the
scene mirrored in x (every point (x, y, z) → (−x, y, z)): the back-projection of pixel u' of the
flipped image is ((u' − cx') z / fx, …) = (−(u − cx) z / fx, …). So the estimator runs the
networks on the flipped image and maps what they find back with x → −x (joints, the hand's
centre), and a pose of the networks' hand with ``mirror_pose`` (a pose of the other hand).
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import cv2
import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import HAND_SIDES, mirror_pose, mirror_x

if TYPE_CHECKING:
    from hhpe.pipeline.estimator import Estimate
    from hhpe.replay.sources import Source


#: The hand to expect when neither the user nor the source says (NYU's and MSRA's subjects, and
#: most people, hold up a right hand).
DEFAULT_HAND = "right"


def hand_in_view(source: Source, given: str | None = None) -> str:
    """The hand an estimator should expect: ``given`` (``--hand``), else the source's own
    (``Source.hand``, where it knows), else ``DEFAULT_HAND``."""
    if given is not None:
        return given
    return source.hand if source.hand in HAND_SIDES else DEFAULT_HAND


class HandMirror:
    """The scene mirrored in, what was found in it mirrored back out.

    Owns one depth buffer (reused while the image size stays the same), so mirroring a frame
    allocates nothing but the small output arrays.
    """

    def __init__(self) -> None:
        self._buf: np.ndarray | None = None
        self._k: tuple[Intrinsics, Intrinsics] | None = None

    @staticmethod
    def intrinsics(k: Intrinsics) -> Intrinsics:
        """The intrinsics of the flipped image: ``cx' = W − 1 − cx``."""
        return Intrinsics(fx=k.fx, fy=k.fy, cx=k.width - 1 - k.cx, cy=k.cy, width=k.width, height=k.height)

    def depth_in(self, depth_mm: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, Intrinsics]:
        """The mirrored depth image (a buffer owned by this object) and its intrinsics."""
        if self._buf is None or self._buf.shape != depth_mm.shape:
            self._buf = np.empty_like(depth_mm)
        cv2.flip(depth_mm, 1, dst=self._buf)
        if self._k is None or self._k[0] != k:
            self._k = (k, self.intrinsics(k))
        return self._buf, self._k[1]

    @staticmethod
    def estimate_out(est: Estimate) -> Estimate:
        """An estimate made on the mirrored frame, in the real camera: joints (float32) and centre
        x → −x (``mirror_x``), the pose that of the other hand (``mirror_pose``)."""
        return replace(
            est,
            joints_mm=mirror_x(est.joints_mm, np.float32),
            # The centre goes through float32 as the joints do (what the estimates have always held).
            centre_mm=None if est.centre_mm is None else mirror_x(est.centre_mm, np.float32).astype(np.float64),
            pose=None if est.pose is None else mirror_pose(est.pose),
        )
