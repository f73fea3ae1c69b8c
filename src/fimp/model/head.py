"""The prediction head: Laplace location / scale per step and the endpoint-error confidence."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fimp.model.config import FIMPConfig
from fimp.model.layers import MLP

__all__ = ["PredictionHead"]


class PredictionHead(nn.Module):
    """Per step ``(mu, b) = MLP(F~^{m,t})`` with ``b = ELU(.) + 1 + min_scale``; per mode the
    predicted endpoint displacement error ``d^m = softplus(MLP(F~^{m,T}))`` (TPCN-style
    confidence; the mode probabilities are ``softmin(d)``)."""

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        c = cfg.hidden
        self.min_scale = cfg.min_scale
        self.delta = cfg.loc_parametrization == "delta"
        # hidden width C: MLP(c, 4) would squeeze through LayerNorm(4) (loc stuck near 1 m) and
        # MLP(c, 1) through LayerNorm(1), whose output is always 0 (confidence independent of input)
        self.laplace = MLP(c, 4, c)  # loc (2), scale (2)
        self.confidence = MLP(c, 1, c)

    def forward(self, ft: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Args: ft [R, T, C] step features. Returns loc, scale [R, T, 2] and d [R]."""
        out = self.laplace(ft)
        loc = out[..., :2]
        if self.delta:  # per-step displacements summed over the horizon
            loc = loc.cumsum(dim=1)
        scale = F.elu(out[..., 2:]) + 1.0 + self.min_scale
        d = F.softplus(self.confidence(ft[:, -1]))[:, 0]
        return loc, scale, d
