"""Pictures of the renderer's sensor families, and of real depth frames drawn the same way, so
that they can be compared by eye (docs/renderer.md, docs/images/sensor-*.png).

    python -m hhpe.replay.domain_pictures DIR [--real PNG --unit-mm 0.125 --fx ... --centre U,V,Z]

writes ``DIR/sensor-<family>.png`` for every family of ``hhpe.replay.domain.SENSOR_FAMILIES``:
a frame of ``synthetic:nyu?domain=wide&mode=iid&seed=21&sensor=<family>`` (the shifted domain's
for the family only it has), whole and with the 300 mm around the palm enlarged, depth coloured
from 150 mm in front of the palm (red) to 450 mm behind it (blue), no depth black. ``--real``
adds ``DIR/real-<folder>-<name>.png``: a 16-bit depth PNG drawn the same way around ``--centre``.
"""

from __future__ import annotations

import numpy as np

#: The frame of ``synthetic:nyu?domain=...&mode=iid&seed=PICTURE_SEED`` each picture shows.
PICTURE_SEED = 21
PICTURE_FRAME = 2
ZOOM_MM = 300.0


def coloured_depth(depth_mm: np.ndarray, near_mm: float, far_mm: float) -> np.ndarray:
    """(H, W, 3) uint8 BGR: ``depth_mm`` from ``near_mm`` (red) to ``far_mm`` (blue), 0 black."""
    import cv2

    v = np.clip((depth_mm.astype(np.float32) - near_mm) / (far_mm - near_mm), 0.0, 1.0)
    img = cv2.applyColorMap((255 - v * 255).astype(np.uint8), cv2.COLORMAP_JET)
    img[depth_mm == 0] = 0
    return img


def depth_panel(depth_mm: np.ndarray, fx: float, centre_uvz: tuple[float, float, float], title: str) -> np.ndarray:
    """The whole frame (480 × 360) and the ``ZOOM_MM`` around ``centre_uvz`` (px, px, mm) enlarged."""
    import cv2

    u, v, z = centre_uvz
    full = coloured_depth(depth_mm, z - 150.0, z + 450.0)
    half = int(round(fx * ZOOM_MM / 2.0 / z))
    pad = np.pad(full, ((half, half), (half, half), (0, 0)))
    zoom = pad[int(v): int(v) + 2 * half, int(u): int(u) + 2 * half]
    zoom = cv2.resize(zoom, (360, 360), interpolation=cv2.INTER_NEAREST)
    small = cv2.resize(full, (480, 360), interpolation=cv2.INTER_AREA)
    img = np.hstack([small, np.full((360, 6, 3), 255, np.uint8), zoom])
    cv2.putText(img, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def family_picture(family: str) -> np.ndarray:
    """The picture of one sensor family (see the module docstring)."""
    from hhpe.replay import domain as D
    from hhpe.replay.sources import open_source

    domain = "wide" if family in {f.name for f, _ in D.WIDE.sensors} else "shift"
    uri = f"synthetic:nyu?domain={domain}&mode=iid&seed={PICTURE_SEED}&sensor={family}"
    f = open_source(uri)[PICTURE_FRAME]
    palm = f.joints_mm[[0, 2, 3, 4, 5]].mean(axis=0)
    u, v, z = f.intrinsics.project(palm[None])[0]
    return depth_panel(f.depth_mm, f.intrinsics.fx, (u, v, z), f"{family}  ({uri} frame {PICTURE_FRAME})")


if __name__ == "__main__":   # the command lives in hhpe.replay.cli
    from hhpe.replay.cli import domain_pictures_main

    raise SystemExit(domain_pictures_main())
