"""Pinhole cameras: intrinsics, presets, projection. Camera frame: x right, y down, z forward, mm.

Pixel centres are at integer coordinates: ``u = fx·x/z + cx``, ``v = fy·y/z + cy``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth image, pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValueError(f"Intrinsics.{name} must be finite, got {v}")
            object.__setattr__(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (0 < int(self.width) <= 8192 and 0 < int(self.height) <= 8192):
            raise ValueError(f"image size {self.width}x{self.height} is out of range (1..8192)")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def K(self) -> np.ndarray:
        """3×3 camera matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the depth image."""
        return (self.height, self.width)

    def project(self, xyz_mm: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points → (..., 3) (u px, v px, depth mm)."""
        xyz = np.asarray(xyz_mm, dtype=np.float64)
        z = xyz[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * xyz[..., 0] / z + self.cx
            v = self.fy * xyz[..., 1] / z + self.cy
        return np.stack([u, v, z], axis=-1)

    def backproject(self, uvd: np.ndarray) -> np.ndarray:
        """(..., 3) (u px, v px, depth mm) → (..., 3) camera-frame points, mm."""
        uvd = np.asarray(uvd, dtype=np.float64)
        z = uvd[..., 2]
        return np.stack([(uvd[..., 0] - self.cx) * z / self.fx, (uvd[..., 1] - self.cy) * z / self.fy, z],
                        axis=-1)

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> Intrinsics:
        return cls(fx=d["fx"], fy=d["fy"], cx=d["cx"], cy=d["cy"], width=d["width"], height=d["height"])


#: Kinect of the NYU dataset (Tompson et al. 2014), 640×480.
NYU_KINECT = Intrinsics(fx=588.03, fy=587.07, cx=320.0, cy=240.0, width=640, height=480)
#: Intel Creative camera of ICVL (Tang et al. 2014) as used by the standard tables, 320×240.
ICVL_CAMERA = Intrinsics(fx=240.99, fy=240.96, cx=160.0, cy=120.0, width=320, height=240)
#: MSRA 2015 (Sun et al.), 320×240.
MSRA_CAMERA = Intrinsics(fx=241.42, fy=241.42, cx=160.0, cy=120.0, width=320, height=240)
#: Luxonis OAK-D stereo depth at 640×400 (OV9282 mono pair, about 72° horizontal field of view).
OAK_D_640x400 = Intrinsics(fx=441.0, fy=441.0, cx=320.0, cy=200.0, width=640, height=400)

CAMERA_PRESETS: dict[str, Intrinsics] = {
    "nyu": NYU_KINECT,
    "icvl": ICVL_CAMERA,
    "msra": MSRA_CAMERA,
    "oak": OAK_D_640x400,
}
