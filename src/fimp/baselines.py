"""Reference predictors evaluated next to FIMP on the same scenes."""

from __future__ import annotations

import torch

from fimp.data.features import Batch

__all__ = ["constant_velocity"]


def constant_velocity(batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Constant-velocity forecast (K = 1) from each agent's last valid history displacement.

    The displacement is the agent-frame motion vector of ``hist_disp`` at the latest step whose
    ``hist_mask`` is True (one step, t-1 -> t); an agent with none stands still.

    Returns:
        ``(pred [B, N, 1, T, 2], prob [B, N, 1])``, agent frame relative to the current
        position, like the model's ``loc``.
    """
    disp, mask = batch.hist_disp, batch.hist_mask  # [B, N, T_h, 2], [B, N, T_h]
    th = disp.shape[2]
    steps = torch.arange(th, device=disp.device)
    # index of the last valid displacement (0 when none; masked out below)
    last = torch.where(mask, steps, torch.full_like(steps, -1)).amax(dim=-1)
    has = last >= 0
    v = torch.gather(disp, 2, last.clamp(min=0)[..., None, None].expand(*last.shape, 1, 2)).squeeze(2)
    v = torch.where(has[..., None], v, torch.zeros_like(v))
    t = torch.arange(1, batch.num_future + 1, device=disp.device, dtype=disp.dtype)
    pred = v[:, :, None, None, :] * t[None, None, None, :, None]
    prob = torch.ones(pred.shape[:3], device=disp.device, dtype=disp.dtype)
    return pred, prob
