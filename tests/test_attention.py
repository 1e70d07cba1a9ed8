"""Spatial attention Φ: inverse, torch/numba agreement, angle convention."""

from __future__ import annotations

import numpy as np
import torch

from hhpe.models import torch_attention as TA
from hhpe.pipeline.attention import attention_matrix, from_attention, in_plane_angle, to_attention, warp


def test_phi_and_its_inverse_invert_each_other():
    rng = np.random.default_rng(0)
    A = attention_matrix(rng.uniform(-np.pi, np.pi, 50), rng.uniform(-1, 1, (50, 2)), rng.uniform(0.1, 2, 50))
    p = rng.normal(size=(50, 7, 3))
    np.testing.assert_allclose(from_attention(A, to_attention(A, p)), p, atol=1e-12)
    np.testing.assert_allclose(to_attention(A, from_attention(A, p)), p, atol=1e-12)
    q = to_attention(A, p)
    assert np.array_equal(q[..., 2], p[..., 2])  # z unchanged
    # The centre maps to the origin of the attended space.
    np.testing.assert_allclose(to_attention(A, np.concatenate([A[:, None, :, 2], np.zeros((50, 1, 1))], -1))[..., :2],
                               0, atol=1e-12)


def test_numba_and_torch_crops_agree():
    rng = np.random.default_rng(1)
    for C, H, h, pad in ((1, 64, 24, 1.0), (48, 16, 8, 0.0)):
        src = rng.normal(size=(3, C, H, H)).astype(np.float32)
        K = 9
        A = attention_matrix(rng.uniform(-3, 3, K), rng.uniform(-1.2, 1.2, (K, 2)), rng.uniform(0.1, 1.5, K))
        idx = rng.integers(0, 3, K)
        out = np.empty((K, C, h, h), np.float32)
        warp(src, idx, A, pad, out)
        ref = TA.warp(torch.from_numpy(src[idx]), torch.from_numpy(A).float(), (h, h), pad=pad).numpy()
        np.testing.assert_allclose(out, ref, atol=1e-4)
    # The torch matrix and point maps are the numpy ones.
    th, t, b = rng.uniform(-3, 3, 4), rng.uniform(-1, 1, (4, 2)), rng.uniform(0.2, 1, 4)
    At = TA.attention_matrix(torch.from_numpy(th), torch.from_numpy(t), torch.from_numpy(b))
    np.testing.assert_allclose(At.numpy(), attention_matrix(th, t, b), atol=1e-12)
    p = rng.normal(size=(4, 5, 3))
    np.testing.assert_allclose(TA.to_attention(At, torch.from_numpy(p)).numpy(),
                               to_attention(attention_matrix(th, t, b), p), atol=1e-10)


def test_attention_turns_the_hand_upright():
    wrist, middle = np.array([0.1, 0.2]), np.array([0.4, -0.1])  # pointing up and to the right
    th = in_plane_angle(wrist, middle)
    A = attention_matrix(np.array([th]), wrist[None], 1.0)
    p = to_attention(A, np.array([[[*middle, 0.0]]]))[0, 0]
    assert abs(p[0]) < 1e-12 and p[1] < 0  # straight up in the attended space
    # An identity crop reproduces the image.
    img = np.random.default_rng(2).normal(size=(1, 1, 16, 16)).astype(np.float32)
    out = np.empty_like(img)
    warp(img, np.zeros(1, np.int64), attention_matrix(np.zeros(1), np.zeros((1, 2)), 1.0), 0.0, out)
    np.testing.assert_allclose(out, img, atol=1e-6)
