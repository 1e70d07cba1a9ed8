"""Spatial attention Φ: inverse, torch/numba agreement, angle convention."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hhpe.models import torch_attention as TA
from hhpe.pipeline.attention import (
    CONTEXT,
    attend,
    attention_matrix,
    from_attended,
    from_attention,
    in_plane_angle,
    kinematic_context,
    pyramid,
    to_attention,
    warp,
)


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


@pytest.mark.slow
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


def test_the_fused_runtime_crops_are_the_torch_patches_of_training():
    """attend + pyramid (the estimator's per-layer crops, one call per level) give what training's
    torch patches give, and from_attended is Φ̄ of the residuals."""
    from hhpe.models.train import patches

    rng = np.random.default_rng(3)
    img = rng.uniform(-1, 1, size=(1, 1, 64, 64)).astype(np.float32)
    centres = np.column_stack([rng.uniform(-1.1, 1.1, (5, 2)), rng.normal(size=5)])   # some near the border
    theta, b = 0.7, 0.3
    half, quarter = np.empty((1, 1, 32, 32), np.float32), np.empty((1, 1, 16, 16), np.float32)
    pyramid(img, half, quarter)
    np.testing.assert_allclose(quarter, img.reshape(1, 1, 16, 4, 16, 4).mean(axis=(3, 5)), atol=1e-6)
    fine = rng.uniform(-1, 1, size=(1, 1, 128, 128)).astype(np.float32)
    out, A = np.empty((5, 4, 24, 24), np.float32), np.empty((5, 2, 3))
    attend(quarter, theta, centres, 4 * b, 1.0, A, out, 2)
    attend(half, theta, centres, 2 * b, 1.0, A, out, 1)
    attend(fine, theta, centres, b / 2, 1.0, A, out, 3)
    attend(img, theta, centres, b, 1.0, A, out, 0)
    ref, A_ref = patches(torch.from_numpy(img), torch.from_numpy(fine), torch.tensor([theta]),
                         torch.from_numpy(centres)[None].float(), b)
    np.testing.assert_allclose(out, ref.numpy(), atol=1e-4)
    np.testing.assert_allclose(A, A_ref.numpy(), atol=1e-6)
    np.testing.assert_allclose(A, attention_matrix(np.full(5, theta), centres[:, :2], b), atol=1e-12)
    res, joints = rng.normal(size=(5, 3)), np.empty((5, 3))
    from_attended(A, b, centres, res, joints)
    np.testing.assert_allclose(joints[:, :2], from_attention(A, np.column_stack([res[:, :2], np.zeros(5)])[:, None])
                               [:, 0, :2], atol=1e-12)
    np.testing.assert_allclose(joints[:, 2], centres[:, 2] + b * res[:, 2], atol=1e-12)
    # The finger stages' kinematic context, from the same A: what training's torch context gives.
    from hhpe.models.train import kinematic_context as torch_context

    ctx = np.empty((5, CONTEXT), np.float32)
    kinematic_context(A, b, centres, ctx)
    np.testing.assert_allclose(ctx, torch_context(A_ref, torch.from_numpy(centres)[None].float(), b).numpy(),
                               atol=1e-5)
    np.testing.assert_allclose(ctx[:, 0], centres[:, 2], atol=1e-6)
    for k in range(5):   # each crop's own anchor is the origin of its attended space
        np.testing.assert_allclose(ctx[k, 1 + 3 * k: 4 + 3 * k], 0.0, atol=1e-6)
        others = to_attention(A[k], centres)
        np.testing.assert_allclose(ctx[k, 1:].reshape(5, 3)[:, :2], others[:, :2], atol=1e-5)
        np.testing.assert_allclose(ctx[k, 1:].reshape(5, 3)[:, 2], (centres[:, 2] - centres[k, 2]) / b, atol=1e-5)
