"""Reference predictors evaluated next to FIMP on the same scenes."""

from __future__ import annotations

import torch

from fimp.data.features import Batch

__all__ = ["constant_velocity", "sampled_constant_velocity", "SAMPLED_CV_ANGLE_STD_DEG"]

#: standard deviation of the heading perturbation of :func:`sampled_constant_velocity` (degrees)
SAMPLED_CV_ANGLE_STD_DEG = 25.0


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


def sampled_constant_velocity(batch: Batch, num_samples: int = 20, angle_std_deg: float = SAMPLED_CV_ANGLE_STD_DEG,
                              seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """K-sample constant velocity, the usual multi-sample baseline for best-of-K pedestrian metrics.

    Sample 0 is :func:`constant_velocity` itself; samples 1..K-1 rotate its velocity by an angle
    drawn from N(0, ``angle_std_deg``^2), one angle per (agent, sample), speed unchanged (the
    sampled-constant-velocity idea of Schoeller et al., RA-L 2020; the 25 degree spread is this
    project's a-priori choice, not tuned on any split). The draws depend only on ``seed`` and the
    batch shape, so a run is reproducible. Probabilities are uniform, and sample 0 comes first, so
    the "most probable" sample (first maximum) is the plain constant-velocity forecast.

    Returns:
        ``(pred [B, N, K, T, 2], prob [B, N, K])`` in the agent frame, like :func:`constant_velocity`.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    cv, _ = constant_velocity(batch)  # [B, N, 1, T, 2]
    b, n = cv.shape[:2]
    gen = torch.Generator().manual_seed(int(seed))
    ang = torch.randn(b, n, num_samples, generator=gen, dtype=torch.float64) * torch.pi * angle_std_deg / 180.0
    ang[:, :, 0] = 0.0
    ang = ang.to(device=cv.device, dtype=cv.dtype)
    c, s = torch.cos(ang)[..., None], torch.sin(ang)[..., None]  # [B, N, K, 1]
    x, y = cv[..., 0], cv[..., 1]  # [B, N, 1, T]
    pred = torch.stack([c * x - s * y, s * x + c * y], -1)
    prob = torch.full((b, n, num_samples), 1.0 / num_samples, device=cv.device, dtype=cv.dtype)
    return pred, prob
