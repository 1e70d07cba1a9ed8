"""One-Euro smoothing of the published joints (Casiez, Roussel, Vogel, CHI 2012), vectorised.

The One-Euro filter is a low-pass filter whose cutoff rises with speed: a still hand is
smoothed hard (jitter goes), a moving one lightly (little lag). Per sample, with ``dt`` the time
since the previous sample::

    alpha(fc)  = 1 / (1 + 1 / (2π · fc · dt))
    dx̂        = alpha(d_cutoff) · (x − x̂_prev) / dt + (1 − alpha(d_cutoff)) · dx̂_prev
    fc         = min_cutoff + beta · |dx̂|
    x̂         = alpha(fc) · x + (1 − alpha(fc)) · x̂_prev

Here ``x`` is the (21, 3) joints in mm and ``|dx̂|`` is each joint's 3-D speed (mm/s), so one
cutoff serves the three coordinates of a joint (the filter does not depend on the axes).
Time comes from the frames' capture timestamps, so a replay at any speed (``--fast``) is
filtered as recorded. A joint that is NaN (no estimate) is NaN out and restarts from its next
value; time going backwards (a ``--loop`` wrap) or a gap longer than ``reset_after_s``
restarts every joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OneEuroParams:
    """One-Euro parameters for joints in mm.

    Attributes:
        min_cutoff: cutoff frequency of a still joint, Hz. Lower: less jitter, more lag when slow.
        beta: how fast the cutoff rises with speed, Hz per (mm/s). Higher: less lag when fast.
        d_cutoff: cutoff of the speed estimate, Hz.
        reset_after_s: a gap between samples longer than this restarts the filter, s.
    """

    min_cutoff: float = 1.0
    beta: float = 0.02
    d_cutoff: float = 1.0
    reset_after_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("min_cutoff", "d_cutoff", "reset_after_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"One-Euro {name} must be > 0, got {v}")
        if not (math.isfinite(self.beta) and self.beta >= 0):
            raise ValueError(f"One-Euro beta must be >= 0, got {self.beta}")


def _alpha(cutoff_hz: np.ndarray | float, dt_s: float) -> np.ndarray | float:
    return 1.0 / (1.0 + 1.0 / (2.0 * math.pi * cutoff_hz * dt_s))


class OneEuroFilter:
    """One-Euro filter over an array of points (default (21, 3) joints, mm); see the module docstring.

    Keeps its state between calls: one filter per stream. Not thread-safe.
    """

    def __init__(self, params: OneEuroParams = OneEuroParams(), shape: tuple[int, int] = (21, 3)) -> None:
        self.params = params
        self.shape = shape
        self._x = np.zeros(shape)            # filtered position, mm
        self._dx = np.zeros(shape)           # filtered velocity, mm/s
        self._valid = np.zeros(shape[0], dtype=bool)   # rows with a filter state
        self._t: float | None = None

    def reset(self) -> None:
        self._valid[:] = False
        self._t = None

    def __call__(self, x: np.ndarray, t_s: float) -> np.ndarray:
        """Filter one sample.

        Args:
            x: (N, 3) points, mm (NaN rows: no estimate).
            t_s: its timestamp, s.

        Returns:
            (N, 3) float32 filtered points (a new array), NaN where ``x`` is NaN.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape != self.shape:
            raise ValueError(f"OneEuroFilter expects {self.shape}, got {x.shape}")
        p = self.params
        dt = None if self._t is None else t_s - self._t
        if dt is None or not (0.0 < dt <= p.reset_after_s):
            self._valid[:] = False
        self._t = t_s
        finite = np.isfinite(x).all(axis=1)
        fresh = finite & ~self._valid          # rows that (re)start: output the sample itself
        going = finite & self._valid
        if going.any():
            a_d = _alpha(p.d_cutoff, dt)
            dx = (x[going] - self._x[going]) / dt
            dx_hat = a_d * dx + (1.0 - a_d) * self._dx[going]
            cutoff = p.min_cutoff + p.beta * np.linalg.norm(dx_hat, axis=1)
            a = _alpha(cutoff, dt)[:, None]
            self._x[going] = a * x[going] + (1.0 - a) * self._x[going]
            self._dx[going] = dx_hat
        self._x[fresh] = x[fresh]
        self._dx[fresh] = 0.0
        self._valid = finite
        out = self._x.astype(np.float32)
        out[~finite] = np.nan
        return out
