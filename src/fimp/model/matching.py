"""Future matching: which agents j every agent i interacts with in the future (paper Table II).

* ``affinity`` (the paper): Eq. 12 projects every zone feature into the AV frame,
  ``F_alpha_i = MLP(F_i) + MLP([p_alpha_i, cos th_alpha_i, sin th_alpha_i])``; the affinity is
  ``A_ij = -|F_alpha_i - F_alpha_j|^2`` (appendix) and i keeps its top-k partners.
* ``nearest``: the k agents closest at the current step (the same for every mode and zone).
* ``radius``: every agent within ``match_radius`` at the current step.

Candidates are the other real agents of i's scene (:func:`candidate_mask`); the hard top-k
passes no gradient, so with ``affinity_bias`` the scaled affinity is added to the attention
logits of the selected pairs and the Eq. 12 MLPs are trained by the forecasting loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from fimp.data.features import Batch
from fimp.data.geometry import agent_neighbours, agent_pairs, relative_poses
from fimp.model.config import FIMPConfig
from fimp.model.history import to_dense
from fimp.model.layers import MLP, PartnerList

__all__ = ["Matches", "FutureMatching", "candidate_mask", "pairwise_affinity", "select_topk", "partner_list"]


def candidate_mask(agent_mask: torch.Tensor) -> torch.Tensor:
    """bool [B, N, N]: j may be a future partner of i (both real agents of the scene, j != i).

    The same rule as :func:`fimp.data.geometry.agent_neighbours` without a radius.
    """
    return agent_pairs(agent_mask)


def pairwise_affinity(fa: torch.Tensor) -> torch.Tensor:
    """A_ij = -|f_i - f_j|^2 = 2 f_i.f_j - |f_i|^2 - |f_j|^2 for fa [..., N, C] -> [..., N, N].

    One batched matrix product instead of a [..., N, N, C] difference tensor (paper appendix), then
    in place on its output: the same operations in the same order as ``2 G - sq_i - sq_j`` (bitwise
    the same values) without two more [..., N, N] tensors, which at 400 agents (M Z = 30 groups)
    is a quarter of this function's time (autograd allows it: the product's backward needs only fa).
    """
    sq = (fa * fa).sum(-1)
    return (fa @ fa.transpose(-1, -2)).mul_(2.0).sub_(sq[..., :, None]).sub_(sq[..., None, :])


def select_topk(score: torch.Tensor, allowed: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep, for every row i, the (at most) k allowed columns j with the highest score.

    Args:
        score: [..., N, N]; allowed: bool, broadcastable to score.
    Returns:
        mask (bool, shape of score) and index [..., N, min(k, N)] long with -1 where fewer
        than k candidates exist.
    """
    n = score.shape[-1]
    k = k if torch.jit.is_tracing() else min(k, n)  # a traced k is already <= n (FutureMatching)
    val, idx = score.masked_fill(~allowed, float("-inf")).topk(k, dim=-1)
    sel = torch.isfinite(val)
    mask = torch.zeros(score.shape, dtype=torch.bool, device=score.device).scatter(-1, idx, sel)
    return mask, idx.masked_fill(~sel, -1)


@dataclass(eq=False)
class Matches:
    """Future partners for every (mode, zone) group G = M * Z of the dense scenes.

    Attributes:
        mask: bool [B, G or 1, N, N], i attends to j.
        index: long [B, G or 1, N, k] partners j of i (-1 = none), or None (``radius``).
        affinity: [B, G, N, N] A_ij (``affinity`` matching only).
        bias_scale: scalar temperature of the affinity logit bias (``affinity_bias``), or None.
    """

    mask: torch.Tensor
    index: torch.Tensor | None = None
    affinity: torch.Tensor | None = None
    bias_scale: torch.Tensor | None = None

    @property
    def bias(self) -> torch.Tensor | None:
        """[B, G, N, N] additive attention-logit bias ``affinity * bias_scale``, or None.

        Built on demand: the listed path reads only its k partners' biases (:func:`partner_list`).
        """
        if self.bias_scale is None or self.affinity is None:
            return None
        return self.affinity * self.bias_scale


class FutureMatching(nn.Module):
    """Chooses the future partners of every agent for the configured strategy (module docstring)."""

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        self.strategy, self.top_k, self.radius = cfg.matching, cfg.top_k, cfg.match_radius
        c = cfg.hidden
        if cfg.matching == "affinity":
            self.feat = MLP(c, c)  # Eq. 12, MLP(F_i)
            self.pose = MLP(4, c)  # Eq. 12, MLP([p_alpha_i, cos, sin])
            if cfg.affinity_bias:
                # learned temperature of the affinity logit bias, starts at 1/sqrt(C)
                self.log_scale = nn.Parameter(torch.tensor(-0.5 * math.log(c)))

    def forward(self, fz: torch.Tensor, batch: Batch) -> Matches:
        """Args: fz zone features of the real agents [A, G, C] (``agent_mask`` order). Returns the
        :class:`Matches` of the dense [B, N] scenes."""
        am = batch.agent_mask
        if self.strategy == "radius":
            return Matches(agent_neighbours(batch.pos, am, self.radius)[:, None])
        allowed = candidate_mask(am)[:, None]
        if torch.jit.is_tracing():  # fimp.export: k follows the traced number of agents
            k = torch.clamp(torch.as_tensor(am.shape[1]) - 1, 1, self.top_k)
        else:
            k = min(self.top_k, max(am.shape[1] - 1, 1))  # i itself is never a candidate
        if self.strategy == "nearest":
            score = -torch.cdist(batch.pos.float(), batch.pos.float())[:, None]  # [B, 1, N, N]
            mask, idx = select_topk(score, allowed, k)
            return Matches(mask, index=idx)
        # Eq. 12, with the AV-frame pose of agent i taken relative to the reference agent alpha:
        # exactly batch.pos/heading in the scene frame, and invariant to any Batch-level SE(2)
        ref = batch.ref_index.clamp_min(0)
        p, th = relative_poses(batch.pos, batch.heading)
        rows = torch.arange(am.shape[0], device=am.device)
        p_a, th_a = p[rows, ref], th[rows, ref]  # [B, N, 2], [B, N]
        pose = torch.cat([p_a, torch.cos(th_a)[..., None], torch.sin(th_a)[..., None]], -1)
        # MLP(F_i) on the real agents' rows only; padded slots (never candidates, and never
        # choosing any) hold just the pose term
        fa = to_dense(self.feat(fz), am).transpose(1, 2) + self.pose(pose)[:, None]  # [B, G, N, C]
        aff = pairwise_affinity(fa)
        mask, idx = select_topk(aff, allowed, k)
        scale = self.log_scale.exp() if hasattr(self, "log_scale") else None
        return Matches(mask, idx, aff, scale)


def partner_list(matches: Matches, agent_mask: torch.Tensor, groups: int) -> PartnerList:
    """The top-k partners of ``matches`` as lists per row (real agent a, group g), row a * G + g.

    For the fast path of future agent-agent interaction (``PairAttentionBlock.forward_listed``):
    row tables hold the real agents in ``agent_mask`` order, pair tables the dense [B, N, N]
    pairs. Needs ``matches.index`` (affinity and nearest matching).
    """
    am = agent_mask
    b, n = am.shape
    idx = matches.index.expand(b, groups, n, -1)  # [B, G, N, k]
    k = idx.shape[-1]
    dev = am.device
    slots = idx.transpose(1, 2)[am]  # [A, G, k] partner slot j of every real agent (-1 = none)
    a = slots.shape[0]
    valid = slots >= 0
    j = slots.clamp_min(0)
    scene, slot = am.nonzero(as_tuple=True)  # [A] scene and slot of every real agent
    flat = torch.zeros(b, n, dtype=torch.long, device=dev)
    flat[am] = torch.arange(a, device=dev)
    src_rows = flat[scene[:, None, None], j] * groups + torch.arange(groups, device=dev)[None, :, None]
    rel_rows = (scene[:, None, None] * n + slot[:, None, None]) * n + j
    has = valid.any(-1)  # [A, G]
    keep = valid | ~has[..., None]
    bias = None
    if matches.bias_scale is not None and matches.affinity is not None:
        # the k listed affinities per row, then scaled: the dense [B, G, N, N] bias is never built
        picked = matches.affinity.expand(b, groups, n, n).gather(-1, idx.clamp_min(0))  # [B, G, N, k]
        bias = picked.transpose(1, 2)[am].reshape(a * groups, k) * matches.bias_scale  # [A * G, k]
    rel_rows = rel_rows.reshape(-1)
    pairs, pair_of = torch.unique(rel_rows, sorted=True, return_inverse=True)
    return PartnerList(
        src_rows=src_rows.reshape(-1),
        rel_rows=rel_rows,
        pairs=pairs,
        pair_of=pair_of,
        valid=valid.reshape(a * groups, k),
        keep=keep.reshape(a * groups, k),
        has=has.reshape(-1),
        bias=bias,
    )
