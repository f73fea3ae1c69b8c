"""FIMP training loss (paper Eq. 14 and the smooth-L1 confidence loss).

* Winner-takes-all: for every agent to predict (``predict_mask``) with at least one valid
  future step, the best mode is the one with the lowest average displacement error over its
  valid future steps.
* ``reg``: Laplace negative log-likelihood of the ground truth under the best mode, averaged
  over all valid (agent, step) pairs of the batch (both coordinates summed per step).
* ``cls``: smooth-L1 between the predicted endpoint error d^m and the actual endpoint error of
  mode m (detached), at the agent's last valid future step, averaged over (agent, mode).
* ``loss = reg_weight * reg + cls_weight * cls``.

Agents whose future is entirely missing carry no loss; a batch with no such agent at all
returns zeros that still depend on the outputs (so ``backward`` works).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fimp.data.features import Batch

__all__ = ["laplace_nll", "wta_best_mode", "endpoint_error", "fimp_loss"]


def laplace_nll(loc: torch.Tensor, scale: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """-log p(target | Laplace(loc, scale)), summed over the last (coordinate) dimension."""
    return (torch.log(2.0 * scale) + (target - loc).abs() / scale).sum(-1)


def wta_best_mode(loc: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Index of the mode with the lowest ADE over valid steps.

    Args:
        loc: [..., M, T, 2], target: [..., T, 2], mask: [..., T] valid steps.
    Returns:
        long [...]; 0 for rows without any valid step.
    """
    err = torch.linalg.vector_norm(loc - target[..., None, :, :], dim=-1)  # [..., M, T]
    w = mask[..., None, :].to(err.dtype)
    ade = (err * w).sum(-1) / w.sum(-1).clamp_min(1.0)
    return ade.argmin(-1)


def endpoint_error(loc: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Displacement error of every mode at the last valid future step: [..., M]."""
    t = mask.shape[-1]
    steps = torch.arange(t, device=mask.device)
    last = torch.where(mask, steps, -1).amax(-1).clamp_min(0)  # [...]
    idx = last[..., None, None, None].expand(*loc.shape[:-2], 1, 2)
    end_pred = loc.gather(-2, idx)[..., 0, :]  # [..., M, 2]
    end_gt = target.gather(-2, last[..., None, None].expand(*target.shape[:-2], 1, 2))[..., 0, :]
    return torch.linalg.vector_norm(end_pred - end_gt[..., None, :], dim=-1)


def fimp_loss(out, batch: Batch, reg_weight: float = 1.0, cls_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """Loss of a :class:`~fimp.model.FIMPOutput` against ``batch.fut``; see the module docstring.

    Returns a dict of scalar tensors: ``loss``, ``reg``, ``cls``.
    """
    mask = batch.fut_mask & batch.predict_mask[..., None]  # [B, N, T]
    agents = mask.any(-1)  # [B, N]
    loc = out.loc[agents]  # [A, M, T, 2]
    if loc.shape[0] == 0:
        zero = out.loc.sum() * 0.0 + out.scale.sum() * 0.0 + out.pred_error.sum() * 0.0
        return {"loss": zero, "reg": zero.detach(), "cls": zero.detach()}
    scale = out.scale[agents]
    gt = batch.fut[agents].to(loc.dtype)
    valid = mask[agents]  # [A, T]
    best = wta_best_mode(loc.detach(), gt, valid)  # [A]
    rows = torch.arange(loc.shape[0], device=loc.device)
    nll = laplace_nll(loc[rows, best], scale[rows, best], gt)  # [A, T]
    w = valid.to(nll.dtype)
    reg = (nll * w).sum() / w.sum()
    fde = endpoint_error(loc.detach(), gt, valid)  # [A, M]
    cls = F.smooth_l1_loss(out.pred_error[agents], fde)
    return {"loss": reg_weight * reg + cls_weight * cls, "reg": reg, "cls": cls}
