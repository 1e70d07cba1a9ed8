"""The networks (torch; training only — run time uses their ONNX exports).

Inputs are the normalised 64×64 cube crop (hhpe.pipeline.segment); the multi-resolution inputs
of the paper (full, /2, /4) are made inside the networks by 2×2 average pooling, so the
exported models take the one crop. The finger layers' patches (``PATCH_LEVELS``) add a finer
level from the same cube cropped at 128×128. Joint outputs are crop coordinates (layer-0 initialisers and
holistic nets) or offsets/residuals in the attended space of Φ (refinement and layer nets).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from hhpe.pipeline.attention import CONTEXT as ATTENTION_CONTEXT

IMAGE = 64          # crop size
LAMBDA = 16         # side of the feature maps Λ given to refinement stages
LAMBDA_CROP = 8     # side of Φ's crops of Λ
PATCH = 24          # side of the per-finger multi-resolution patches of layers 1–3
FINE = 2 * IMAGE    # side of the fine crop (the same cube, twice the resolution)
#: The channels of the layer 1–3 patches, as the multiple of the layer's Φ scale b each samples at:
#: the crop at b, its /2 and /4 means at 2b and 4b (the paper's levels), and the fine crop at b/2
#: (the same 24 pixels over half the extent: the crop's pixels are ~4.7 mm, the fine crop's ~2.3).
PATCH_LEVELS = (1.0, 2.0, 4.0, 0.5)
MAX_REFINE = 2      # refinement stages a finger layer may have (K_l)
HIDDEN = 256        # the hidden layer of the regressors' and the crop networks' heads, by default
#: The kinematic context beside a finger-layer stage's patch (``hhpe-train``'s default; not in the
#: paper): its anchor's depth in the crop, and the five fingers' anchors in its attended space (xy
#: through Φ⁻¹, z as (z_j − z_k) / b, the residuals' units). Its own anchor is (0, 0, 0) there, so
#: the network learns where the other fingers' joints lie around it, and at what depth its own is
#: — which the patch, normalised around the hand's centre, shows only indirectly.
CONTEXT = ATTENTION_CONTEXT
CONTEXT_EMBED = 32  # the context's own layer (Linear + ReLU) before it joins the patch features


def _conv(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2), nn.ReLU(inplace=True))


class MultiRes(nn.Module):
    """Three branches on the crop at full, /2 and /4 resolution, joined at 8×8.

    Returns the joined features (N, F) and Λ, the full-resolution branch's 16×16 maps.
    """

    def __init__(self, c0: int = 16, c1: int = 32, c2: int = 48) -> None:
        super().__init__()
        self.full_a = nn.Sequential(_conv(1, c0, 5), nn.MaxPool2d(2), _conv(c0, c1), nn.MaxPool2d(2), _conv(c1, c2))
        self.full_b = nn.MaxPool2d(2)
        self.halfres = nn.Sequential(_conv(1, c0, 5), nn.MaxPool2d(2), _conv(c0, c1), nn.MaxPool2d(2))
        self.quarterres = nn.Sequential(_conv(1, c0), _conv(c0, c1), nn.MaxPool2d(2))
        self.pool = nn.AvgPool2d(2)
        self.lambda_channels = c2
        self.features = (c2 + 2 * c1) * 8 * 8

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x2 = self.pool(x)
        x4 = self.pool(x2)
        lam = self.full_a(x)
        f = torch.cat([self.full_b(lam), self.halfres(x2), self.quarterres(x4)], dim=1)
        return f.flatten(1), lam


class Regressor(nn.Module):
    """MultiRes → FC → FC: ``n_out`` values (and Λ)."""

    def __init__(self, n_out: int, hidden: int = HIDDEN, widths: tuple[int, int, int] = (16, 32, 48)) -> None:
        super().__init__()
        self.body = MultiRes(*widths)
        self.head = nn.Sequential(nn.Linear(self.body.features, hidden), nn.ReLU(inplace=True),
                                  nn.Dropout(0.1), nn.Linear(hidden, n_out))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f, lam = self.body(x)
        return self.head(f), lam


class HeadsNet(nn.Module):
    """A small CNN on crops with one linear head per joint (or finger): (N, heads, 3).

    The caller keeps head k for crop k (the crops of a frame are batched together). With
    ``context`` (> 0), a second input (N, context) — the kinematic context (``CONTEXT``) — passes
    through a layer of its own and joins the crop's features before the head.
    """

    def __init__(self, cin: int, size: int, heads: int, width: int = 64, hidden: int = HIDDEN,
                 context: int = 0) -> None:
        super().__init__()
        layers = [_conv(cin, width // 2), nn.MaxPool2d(2), _conv(width // 2, width)]
        s = size // 2
        if s >= 12:
            layers += [nn.MaxPool2d(2), _conv(width, width)]
            s //= 2
        self.body = nn.Sequential(*layers)
        self.context = (nn.Sequential(nn.Linear(context, CONTEXT_EMBED), nn.ReLU(inplace=True))
                        if context else None)
        extra = CONTEXT_EMBED if context else 0
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(width * s * s + extra, hidden), nn.ReLU(inplace=True),
                                  nn.Linear(hidden, heads * 3))
        self.heads = heads

    @property
    def uses_context(self) -> bool:
        return self.context is not None

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        f = self.body(x)
        if self.context is not None:
            if context is None:
                raise ValueError("this network takes the kinematic context as its second input")
            f = torch.cat([f.flatten(1), self.context(context)], dim=1)
        return self.head(f).view(-1, self.heads, 3)


def parameter_count(*modules: nn.Module) -> int:
    return sum(p.numel() for m in modules for p in m.parameters())


#: The stage networks by name, each built from the width of its head's hidden layer. Two may be
#: given another: ``holi`` (widened to Hier_SA's parameter budget) and the finger layers'
#: refinement stages (``hhpe-train --refine L=K:H``: the layer's network, narrower where the
#: budget asks); the rest always have ``HIDDEN``.
STAGES: dict[str, Callable[[int, int], nn.Module]] = {
    "hier_sa.init": lambda h, c: Regressor(18),
    "hier_sa.ref0": lambda h, c: HeadsNet(MultiRes().lambda_channels, LAMBDA_CROP, 6),
    "hier_sa.l1": lambda h, c: HeadsNet(len(PATCH_LEVELS), PATCH, 5, context=c),
    "hier_sa.l2": lambda h, c: HeadsNet(len(PATCH_LEVELS), PATCH, 5, context=c),
    "hier_sa.l3": lambda h, c: HeadsNet(len(PATCH_LEVELS), PATCH, 5, context=c),
    # K_l refinement stages of layers 1–3 (hhpe-train --refine), the layer's kind of network
    **{f"hier_sa.l{layer}.ref{k}": (lambda h, c: HeadsNet(len(PATCH_LEVELS), PATCH, 5, hidden=h, context=c))
       for layer in (1, 2, 3) for k in range(1, MAX_REFINE + 1)},
    "holi": lambda h, c: Regressor(63, hidden=h),
    "holi_sa.ref": lambda h, c: HeadsNet(MultiRes().lambda_channels, LAMBDA_CROP, 21),
    "holi_derot.rot": lambda h, c: Regressor(2),
    "holi_derot.pose": lambda h, c: Regressor(63),
}


def refinement_of(name: str) -> tuple[int, int] | None:
    """(L, k) of a finger layer's refinement stage ``hier_sa.l<L>.ref<k>``; None for any other stage."""
    if not (name.startswith("hier_sa.l") and ".ref" in name):
        return None
    return int(name[len("hier_sa.l")]), int(name.rsplit(".ref", 1)[1])


SIZED = frozenset(n for n in STAGES if n == "holi" or refinement_of(n))
#: the stages that may take the kinematic context: the finger layers' (initialisers and refinements)
CONTEXTUAL = frozenset(n for n in STAGES if n.startswith(("hier_sa.l1", "hier_sa.l2", "hier_sa.l3")))


def build(name: str, hidden: int | None = None, context: bool = False) -> nn.Module:
    """A fresh network of stage ``name`` (one definition for training and export); ``hidden``: the
    width of its head's hidden layer, for the stages in ``SIZED`` (None: ``HIDDEN``); ``context``:
    the kinematic context as a second input, for the stages in ``CONTEXTUAL``."""
    if hidden is not None and name not in SIZED:
        raise ValueError(f"stage {name!r} has a fixed hidden width ({HIDDEN}); only {sorted(SIZED)} take one")
    if context and name not in CONTEXTUAL:
        raise ValueError(f"stage {name!r} takes no kinematic context; only the finger layers' stages do")
    return STAGES[name](HIDDEN if hidden is None else hidden, CONTEXT if context else 0)


def uses_context(model: nn.Module) -> bool:
    """Whether ``model`` takes the kinematic context as its second input."""
    return bool(getattr(model, "uses_context", False))
