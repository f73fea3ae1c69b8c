"""The prediction head: Laplace location / scale per step and the endpoint-error confidence."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from fimp.model.config import FIMPConfig
from fimp.model.layers import MLP

__all__ = ["LANE_DISTANCE_KNOTS", "PredictionHead"]

#: metres: knots r of the confidence's lane-distance term sum_r w_r relu(dist - r)
#: (``confidence_lane_distance``); the first ones straddle the offroad metric's 2.5 m threshold
LANE_DISTANCE_KNOTS = (1.0, 2.0, 3.0, 5.0, 10.0)
#: metres: distances are read up to here (a mode this far from every lane is off the map anyway)
LANE_DISTANCE_CAP = 20.0
#: the term is ``LANE_DISTANCE_GAIN * sum_r w_r relu(dist - r)``: Adam moves every parameter by about
#: the learning rate per step, so without a gain a fine-tune at lr 2e-4 could change the term by
#: only ~0.1 m of predicted error per metre of distance in a thousand steps
LANE_DISTANCE_GAIN = 10.0


class PredictionHead(nn.Module):
    """Per step ``(mu, b) = MLP(F~^{m,t})`` with ``b = ELU(.) + 1 + min_scale``; per mode the
    predicted endpoint displacement error ``d^m = softplus(MLP(F~^{m,T}))`` (TPCN-style
    confidence; the mode probabilities are ``softmin(d)``).

    With ``confidence_lane_distance`` the pre-activation of ``d^m`` also gets
    ``LANE_DISTANCE_GAIN * sum_r w_r relu(dist^m - r)`` (knots :data:`LANE_DISTANCE_KNOTS`), ``dist^m`` the distance of
    mode m's endpoint to the nearest lane centerline, detached and capped at
    :data:`LANE_DISTANCE_CAP`; ``w`` (``lane_weight``) starts at zero, where the head is the paper's.
    """

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        c = cfg.hidden
        self.min_scale = cfg.min_scale
        self.delta = cfg.loc_parametrization == "delta"
        # hidden width C: MLP(c, 4) would squeeze through LayerNorm(4) (loc stuck near 1 m) and
        # MLP(c, 1) through LayerNorm(1), whose output is always 0 (confidence independent of input)
        self.laplace = MLP(c, 4, c)  # loc (2), scale (2)
        self.confidence = MLP(c, 1, c)
        if cfg.confidence_lane_distance:
            self.lane_weight = nn.Parameter(torch.zeros(len(LANE_DISTANCE_KNOTS)))
            self.register_buffer("lane_knots", torch.tensor(LANE_DISTANCE_KNOTS), persistent=False)

    def forward(
        self, ft: torch.Tensor, endpoint_distance: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Args: ft [R, T, C] step features; ``endpoint_distance`` maps the endpoints [R, 2] (agent
        frame) to their distance from the lanes [R] (``inf`` where the scene has none), used with
        ``confidence_lane_distance``. Returns loc, scale [R, T, 2] and d [R]."""
        out = self.laplace(ft)
        loc = out[..., :2]
        if self.delta:  # per-step displacements summed over the horizon
            loc = loc.cumsum(dim=1)
        scale = F.elu(out[..., 2:]) + 1.0 + self.min_scale
        pre = self.confidence(ft[:, -1])[:, 0]
        if hasattr(self, "lane_weight") and endpoint_distance is not None:
            with torch.no_grad():
                dist = endpoint_distance(loc[:, -1].detach())
                # no lane in the scene: nothing to say about the mode (the term is 0)
                dist = torch.where(torch.isfinite(dist), dist.clamp_max(LANE_DISTANCE_CAP), torch.zeros_like(dist))
                feat = torch.relu(dist[:, None] - self.lane_knots.to(dist.dtype))  # [R, knots]
            pre = pre + LANE_DISTANCE_GAIN * (feat.to(pre.dtype) @ self.lane_weight)
        d = F.softplus(pre)
        return loc, scale, d
