"""The one Frame type that every source produces and every stage consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hhpe.models.camera import Intrinsics


@dataclass(frozen=True)
class Frame:
    """One depth frame with its metadata.

    Attributes:
        depth_mm: (H, W) uint16 depth in millimetres, 0 = no measurement.
        intrinsics: pinhole intrinsics of ``depth_mm``.
        capture_ns: capture timestamp, nanoseconds (the recording's own clock; for datasets
            without timestamps, ``index`` times the nominal frame period).
        source: name of the source, e.g. ``"replay:nyu"``.
        index: position of the frame in its source, from 0.
        joints_mm: (21, 3) float32 ground truth in our joint order (``hhpe.models.hand.Joint``),
            camera frame, mm, y down; rows of NaN for joints the dataset has no counterpart for;
            None when the source has no labels.
        native_joints_mm: (K, 3) float32 ground truth in the dataset's own joint order, same frame.
        native_layout: name of that order (``"nyu36"``, ``"icvl16"``, ``"msra21"``, ``"hhpe21"``).
        label: where the frame came from (a file path or a description), for error messages.
        extras: small source-specific metadata (subject, sequence, ...), JSON-serialisable.
    """

    depth_mm: np.ndarray
    intrinsics: Intrinsics
    capture_ns: int
    source: str
    index: int
    joints_mm: np.ndarray | None = None
    native_joints_mm: np.ndarray | None = None
    native_layout: str | None = None
    label: str = ""
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        d = self.depth_mm
        if not isinstance(d, np.ndarray) or d.dtype != np.uint16 or d.ndim != 2:
            raise TypeError(f"Frame.depth_mm must be a 2-D uint16 array, got "
                            f"{getattr(d, 'dtype', type(d))} {getattr(d, 'shape', '')}")
        if d.shape != self.intrinsics.shape:
            raise ValueError(f"Frame.depth_mm has shape {d.shape} but its intrinsics say "
                             f"{self.intrinsics.shape}")
        if self.joints_mm is not None and np.shape(self.joints_mm) != (21, 3):
            raise ValueError(f"Frame.joints_mm must be (21, 3), got {np.shape(self.joints_mm)}")

    @property
    def has_labels(self) -> bool:
        return self.joints_mm is not None
