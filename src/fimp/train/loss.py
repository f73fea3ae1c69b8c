"""FIMP training loss (paper Eq. 14 and the smooth-L1 confidence loss), owned by training.

The network (:mod:`fimp.model`) only predicts; :func:`model_loss` reads the loss weights from
the model's :class:`~fimp.model.FIMPConfig`.

* Winner-takes-all: for every agent to predict (``predict_mask``) with at least one valid
  future step, the best mode is the one with the lowest average displacement error over its
  valid future steps.
* ``reg``: Laplace negative log-likelihood of the ground truth under the best mode, averaged
  over all valid (agent, step) pairs of the batch (both coordinates summed per step).
* ``cls``: smooth-L1 between the predicted endpoint error d^m and the actual endpoint error of
  mode m (detached), at the agent's last valid future step, averaged over (agent, mode).
* ``loss = reg_weight * reg + cls_weight * cls``.
* Optional (``joint_weight`` w > 0, not in the paper): joint worlds. The scene's best mode is the
  one with the lowest sum of its agents' ADEs; ``reg_joint`` is the Laplace NLL of every agent
  under its scene's best mode, and ``reg`` becomes ``(1 - w) * per-agent + w * reg_joint``. With
  per-agent WTA alone nothing ties mode m of one agent to mode m of another, although the
  future agent-agent interaction passes messages exactly within mode m; the scene term trains
  mode m as one joint world of the scene (the world that joint metrics such as the collision
  and overlap rates score).
* Optional (``offroad_weight`` w > 0, not in the paper; an off-road loss in the sense of Niedoba et
  al., 2019): ``off``, every mode's distance beyond ``offroad_margin`` from the lanes at the zones'
  last steps (:func:`offroad_loss`), added as ``w * off``. The regression trains only the winning
  mode; this term also reaches the modes that end between the branches of a junction.
* Optional (``aux_weight > 0``, not in the paper): ``aff``, the auxiliary affinity loss of
  :func:`affinity_aux_loss`, added as ``aux_weight * aff``.

Agents whose future is entirely missing carry no loss; a batch with no such agent at all
returns zeros that still depend on the outputs (so ``backward`` works).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from fimp.data.features import Batch
from fimp.data.geometry import centerline_distance
from fimp.model.config import FIMPConfig, check_offroad_modes, zone_end_steps
from fimp.model.fimp import FIMPOutput
from fimp.model.matching import candidate_mask

__all__ = ["laplace_nll", "mode_ade", "wta_best_mode", "scene_best_mode", "endpoint_error", "affinity_aux_loss", "offroad_loss", "fimp_loss", "model_loss"]


def laplace_nll(loc: torch.Tensor, scale: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """-log p(target | Laplace(loc, scale)), summed over the last (coordinate) dimension."""
    return (torch.log(2.0 * scale) + (target - loc).abs() / scale).sum(-1)


def mode_ade(loc: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Average displacement error of every mode over the valid steps: [..., M] (0 without any).

    Args:
        loc: [..., M, T, 2], target: [..., T, 2], mask: [..., T] valid steps.
    """
    err = torch.linalg.vector_norm(loc - target[..., None, :, :], dim=-1)  # [..., M, T]
    w = mask[..., None, :].to(err.dtype)
    return (err * w).sum(-1) / w.sum(-1).clamp_min(1.0)


def wta_best_mode(loc: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Index of the mode with the lowest ADE over valid steps.

    Args:
        loc: [..., M, T, 2], target: [..., T, 2], mask: [..., T] valid steps.
    Returns:
        long [...]; 0 for rows without any valid step.
    """
    return mode_ade(loc, target, mask).argmin(-1)


def scene_best_mode(ade: torch.Tensor, scene: torch.Tensor, num_scenes: int) -> torch.Tensor:
    """The joint-world winner of each agent's scene: the mode with the lowest summed ADE.

    Args:
        ade: [A, M] per-agent mode ADEs, scene: long [A] scene index of each agent.
    Returns:
        long [A]: the best mode of the agent's scene (first minimum on ties).
    """
    cost = ade.new_zeros(num_scenes, ade.shape[-1]).index_add_(0, scene, ade)  # [B, M]
    return cost.argmin(-1)[scene]


def endpoint_error(loc: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Displacement error of every mode at the last valid future step: [..., M]."""
    t = mask.shape[-1]
    steps = torch.arange(t, device=mask.device)
    last = torch.where(mask, steps, -1).amax(-1).clamp_min(0)  # [...]
    idx = last[..., None, None, None].expand(*loc.shape[:-2], 1, 2)
    end_pred = loc.gather(-2, idx)[..., 0, :]  # [..., M, 2]
    end_gt = target.gather(-2, last[..., None, None].expand(*target.shape[:-2], 1, 2))[..., 0, :]
    return torch.linalg.vector_norm(end_pred - end_gt[..., None, :], dim=-1)


def future_positions_scene(batch: Batch) -> torch.Tensor:
    """Ground-truth future positions in the scene frame, float32 [B, N, T, 2]."""
    return batch.agent_to_scene(batch.fut).float()


def affinity_aux_loss(
    affinity: torch.Tensor, batch: Batch, best: torch.Tensor, rows: torch.Tensor, temperature: float = 5.0
) -> torch.Tensor:
    """Auxiliary affinity loss: the affinity should rank partners by their true future distance.

    For every agent i of ``rows`` and every zone z, with t_z the zone's last step and J the other
    agents of the scene whose ground truth is valid at t_z (i's too): the target over J is
    ``q_j = softmax_j(-|p_i(t_z) - p_j(t_z)| / temperature)`` and the prediction
    ``p_j = softmax_j(A_ij / sqrt(C))`` from the affinity of i's winning mode ``best[i]``. The loss
    is KL(q || p), averaged over the (i, z) with a non-empty J, so 0 means the affinity orders
    partners exactly as the future does (softly). The hard top-k of the forward pass still
    passes no gradient; this loss reaches the AV-frame projection MLPs directly.

    Args:
        affinity: [B, M, Z, N, N] ``FIMPOutput.affinity``.
        best: long [B, N] winning mode per agent (ignored outside ``rows``).
        rows: bool [B, N] agents that carry the loss.
        temperature: metres.
    Returns:
        scalar tensor (0, still attached to ``affinity``, when no (i, z) qualifies).
    """
    b, m, z, n, _ = affinity.shape
    t = batch.fut.shape[2]
    if t % z != 0:
        raise ValueError(f"affinity has {z} zones, which do not divide the {t} future steps")
    ends = torch.tensor(zone_end_steps(t, z), device=affinity.device)  # last step of every zone
    pos = future_positions_scene(batch)[:, :, ends].transpose(1, 2)  # [B, Z, N, 2]
    valid = batch.fut_mask[:, :, ends].transpose(1, 2) & batch.agent_mask[:, None]  # [B, Z, N]
    cand = candidate_mask(batch.agent_mask)[:, None] & valid[:, :, None, :]  # [B, Z, N, N]
    r = rows[:, None] & valid & cand.any(-1)  # [B, Z, N]
    d = torch.cdist(pos, pos)
    neg = torch.finfo(d.dtype).min
    logq = torch.log_softmax((-d / temperature).masked_fill(~cand, neg), -1)
    sel = best.clamp(0, m - 1)[:, None, None, :, None].expand(b, 1, z, n, n)
    logit = torch.gather(affinity, 1, sel).squeeze(1)  # [B, Z, N, N], i's winning mode
    logp = torch.log_softmax(logit.masked_fill(~cand, neg), -1)
    kl = torch.where(cand, logq.exp() * (logq - logp), torch.zeros_like(logp)).sum(-1)  # [B, Z, N]
    return (affinity.sum() * 0.0 + kl[r].sum()) / r.sum().clamp_min(1)


def collision_loss(out: FIMPOutput, batch: Batch, radius: float) -> torch.Tensor:
    """Penalty on predicted agents that come closer than ``radius`` within the same mode (world).

    For every scene, mode m, future step t and ordered pair (i, j) of distinct predicted agents
    (``predict_mask``), with d the scene-frame distance of their mode-m locations at t, the
    penalty is ``max(0, 1 - d / radius)`` (1 when the two overlap exactly, 0 from ``radius``
    on). Pairs whose ground truth itself is closer than ``radius`` at t (both valid) are exempt,
    so that the term never argues against the data. Returns the penalty summed over pairs and
    averaged over the (agent, mode, step) rows of predicted agents: about the share of predicted
    steps that overlap with someone, weighted by the depth of the overlap.
    """
    pm = batch.predict_mask & batch.agent_mask  # [B, N]
    b, n, m, t, _ = out.loc.shape
    if n < 2 or not pm.any():
        return out.loc.sum() * 0.0
    pos = batch.agent_to_scene(out.loc).to(out.loc.dtype)  # [B, N, M, T, 2] scene frame (differentiable)
    pos = pos.permute(0, 2, 3, 1, 4).reshape(b, m * t, n, 2)
    diff = pos[:, :, :, None] - pos[:, :, None]  # [B, M*T, N, N, 2]
    d = torch.sqrt((diff * diff).sum(-1) + 1e-12)  # never sqrt(0): padded slots coincide
    gt = future_positions_scene(batch)  # [B, N, T, 2]
    gd = torch.cdist(gt.transpose(1, 2), gt.transpose(1, 2))  # [B, T, N, N]
    gv = batch.fut_mask.transpose(1, 2)  # [B, T, N]
    close = (gd < radius) & gv[..., :, None] & gv[..., None, :]
    pair = pm[:, :, None] & pm[:, None, :] & ~torch.eye(n, dtype=torch.bool, device=pm.device)
    ok = pair[:, None, None] & ~close[:, None]  # [B, 1, T, N, N] -> broadcast over M
    ok = ok.expand(b, m, t, n, n).reshape(b, m * t, n, n)
    pen = torch.relu(1.0 - d / radius) * ok
    rows = pm.sum() * m * t
    return pen.sum() / rows.clamp_min(1)



def offroad_loss(out: FIMPOutput, batch: Batch, margin: float = 1.5, steps: list[int] | None = None,
                 modes: str = "all") -> torch.Tensor:
    """Penalty on predicted locations that leave the lanes (not in the paper).

    For every predicted agent (``predict_mask``), every mode m and every step t of ``steps`` (default:
    the last step), with d the scene-frame distance of mode m's location at t to the nearest lane
    centerline segment of the scene (:func:`fimp.data.geometry.centerline_distance`), the penalty is ``max(0, d - margin)``
    metres. Rows are exempt where the ground truth at t is missing or is itself farther than
    ``margin`` from every segment (an agent off the mapped lanes: a pedestrian beside the road, a car
    leaving a parking lot), so the term never argues against the data; scenes without lanes carry
    none. Returns the penalty averaged over the (agent, mode, step) rows that carry it (0, still
    attached to ``out.loc``, when none does). ``modes="probability"`` weights mode m's penalty by
    its probability ``out.prob`` (detached: the term moves trajectories, not the ranking) and
    averages the weighted sum over the (agent, step) rows, i.e. the expected excess under the
    predicted mode distribution. ``modes="ranking"`` is the same expected excess with the probabilities
    attached, so its gradient also moves probability from the modes that leave the lanes to those that
    stay on them: the network learns the ranking that the inference-time map prior imposes by rule.
    ``modes="ranking_only"`` is that value with the locations detached: its gradient reaches only the
    probabilities (and through them the confidence head and the trunk), never the trajectories, so
    the modes keep covering what the regression makes them cover while the ranking learns the map.
    """
    check_offroad_modes(modes, "offroad modes")
    b, n, m, t, _ = out.loc.shape
    sel = torch.tensor([t - 1] if steps is None else list(steps), dtype=torch.long, device=out.loc.device)
    if sel.numel() == 0 or int(sel.min()) < 0 or int(sel.max()) >= t:
        raise ValueError(f"offroad steps {sel.tolist()} must be a non-empty list within the {t} future steps")
    zero = out.loc.sum() * 0.0
    rows = (batch.fut_mask[:, :, sel] & (batch.predict_mask & batch.agent_mask)[..., None]
            & batch.lane_mask.any(1)[:, None, None])  # [B, N, S]
    if not bool(rows.any()):
        return zero
    lanes = (batch.lane_start.to(out.loc.dtype), batch.lane_end.to(out.loc.dtype), batch.lane_mask)
    where = rows.nonzero()  # [R, 3]: scene, agent, step index
    gt = batch.agent_to_scene(batch.fut[:, :, sel]).to(out.loc.dtype)[rows]  # [R, 2]
    ok = centerline_distance(gt, where[:, 0], *lanes) <= margin
    if not bool(ok.any()):
        return zero
    where = where[ok]
    pred = batch.agent_to_scene(out.loc[:, :, :, sel]).to(out.loc.dtype)  # [B, N, M, S, 2], differentiable
    pts = pred[where[:, 0], where[:, 1], :, where[:, 2]]  # [R', M, 2]
    excess = torch.relu(centerline_distance(pts.reshape(-1, 2), where[:, 0].repeat_interleave(m), *lanes) - margin)
    if modes == "ranking_only":
        excess = excess.detach()
    if modes == "all":
        return zero + excess.mean()
    prob = out.prob.detach() if modes == "probability" else out.prob
    w = prob[where[:, 0], where[:, 1]].to(excess.dtype)  # [R', M]
    return zero + (w * excess.reshape(-1, m)).sum(-1).mean()


def fimp_loss(
    out: FIMPOutput,
    batch: Batch,
    reg_weight: float = 1.0,
    cls_weight: float = 1.0,
    aux_weight: float = 0.0,
    aux_temperature: float = 5.0,
    affinity_scale: float = 1.0,
    joint_weight: float = 0.0,
    collision_weight: float = 0.0,
    collision_radius: float = 0.5,
    offroad_weight: float = 0.0,
    offroad_margin: float = 1.5,
    offroad_steps: list[int] | None = None,
    offroad_modes: str = "all",
) -> dict[str, torch.Tensor]:
    """Loss of a :class:`~fimp.model.FIMPOutput` against ``batch.fut``; see the module docstring.

    ``affinity_scale`` multiplies ``out.affinity`` into the logits of the auxiliary loss (:func:`model_loss`
    passes 1 / sqrt(C)).

    Returns a dict of scalar tensors: ``loss``, ``reg``, ``cls`` (and ``aff`` when
    ``aux_weight > 0``, ``col`` / ``off`` with the collision / off-road terms, ``reg_agent`` and ``reg_joint`` when ``joint_weight > 0``).
    """
    if not 0.0 <= joint_weight <= 1.0:
        raise ValueError(f"joint_weight must lie in [0, 1], got {joint_weight}")
    mask = batch.fut_mask & batch.predict_mask[..., None]  # [B, N, T]
    agents = mask.any(-1)  # [B, N]
    loc = out.loc[agents]  # [A, M, T, 2]
    if loc.shape[0] == 0:
        # no agent with ground truth: a zero loss still attached to the graph, with the same keys
        zero = out.loc.sum() * 0.0 + out.scale.sum() * 0.0 + out.pred_error.sum() * 0.0
        result = {"loss": zero, "reg": zero.detach(), "cls": zero.detach()}
        if joint_weight > 0:
            result.update(reg_agent=zero.detach(), reg_joint=zero.detach())
        if offroad_weight > 0:
            result["off"] = zero.detach()
        if aux_weight > 0:
            if out.affinity is None:
                raise ValueError("aux_weight > 0 needs the model's affinity (matching='affinity')")
            result["loss"] = zero + out.affinity.sum() * 0.0
            result["aff"] = zero.detach()
        return result
    scale = out.scale[agents]
    gt = batch.fut[agents].to(loc.dtype)
    valid = mask[agents]  # [A, T]
    ade = mode_ade(loc.detach(), gt, valid)  # [A, M]
    best = ade.argmin(-1)  # [A]
    rows = torch.arange(loc.shape[0], device=loc.device)
    nll = laplace_nll(loc[rows, best], scale[rows, best], gt)  # [A, T]
    w = valid.to(nll.dtype)
    reg = (nll * w).sum() / w.sum()
    extra = {}
    if joint_weight > 0:
        scene = agents.nonzero()[:, 0]  # [A], row-major like loc = out.loc[agents]
        jbest = scene_best_mode(ade, scene, agents.shape[0])
        reg_joint = (laplace_nll(loc[rows, jbest], scale[rows, jbest], gt) * w).sum() / w.sum()
        extra = {"reg_agent": reg.detach(), "reg_joint": reg_joint.detach()}
        reg = (1.0 - joint_weight) * reg + joint_weight * reg_joint
    fde = endpoint_error(loc.detach(), gt, valid)  # [A, M]
    cls = F.smooth_l1_loss(out.pred_error[agents], fde)
    result = {"loss": reg_weight * reg + cls_weight * cls, "reg": reg, "cls": cls, **extra}
    if collision_weight > 0:
        col = collision_loss(out, batch, collision_radius)
        result["loss"] = result["loss"] + collision_weight * col
        result["col"] = col.detach()
    if offroad_weight > 0:
        off = offroad_loss(out, batch, offroad_margin, offroad_steps, offroad_modes)
        result["loss"] = result["loss"] + offroad_weight * off
        result["off"] = off.detach()
    if aux_weight > 0:
        if out.affinity is None:
            raise ValueError("aux_weight > 0 needs the model's affinity (matching='affinity')")
        best_dense = torch.zeros(agents.shape, dtype=torch.long, device=loc.device)
        best_dense[agents] = best
        aff = affinity_aux_loss(out.affinity * affinity_scale, batch, best_dense, agents, aux_temperature)
        result["loss"] = result["loss"] + aux_weight * aff
        result["aff"] = aff.detach()
    return result


def model_loss(out: FIMPOutput, batch: Batch, cfg: FIMPConfig) -> dict[str, torch.Tensor]:
    """:func:`fimp_loss` with the weights of a model's config (``reg_weight``, ``cls_weight``,
    ``joint_weight``, ``collision_*``, ``offroad_*`` (at the zones' last steps), ``affinity_aux_weight`` / ``_temperature``; affinity logits scaled by 1 / sqrt(C))."""
    return fimp_loss(
        out,
        batch,
        reg_weight=cfg.reg_weight,
        cls_weight=cfg.cls_weight,
        aux_weight=cfg.affinity_aux_weight,
        aux_temperature=cfg.affinity_aux_temperature,
        affinity_scale=1.0 / math.sqrt(cfg.hidden),
        joint_weight=cfg.joint_weight,
        collision_weight=cfg.collision_weight,
        collision_radius=cfg.collision_radius,
        offroad_weight=cfg.offroad_weight,
        offroad_margin=cfg.offroad_margin,
        offroad_steps=cfg.zone_end_steps(),
        offroad_modes=cfg.offroad_modes,
    )
