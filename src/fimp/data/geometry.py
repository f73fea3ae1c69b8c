"""Batched relative geometry between agents and lanes (torch), used by the model.

All functions take the padded :class:`~fimp.data.features.Batch` tensors and are invariant
to any rotation/translation of the scene frame: they only use relative quantities.
"""

from __future__ import annotations

import math

import torch

__all__ = ["relative_poses", "wrap_angle", "agent_pairs", "agent_neighbours", "lanes_in_agent_frames", "lane_distance",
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
