"""One-Euro smoothing: against a scalar reference, jitter, lag, NaN joints and resets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hhpe.pipeline.smooth import OneEuroFilter, OneEuroParams

DT = 1 / 30


def _reference(samples: np.ndarray, times: np.ndarray, p: OneEuroParams) -> np.ndarray:
    """The filter of Casiez et al. for one 3-D point, written out sample by sample."""
    def alpha(fc: float, dt: float) -> float:
        tau = 1.0 / (2 * math.pi * fc)
        return 1.0 / (1.0 + tau / dt)

    out = []
    x_hat = dx_hat = t_prev = None
    for x, t in zip(samples, times, strict=True):
        if x_hat is None:
            x_hat, dx_hat = x.astype(float), np.zeros(3)
        else:
            dt = t - t_prev
            dx_hat = alpha(p.d_cutoff, dt) * (x - x_hat) / dt + (1 - alpha(p.d_cutoff, dt)) * dx_hat
            a = alpha(p.min_cutoff + p.beta * float(np.linalg.norm(dx_hat)), dt)
            x_hat = a * x + (1 - a) * x_hat
        t_prev = t
        out.append(x_hat.copy())
    return np.array(out)


def test_matches_the_scalar_reference_for_every_joint():
    rng = np.random.default_rng(0)
    p = OneEuroParams(min_cutoff=1.5, beta=0.05, d_cutoff=2.0)
    n = 60
    times = np.cumsum(rng.uniform(0.8, 1.2, n) * DT)
    path = np.cumsum(rng.normal(0, 3, (n, 21, 3)), axis=0) + rng.normal(0, 2, (n, 21, 3)) + 400.0
    f = OneEuroFilter(p)
    got = np.array([f(path[i], times[i]) for i in range(n)])
    assert got.dtype == np.float32 and got.shape == (n, 21, 3)
    for j in (0, 7, 20):
        np.testing.assert_allclose(got[:, j], _reference(path[:, j], times, p), atol=1e-3)


def test_reduces_jitter_of_a_still_hand_and_follows_a_moving_one():
    rng = np.random.default_rng(1)
    still = np.full((21, 3), 500.0) + rng.normal(0, 4.0, (300, 21, 3))
    f = OneEuroFilter()
    out = np.array([f(x, i * DT) for i, x in enumerate(still)])[30:]
    assert out.std(axis=0).mean() < 0.6 * still[30:].std(axis=0).mean()   # measured: 0.43
    # A hand moving at 300 mm/s: the lag stays small, and a higher beta lags less.
    lags = []
    for beta in (0.0, OneEuroParams().beta, 0.2):
        f = OneEuroFilter(OneEuroParams(beta=beta))
        ramp = [np.full((21, 3), 300.0 * i * DT) for i in range(90)]
        last = [f(x, i * DT) for i, x in enumerate(ramp)][-1]
        lags.append(float(np.abs(ramp[-1] - last).max()))
    assert lags[0] > lags[1] > lags[2]
    assert lags[1] < 30.0


def test_first_sample_nan_joints_and_resets():
    f = OneEuroFilter()
    x = np.arange(63, dtype=np.float32).reshape(21, 3)
    np.testing.assert_array_equal(f(x, 0.0), x)              # the first sample passes through
    y = x + 10
    y[4] = np.nan
    out = f(y, DT)
    assert np.isnan(out[4]).all() and np.isfinite(np.delete(out, 4, axis=0)).all()
    z = x + 20
    out = f(z, 2 * DT)
    np.testing.assert_array_equal(out[4], z[4])              # joint 4 restarts from its next value
    assert not np.allclose(out[5], z[5])                      # the others are still filtered
    np.testing.assert_array_equal(f(x, DT), x)               # time went backwards (a loop): restart
    np.testing.assert_array_equal(f(z, DT + 5.0), z)          # a long gap: restart


@pytest.mark.parametrize("kwargs", [{"min_cutoff": 0}, {"beta": -1}, {"d_cutoff": math.nan},
                                    {"reset_after_s": 0}])
def test_bad_parameters(kwargs):
    with pytest.raises(ValueError, match="One-Euro"):
        OneEuroParams(**kwargs)


def test_wrong_shape():
    with pytest.raises(ValueError, match="expects"):
        OneEuroFilter()(np.zeros((20, 3)), 0.0)
