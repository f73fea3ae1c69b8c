"""Batched relative geometry between agents and lanes (torch), used by the model.

All functions take the padded :class:`~fimp.data.features.Batch` tensors and are invariant
to any rotation/translation of the scene frame: they only use relative quantities.
"""

from __future__ import annotations

import math

import torch

__all__ = ["relative_poses", "wrap_angle", "agent_pairs", "agent_neighbours", "lanes_in_agent_frames", "lane_distance", "centerline_distance",
           "lane_neighbours", "lanes_within"]


def relative_poses(pos: torch.Tensor, heading: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose of every agent j in the frame of every agent i.

    Args:
        pos: [B, N, 2] positions, heading: [B, N] yaws (any common frame).
    Returns:
        p_ij [B, N, N, 2] (position of j in frame i) and theta_ij [B, N, N]
        (heading of j minus heading of i, wrapped to [-pi, pi)).
    """
    d = pos[:, None, :, :] - pos[:, :, None, :]  # [B, i, j, 2] = p_j - p_i
    c = torch.cos(heading)[:, :, None]
    s = torch.sin(heading)[:, :, None]
    p = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    return p, wrap_angle(heading[:, None, :] - heading[:, :, None])


def wrap_angle(a):
    """Angles wrapped to [-pi, pi); numpy arrays and torch tensors alike (both ``%`` take the divisor's sign)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def agent_pairs(agent_mask: torch.Tensor) -> torch.Tensor:
    """bool [B, N, N]: (i, j) is a pair of distinct real agents of the same scene (j != i)."""
    n = agent_mask.shape[1]
    ar = torch.arange(n, device=agent_mask.device)
    eye = ar[:, None] == ar[None, :]  # not torch.eye(bool): ONNX Runtime has no boolean EyeLike
    return agent_mask[:, :, None] & agent_mask[:, None, :] & ~eye


def agent_neighbours(pos: torch.Tensor, agent_mask: torch.Tensor, radius: float | None) -> torch.Tensor:
    """bool [B, N, N]: j is a neighbour of i (:func:`agent_pairs` and distance <= radius).

    ``radius=None`` drops the distance condition (every other real agent of the scene).
    """
    pairs = agent_pairs(agent_mask)
    if radius is None:
        return pairs
    return pairs & (torch.cdist(pos.float(), pos.float()) <= radius)


def lanes_in_agent_frames(
    pos: torch.Tensor, heading: torch.Tensor, lane_start: torch.Tensor, lane_end: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lane segment start points and direction vectors in every agent frame.

    Returns:
        start [B, N, L, 2] (start of lane l in frame i) and vec [B, N, L, 2] (end - start,
        rotated into frame i).
    """
    c = torch.cos(heading)[:, :, None]
    s = torch.sin(heading)[:, :, None]
    d = lane_start[:, None, :, :] - pos[:, :, None, :]
    v = (lane_end - lane_start)[:, None, :, :]
    start = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    vec = torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)
    return start, vec


def lane_neighbours(
    start_i: torch.Tensor,
    vec_i: torch.Tensor,
    agent_mask: torch.Tensor,
    lane_mask: torch.Tensor,
    radius: float,
    forward_shift: float = 0.0,
) -> torch.Tensor:
    """bool [B, N, L]: lane l is within ``radius`` of agent i.

    The distance is from the point ``(forward_shift, 0)`` of frame i (a disc shifted along
    the agent's heading, for the future region) to the nearest point of the segment.
    """
    dist = lane_distance(start_i, vec_i, forward_shift)
    return agent_mask[:, :, None] & lane_mask[:, None, :] & (dist <= radius)


def lane_distance(start_i: torch.Tensor, vec_i: torch.Tensor, forward_shift: float = 0.0) -> torch.Tensor:
    """Distance [...] from the point ``(forward_shift, 0)`` of frame i to the nearest point of each
    segment (``start_i``, ``vec_i`` [..., 2] in that frame): the distance :func:`lane_neighbours`
    compares with the region radius."""
    q = start_i.new_tensor([forward_shift, 0.0])
    rel = q - start_i
    ln2 = (vec_i * vec_i).sum(-1).clamp_min(1e-9)
    u = ((rel * vec_i).sum(-1) / ln2).clamp(0.0, 1.0)
    closest = start_i + u[..., None] * vec_i
    return torch.linalg.vector_norm(closest - q, dim=-1)


def lanes_within(points: torch.Tensor, lane_start: torch.Tensor, lane_end: torch.Tensor, radius: float) -> torch.Tensor:
    """bool [B, N, L]: segment l of scene b lies within ``radius`` of point n (``points`` [B, N, 2]).

    The rule of :func:`lane_neighbours` (distance to the segment's nearest point) computed in the
    scene frame itself, with ``points`` the agents' positions, or the centres of their shifted
    regions ``pos + shift * (cos, sin)(heading)``: distances do not depend on the frame, so no
    [B, N, L, 2] rotated copy of the lanes is built (the model rotates only the lanes it keeps).
    Squared distances are compared, without a square root.
    """
    sx, sy = lane_start[..., 0][:, None, :], lane_start[..., 1][:, None, :]  # [B, 1, L]
    vx = (lane_end[..., 0] - lane_start[..., 0])[:, None, :]
    vy = (lane_end[..., 1] - lane_start[..., 1])[:, None, :]
    inv_len2 = 1.0 / (vx * vx + vy * vy).clamp_min(1e-9)
    rx = points[..., 0][:, :, None] - sx  # [B, N, L], point - segment start
    ry = points[..., 1][:, :, None] - sy
    u = ((rx * vx + ry * vy) * inv_len2).clamp_(0.0, 1.0)
    dx = rx.sub_(u * vx)  # point - nearest point of the segment (in place: rx, ry are not needed after)
    dy = ry.sub_(u * vy)
    return dx.mul_(dx).add_(dy.mul_(dy)) <= radius * radius


def _segment_dist2(q: torch.Tensor, s0: torch.Tensor, sv: torch.Tensor, l2: torch.Tensor) -> torch.Tensor:
    """Squared distance of points ``q`` to segments from ``s0`` along ``sv`` (squared length ``l2`` > 0), broadcast."""
    u = (((q - s0) * sv).sum(-1) / l2).clamp(0.0, 1.0)
    return (q - s0 - u[..., None] * sv).square().sum(-1)


def centerline_distance(points: torch.Tensor, scene: torch.Tensor, start: torch.Tensor, end: torch.Tensor,
                        mask: torch.Tensor, candidates: int = 8) -> torch.Tensor:
    """Distance of every point to the nearest real lane segment of its scene, differentiable in ``points``.

    The nearest segment is searched without autograd and exactly: per scene, the ``candidates``
    segments with the nearest midpoints, then (only for the points where that could have missed
    one, i.e. where the last candidate's midpoint is closer than the best candidate's distance
    plus half the scene's longest segment) every segment. The returned distance to the segment
    found is exact and carries the gradient (the unit vector from the segment's closest point).

    Args:
        points: [P, 2]; scene: long [P] scene of every point; start / end: [B, L, 2] segment end
            points and mask: bool [B, L] real segments (one common frame per scene).
    Returns:
        [P]; ``inf`` for points of scenes without any real segment.
    """
    p = points.shape[0]
    if start.shape[1] == 0:  # no lane slot at all (collate pads to one, a hand-made batch may not)
        return points.new_full((p,), math.inf) + points.sum() * 0.0
    seg_all = end - start  # [B, L, 2]
    len2_all = (seg_all * seg_all).sum(-1).clamp_min(1e-12)  # a zero-length segment is its start point
    idx = torch.zeros(p, dtype=torch.long, device=points.device)  # flat index b * L + l of the nearest
    has = torch.zeros(p, dtype=torch.bool, device=points.device)
    n_lanes = start.shape[1]

    with torch.no_grad():
        pts = points.detach()
        for b in torch.unique(scene).tolist():
            real = mask[b].nonzero()[:, 0]
            if real.numel() == 0:
                continue
            rows = (scene == b).nonzero()[:, 0]
            q = pts[rows]  # [r, 2]
            s0, sv, l2 = start[b, real], seg_all[b, real], len2_all[b, real]
            k = min(candidates, real.numel())
            mid_d, cand = torch.cdist(q, s0 + 0.5 * sv).topk(k, dim=-1, largest=False)  # [r, k]
            d2 = _segment_dist2(q[:, None], s0[cand], sv[cand], l2[cand])  # [r, k]
            best_d2, j = d2.min(-1)
            near = cand.gather(1, j[:, None])[:, 0]
            if k < real.numel():  # a segment beyond the candidates is nearer only if its midpoint is within d + len / 2
                unsure = mid_d[:, -1] <= best_d2.sqrt() + 0.5 * l2.sqrt().max()
                for part in unsure.nonzero()[:, 0].split(256):
                    full = _segment_dist2(q[part, None], s0[None], sv[None], l2[None])  # [r', L_b]
                    near[part] = full.argmin(-1)
            idx[rows] = b * n_lanes + real[near]
            has[rows] = True
    s0 = start.reshape(-1, 2)[idx]
    sv = seg_all.reshape(-1, 2)[idx]
    u = (((points - s0) * sv).sum(-1) / len2_all.reshape(-1)[idx]).clamp(0.0, 1.0)
    d = torch.sqrt((points - s0 - u[..., None] * sv).square().sum(-1) + 1e-12)  # never sqrt(0)
    return d.masked_fill(~has, math.inf)


def dense_centerline_distance(points: torch.Tensor, start: torch.Tensor, end: torch.Tensor,
                              mask: torch.Tensor) -> torch.Tensor:
    """:func:`centerline_distance` for points laid out per scene, against every segment at once.

    Tensor ops only (no data-dependent loop), so it traces for export; it touches [B, P, L] pairs,
    which :func:`centerline_distance`'s candidate search avoids everywhere else. Not differentiable
    at distance 0 (no ``sqrt`` guard: its callers need values, not gradients); also the computation
    behind the ``offroad_rate`` metric (:func:`fimp.metrics.distance_to_segments`).

    Args:
        points: [B, P, 2]; start / end: [B, L, 2] segment end points and mask: bool [B, L] real
            segments (one common frame per scene).
    Returns:
        [B, P]; ``inf`` in scenes without any real segment.
    """
    seg = (end - start)[:, None]  # [B, 1, L, 2]
    len2 = (seg * seg).sum(-1).clamp_min(1e-12)  # a zero-length segment is its start point
    d2 = _segment_dist2(points[:, :, None], start[:, None], seg, len2)  # [B, P, L]
    d2 = d2.masked_fill(~mask[:, None], math.inf)
    if d2.shape[-1] == 0:
        return d2.new_full(d2.shape[:2], math.inf)
    return torch.sqrt(d2.min(-1).values)
