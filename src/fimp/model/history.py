"""The history encoder (paper Fig. 2, left): motion encoder, history agent-lane, history agent-agent."""

from __future__ import annotations

import torch
from torch import nn

from fimp.data.features import Batch
from fimp.data.geometry import agent_neighbours
from fimp.model.config import FIMPConfig
from fimp.model.lanes import LaneSet
from fimp.model.layers import MLP, CrossAttentionBlock, LayerNorm, PairAttentionBlock, PartnerList, SelfAttentionBlock

__all__ = ["MotionEncoder", "HistoryEncoder", "to_dense", "neighbour_list"]


def to_dense(flat: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Scatter rows of real agents [A, ...] into padded slots [B, N, ...] (zeros elsewhere)."""
    out = flat.new_zeros(*mask.shape, *flat.shape[1:])
    out[mask] = flat
    return out


def neighbour_list(neighbours: torch.Tensor, agent_mask: torch.Tensor) -> PartnerList:
    """The neighbours of every real agent as a list padded to the largest count, row = real agent.

    For history agent-agent interaction over lists (``PairAttentionBlock.forward_listed``):
    ``neighbours`` is the bool [B, N, N] mask of the dense path (i attends to j); rows are the
    real agents in ``agent_mask`` order, pairs index the flattened [B * N * N] pair table. Empty
    slots point at the agent itself (a finite pair, masked out), so no padded slot is read.
    """
    am = agent_mask
    b, n = am.shape
    dev = am.device
    nb = neighbours[am]  # [A, N] neighbour slots of every real agent
    a = nb.shape[0]
    k = max(int(nb.sum(-1).max()) if a else 0, 1)
    # the neighbours first, in slot order (stable), cut to the largest count
    j = torch.sort(nb.to(torch.uint8), dim=-1, descending=True, stable=True).indices[:, :k]  # [A, k]
    valid = nb.gather(1, j)
    scene, slot = am.nonzero(as_tuple=True)
    j = torch.where(valid, j, slot[:, None])
    flat = torch.zeros(b, n, dtype=torch.long, device=dev)
    flat[am] = torch.arange(a, device=dev)
    has = valid.any(-1)
    rel_rows = ((scene[:, None] * n + slot[:, None]) * n + j).reshape(-1)
    return PartnerList(
        src_rows=flat[scene[:, None], j].reshape(-1),
        rel_rows=rel_rows,
        pairs=rel_rows,
        pair_of=None,
        valid=valid,
        keep=valid | ~has[:, None],
        has=has,
        agent_mask=am,
    )


class MotionEncoder(nn.Module):
    """Eqs. 4-6: per-step MLP(Δp), learnable token at the END, positional embeddings in every
    layer, ``encoder_layers`` pre-norm layers; H is the token's output (after a LayerNorm)."""

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        c = cfg.hidden
        self.embed = MLP(2, c)
        self.token = nn.Parameter(torch.randn(c) * 0.02)
        self.pos = nn.Parameter(torch.randn(cfg.num_history + 1, c) * 0.02)
        self.type_embed = nn.Embedding(cfg.num_agent_types, c) if cfg.agent_type_embedding else None
        self.layers = nn.ModuleList(
            SelfAttentionBlock(c, cfg.heads, cfg.ffn_ratio, cfg.dropout) for _ in range(cfg.encoder_layers)
        )
        self.norm = LayerNorm(c)

    def forward(self, disp: torch.Tensor, mask: torch.Tensor, agent_type: torch.Tensor) -> torch.Tensor:
        """Args: disp [A, T_h, 2] motion vectors, mask [A, T_h], agent_type [A]. Returns H [A, C]."""
        a = disp.shape[0]
        pos = self.pos
        if a and self.layers and self.layers[0].fast and not torch.jit.is_tracing():
            # a step masked for every agent is never a key, so nothing it computes reaches the
            # token (nor, under autograd, any gradient): drop it (step 0, which has no
            # displacement, always is)
            steps = mask.any(0)
            if not bool(steps.all()):
                keep = steps.nonzero().flatten()
                disp, mask = disp[:, keep], mask[:, keep]
                pos = torch.cat([pos[:-1][keep], pos[-1:]])
        x = self.embed(disp)  # [A, T_h, C]
        tok = self.token.expand(a, 1, -1)
        if self.type_embed is not None:
            tok = tok + self.type_embed(agent_type)[:, None]
        x = torch.cat([x, tok], 1)
        key_mask = torch.cat([mask, mask.new_ones(a, 1)], 1)  # the token is always attendable
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            if i == last and layer.fast:  # only the token's row of the last layer is used
                return self.norm(layer.forward_last(x, key_mask, pos)[:, 0])
            x = layer(x, key_mask, pos)
        return self.norm(x[:, -1])


class HistoryEncoder(nn.Module):
    """H = motion encoder; H^L = history agent-lane (Eq. 8); H~ = history agent-agent (Eqs. 9-10).

    Per-agent work runs on the real agents only, flattened to rows [A, C]; agent-agent
    interaction runs on dense padded scenes [B, N, C] with the neighbour mask (agents within
    ``agent_radius``, j != i).
    """

    def __init__(self, cfg: FIMPConfig) -> None:
        super().__init__()
        c, blk = cfg.hidden, (cfg.heads, cfg.ffn_ratio, cfg.dropout)
        self.fast = False
        self.agent_radius = cfg.agent_radius
        self.motion = MotionEncoder(cfg)
        if cfg.history_agent_lane:
            lane_bias = (cfg.lane_distance_bias, cfg.lane_distance_scale)
            self.lane = nn.ModuleList(CrossAttentionBlock(c, *blk, *lane_bias) for _ in range(cfg.history_lane_layers))
        if cfg.history_agent_agent:
            self.agent = nn.ModuleList(PairAttentionBlock(c, *blk) for _ in range(cfg.history_agent_layers))

    def forward(self, batch: Batch, lanes: LaneSet | None, pair_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Args: lanes of the real agents, pair_pose [B, N, N, 4] ([p_ij, cos, sin] of j in frame i).

        Returns H (motion-encoder output, GRU_1's initial state) and H~, both [A, C].
        """
        am = batch.agent_mask
        h = self.motion(batch.hist_disp[am], batch.hist_mask[am], batch.agent_type[am])
        x = h
        if hasattr(self, "lane") and lanes is not None:
            xq = x[:, None]  # one query per agent
            for layer in self.lane:
                xq = layer(xq, lanes=lanes, region="history")
            x = xq[:, 0]
        if hasattr(self, "agent"):
            neighbours = agent_neighbours(batch.pos, am, self.agent_radius)  # [B, N, N]
            listed = neighbour_list(neighbours, am) if self.fast and self._listed(neighbours, am) else None
            if listed is not None:
                # the same interaction over each agent's neighbours within the radius only: the
                # dense block's cost grows with N^2, this one with the neighbour pairs
                for layer in self.agent:
                    x = layer(x, pair_pose, partners=listed)
            else:
                xd = to_dense(x, am)[:, None]
                for layer in self.agent:
                    xd = layer(xd, pair_pose, neighbours[:, None])
                x = xd[:, 0][am]
        return h, x

    def _listed(self, neighbours: torch.Tensor, agent_mask: torch.Tensor) -> bool:
        """History agent-agent over neighbour lists (True) or the dense [B, N, N] block (False).

        Same function. Lists where the padded lists (A rows x the largest neighbour count) hold at
        most half the dense pairs, with and without autograd (training over lists: the per-pair
        K/V gathered for the listed slots; on SUMO demo batches at C = 64 the history encoder's
        forward + backward measured ~270 -> ~228 ms). Export traces the dense block (its shapes
        stay dynamic).
        """
        if torch.jit.is_tracing():
            return False
        b, n = agent_mask.shape
        k = int(neighbours.sum(-1).max()) if neighbours.numel() else 0
        return 2 * int(agent_mask.sum()) * max(k, 1) <= b * n * n
