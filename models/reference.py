"""The torch reference of the whole Hier_SA cascade, which the tests hold the ONNX run time
(:mod:`hhpe.pipeline.estimator`) to. It imports torch: nothing at run time imports it."""

from __future__ import annotations

import torch

from hhpe.models.train import (
    Cascade,
    apply_residual,
    in_plane_angle,
    lambda_crops,
    layer_stages,
    patches,
    refine_of,
    run_stage,
    select_heads,
)


def torch_hier_sa(c: Cascade, x: torch.Tensor, fine: torch.Tensor) -> torch.Tensor:
    """The whole Hier_SA cascade in torch on crops ``x`` (N, 1, 64, 64) and ``fine`` (N, 1, 128,
    128) → (N, 21, 3) crop coordinates: the reference the ONNX run time is tested against."""
    with torch.no_grad():
        out, lam = c.nets["hier_sa.init"](x)
        s0 = out.view(-1, 6, 3)
        th = in_plane_angle(s0)
        b = c.b["hier_sa.ref0"]
        crops, A = lambda_crops(lam, th, s0, b)
        s0 = apply_residual(A, b, s0.reshape(-1, 3), select_heads(c.nets["hier_sa.ref0"](crops), 6)).view(-1, 6, 3)
        th = in_plane_angle(s0)   # the finger layers attend at the refined palm's angle, as in training
        joints = [s0]
        prev = s0[:, 1:6]
        for layer in (1, 2, 3):
            for name in layer_stages(layer, refine_of(c.nets)):
                b = c.b[name]
                p, A = patches(x, fine, th, prev, b)
                r = select_heads(run_stage(c.nets[name], p, A, prev, b), 5)
                prev = apply_residual(A, b, prev.reshape(-1, 3), r).view(-1, 5, 3)
            joints.append(prev)
        return torch.cat(joints, dim=1)


