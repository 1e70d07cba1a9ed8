"""Φ in torch for training (affine grid + bilinear sampling): the same maths as the numba
kernel ``hhpe.pipeline.attention.warp`` used at run time (a test checks they agree)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def warp(src: torch.Tensor, A: torch.Tensor, size: tuple[int, int], pad: float = 0.0) -> torch.Tensor:
    """``src`` (K, C, H, W), ``A`` (K, 2, 3) Φ matrices → (K, C, h, w); outside the input → ``pad``."""
    grid = F.affine_grid(A.to(src.dtype), [src.shape[0], src.shape[1], *size], align_corners=False)
    out = F.grid_sample(src - pad, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out + pad


def attention_matrix(theta: torch.Tensor, t_xy: torch.Tensor, b: torch.Tensor | float) -> torch.Tensor:
    """(..., 2, 3) Φ matrices, as ``hhpe.pipeline.attention.attention_matrix``."""
    b = torch.as_tensor(b, dtype=theta.dtype).expand_as(theta)
    c, s = torch.cos(theta) * b, torch.sin(theta) * b
    row0 = torch.stack([c, s, t_xy[..., 0]], dim=-1)
    row1 = torch.stack([-s, c, t_xy[..., 1]], dim=-1)
    return torch.stack([row0, row1], dim=-2)


def to_attention(A: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Points (..., K, 3) → the attended space of ``A`` (..., 2, 3); z unchanged."""
    Minv = torch.linalg.inv(A[..., :, :2])
    xy = torch.einsum("...ij,...kj->...ki", Minv, points[..., :2] - A[..., None, :, 2])
    return torch.cat([xy, points[..., 2:]], dim=-1)


def from_attention(A: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Φ̄: points (..., K, 3) of the attended space → the input space."""
    xy = torch.einsum("...ij,...kj->...ki", A[..., :, :2], points[..., :2]) + A[..., None, :, 2]
    return torch.cat([xy, points[..., 2:]], dim=-1)
