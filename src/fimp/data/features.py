"""Scene -> model inputs: agent-centric frames, motion vectors, collation, and the way back.

The transform follows docs/model.md section 1 (fimp-model.md):

* **Scene frame.** Origin at the reference agent alpha's current position, x-axis along its
  current heading; alpha is the AV track when it is observed at the current step, else the
  focal agent. Positions in this frame are small, so float32 is exact enough (AV1 city
  coordinates reach thousands of metres). Poses in this frame *are* the AV-frame poses
  p_alpha_i, theta_alpha_i of the paper.
* **Agent frame i.** Origin at agent i's current position, x-axis along its current heading.
  The heading is the dataset's own where it has one (AV2, SUMO); else the direction of the
  most recent history displacement longer than ``min_heading_displacement`` (0.5 m), so GPS
  jitter of a parked car does not set it; an agent that never moved that far faces along the
  nearest lane segment within ``lane_heading_radius`` (3 m), else keeps heading 0 in the scene
  frame.
* **Agents kept.** Every track with at least one valid history step. Future-only tracks are
  dropped (as HiVT and QCNet do). An agent that is not observed at the current step, or has
  fewer than 2 valid history steps, stays as *context*: its pose is its last observed one and
  ``predict_mask`` is False, so it carries no loss and is never scored.
* **Masks.** ``hist_mask[i, t]`` is True only when steps t-1 and t are both observed; padded
  values are 0 and every consumer must honour the mask.

Collation pads agents to the largest N and lanes to the largest L of the batch (dense padded
tensors plus masks). Dense padding lets every attention block be a single fused
``scaled_dot_product_attention`` call, which is why it was chosen over index-based graphs.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from fimp.data.geometry import wrap_angle
from fimp.data.scene import MIN_HISTORY_STEPS, LaneType, Scene, TurnDirection

__all__ = [
    "FeatureConfig",
    "SceneFeatures",
    "Batch",
    "scene_to_features",
    "collate",
    "LANE_ATTR_CARDINALITY",
]

#: number of categories of each column of ``lane_attr``:
#: is_intersection (2), has_traffic_control (2), turn_direction (3), lane_type (5)
LANE_ATTR_CARDINALITY = (2, 2, len(TurnDirection), len(LaneType))


@dataclass(frozen=True)
class FeatureConfig:
    min_heading_displacement: float = 0.5
    lane_heading_radius: float = 3.0


@dataclass(eq=False)
class SceneFeatures:
    """Model-ready arrays of one scene (numpy; see :func:`collate` for the batch form).

    Shapes: N agents kept, L lane segments, T_h history and T future steps.
    """

    scene_id: str
    source: str
    city: str
    track_id: np.ndarray  # str [N]
    agent_type: np.ndarray  # int64 [N], ObjectType
    hist_disp: np.ndarray  # float32 [N, T_h, 2], displacement t-1 -> t in agent frame
    hist_mask: np.ndarray  # bool [N, T_h]
    hist_pos: np.ndarray  # float32 [N, T_h, 2], history positions in the scene frame (for plots)
    hist_pos_mask: np.ndarray  # bool [N, T_h]
    pos: np.ndarray  # float32 [N, 2], current (or last observed) position, scene frame
    heading: np.ndarray  # float32 [N], current heading, scene frame
    fut: np.ndarray  # float32 [N, T, 2], future positions relative to pos, agent frame
    fut_mask: np.ndarray  # bool [N, T]
    predict_mask: np.ndarray  # bool [N]
    scored_mask: np.ndarray  # bool [N]
    focal_index: int
    ref_index: int  # the reference agent alpha (AV if usable, else focal)
    av_index: int  # -1 when the scene has no usable AV
    lane_start: np.ndarray  # float32 [L, 2], scene frame
    lane_end: np.ndarray  # float32 [L, 2], scene frame
    lane_attr: np.ndarray  # int64 [L, 4], see LANE_ATTR_CARDINALITY
    origin: np.ndarray  # float64 [2], world position of the scene frame origin
    rotation: float  # world yaw of the scene frame x-axis


def _to_frame(xy: np.ndarray, origin: np.ndarray, theta: np.ndarray | float) -> np.ndarray:
    """Express points ``xy`` [..., 2] in a frame at ``origin`` rotated by ``theta``."""
    c, s = np.cos(theta), np.sin(theta)
    d = xy - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def _estimate_headings(
    pos: np.ndarray,
    valid: np.ndarray,
    pose_step: np.ndarray,
    lanes_start: np.ndarray,
    lanes_end: np.ndarray,
    cfg: FeatureConfig,
) -> np.ndarray:
    """Heading from motion for agents without a dataset heading (world frame, radians).

    Returns NaN where no displacement longer than the threshold exists and no lane is near.
    """
    n = pos.shape[0]
    out = np.full(n, np.nan)
    if n == 0:
        return out
    rows = np.arange(n)
    p_end = pos[rows, pose_step]  # [n, 2]
    steps = np.arange(pos.shape[1])
    # candidates: observed points at or before the pose step that lie far enough away;
    # the most recent one wins (same rule as walking back from the pose step)
    far = np.linalg.norm(p_end[:, None] - pos, axis=-1) > cfg.min_heading_displacement
    cand = valid & far & (steps[None, :] <= pose_step[:, None])
    has = cand.any(axis=1)
    last = pos.shape[1] - 1 - np.argmax(cand[:, ::-1], axis=1)
    d = p_end - pos[rows, last]
    out[has] = np.arctan2(d[has, 1], d[has, 0])
    rest = np.flatnonzero(~has)
    if len(rest) and len(lanes_start):
        # never moved far enough: face along the nearest lane segment, if one is close
        seg = lanes_end - lanes_start  # [L, 2]
        ln2 = np.maximum((seg**2).sum(-1), 1e-9)
        q = p_end[rest][:, None, :]  # [r, 1, 2]
        u = np.clip(((q - lanes_start) * seg).sum(-1) / ln2, 0.0, 1.0)  # [r, L]
        dist = np.linalg.norm(lanes_start + u[..., None] * seg - q, axis=-1)
        k = np.argmin(dist, axis=1)
        close = dist[np.arange(len(rest)), k] <= cfg.lane_heading_radius
        out[rest[close]] = np.arctan2(seg[k[close], 1], seg[k[close], 0])
    return out


def scene_to_features(scene: Scene, cfg: FeatureConfig = FeatureConfig()) -> SceneFeatures:
    """Transform one (validated) scene into model inputs; see the module docstring."""
    a, th, cur = scene.agents, scene.num_history, scene.current_step
    hist_valid = a.valid[:, :th]
    keep = np.flatnonzero(hist_valid.any(axis=1))
    n = len(keep)
    pos_w = a.position[keep]
    valid = a.valid[keep]
    hv = valid[:, :th]
    # pose step: current step if observed, else the last observed history step
    pose_step = np.where(hv[:, cur], cur, th - 1 - np.argmax(hv[:, ::-1], axis=1))
    rows = np.arange(n)
    cur_w = pos_w[rows, pose_step]
    head_ok = a.heading_valid[keep][rows, pose_step]
    head_w = np.where(head_ok, a.heading[keep][rows, pose_step].astype(np.float64), np.nan)
    lanes = scene.lanes
    need = np.flatnonzero(~head_ok)
    if len(need):
        est = _estimate_headings(
            pos_w[need], valid[need], pose_step[need], lanes.start, lanes.end, cfg
        )
        head_w[need] = est
    predict = hv[:, cur] & (hv.sum(1) >= MIN_HISTORY_STEPS)
    focal = int(np.flatnonzero(a.is_focal[keep])[0])
    av_rows = np.flatnonzero(a.is_av[keep] & hv[:, cur])
    av_index = int(av_rows[0]) if len(av_rows) else -1
    ref = av_index if av_index >= 0 else focal
    origin = cur_w[ref].copy()
    rotation = float(head_w[ref]) if np.isfinite(head_w[ref]) else 0.0
    # agents with no usable heading keep heading 0 in the scene frame (documented above)
    head_w = np.where(np.isfinite(head_w), head_w, rotation)

    heading_s = wrap_angle(head_w - rotation)
    pos_s = _to_frame(cur_w, origin, rotation)
    hist_s = _to_frame(pos_w[:, :th], origin, rotation)
    # motion vectors in the agent frame (rotation only)
    disp_w = np.zeros((n, th, 2))
    disp_w[:, 1:] = pos_w[:, 1:th] - pos_w[:, : th - 1]
    hist_mask = np.zeros((n, th), bool)
    hist_mask[:, 1:] = hv[:, 1:] & hv[:, :-1]
    disp_a = _to_frame(disp_w, np.zeros(2), head_w[:, None])
    disp_a[~hist_mask] = 0.0
    fut_w = pos_w[:, th:]
    fut_mask = valid[:, th:] & predict[:, None]
    fut_a = _to_frame(fut_w, cur_w[:, None], head_w[:, None])
    fut_a[~fut_mask] = 0.0
    hist_s[~hv] = 0.0

    lane_start = _to_frame(lanes.start, origin, rotation)
    lane_end = _to_frame(lanes.end, origin, rotation)
    lane_attr = np.stack(
        [
            lanes.is_intersection.astype(np.int64),
            lanes.has_traffic_control.astype(np.int64),
            lanes.turn_direction.astype(np.int64),
            lanes.lane_type.astype(np.int64),
        ],
        -1,
    ).reshape(-1, 4)
    return SceneFeatures(
        scene_id=scene.scene_id,
        source=scene.source,
        city=scene.city,
        track_id=a.track_id[keep],
        agent_type=a.object_type[keep].astype(np.int64),
        hist_disp=disp_a.astype(np.float32),
        hist_mask=hist_mask,
        hist_pos=hist_s.astype(np.float32),
        hist_pos_mask=hv.copy(),
        pos=pos_s.astype(np.float32),
        heading=heading_s.astype(np.float32),
        fut=fut_a.astype(np.float32),
        fut_mask=fut_mask,
        predict_mask=predict,
        scored_mask=a.is_scored[keep] & predict,
        focal_index=focal,
        ref_index=ref,
        av_index=av_index,
        lane_start=lane_start.astype(np.float32),
        lane_end=lane_end.astype(np.float32),
        lane_attr=lane_attr,
        origin=origin,
        rotation=rotation,
    )


@dataclass(eq=False)
class Batch:
    """B scenes padded to N agents and L lane segments (torch tensors plus masks).

    Every tensor field's first dimension is B. ``agent_mask`` / ``lane_mask`` mark real rows;
    padded rows hold zeros and must never influence a real agent's output.
    """

    scene_id: list[str]
    source: list[str]
    city: list[str]
    track_id: list[list[str]]
    agent_mask: torch.Tensor  # bool [B, N]
    agent_type: torch.Tensor  # long [B, N]
    hist_disp: torch.Tensor  # float [B, N, T_h, 2]
    hist_mask: torch.Tensor  # bool [B, N, T_h]
    hist_pos: torch.Tensor  # float [B, N, T_h, 2] (scene frame)
    hist_pos_mask: torch.Tensor  # bool [B, N, T_h]
    pos: torch.Tensor  # float [B, N, 2] (scene frame = AV frame)
    heading: torch.Tensor  # float [B, N]
    fut: torch.Tensor  # float [B, N, T, 2] (agent frame, relative to pos)
    fut_mask: torch.Tensor  # bool [B, N, T]
    predict_mask: torch.Tensor  # bool [B, N]
    scored_mask: torch.Tensor  # bool [B, N]
    focal_index: torch.Tensor  # long [B]
    ref_index: torch.Tensor  # long [B]
    av_index: torch.Tensor  # long [B], -1 if none
    lane_mask: torch.Tensor  # bool [B, L]
    lane_start: torch.Tensor  # float [B, L, 2]
    lane_end: torch.Tensor  # float [B, L, 2]
    lane_attr: torch.Tensor  # long [B, L, 4]
    origin: torch.Tensor  # float64 [B, 2] world position of the scene frame
    rotation: torch.Tensor  # float64 [B] world yaw of the scene frame

    @property
    def num_scenes(self) -> int:
        return int(self.agent_mask.shape[0])

    @property
    def num_history(self) -> int:
        return int(self.hist_disp.shape[2])

    @property
    def num_future(self) -> int:
        return int(self.fut.shape[2])

    def to(self, device: torch.device | str) -> Batch:
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.to(device) if isinstance(v, torch.Tensor) else v
        return Batch(**kw)

    def pin_memory(self) -> Batch:
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.pin_memory() if isinstance(v, torch.Tensor) else v
        return Batch(**kw)

    def agent_to_world(self, local: torch.Tensor) -> torch.Tensor:
        """Map agent-frame points relative to each agent's pose into world coordinates.

        Args:
            local: [B, N, ..., 2] points in agent frame i (e.g. predicted locations
                [B, N, M, T, 2]).
        Returns:
            float64 world coordinates of the same shape.
        """
        return self.scene_to_world(self.agent_to_scene(local))

    def agent_to_scene(self, local: torch.Tensor) -> torch.Tensor:
        """Map agent-frame points [B, N, ..., 2] relative to each agent's pose into the scene frame
        (float64, the frame of ``pos``/``heading``)."""
        b, n = local.shape[:2]
        extra = local.dim() - 3
        x = local.double()
        h = self.heading.double().view(b, n, *([1] * extra))
        c, s = torch.cos(h), torch.sin(h)
        p = self.pos.double().view(b, n, *([1] * extra), 2)
        sx = c * x[..., 0] - s * x[..., 1] + p[..., 0]
        sy = s * x[..., 0] + c * x[..., 1] + p[..., 1]
        return torch.stack([sx, sy], -1)

    def scene_to_world(self, xy: torch.Tensor) -> torch.Tensor:
        """Map scene-frame points [B, ..., 2] into world coordinates (float64)."""
        b = xy.shape[0]
        extra = xy.dim() - 2
        x = xy.double()
        r = self.rotation.double().view(b, *([1] * extra))
        c, s = torch.cos(r), torch.sin(r)
        o = self.origin.double().view(b, *([1] * extra), 2)
        wx = c * x[..., 0] - s * x[..., 1] + o[..., 0]
        wy = s * x[..., 0] + c * x[..., 1] + o[..., 1]
        return torch.stack([wx, wy], -1)


def _pad(arrs: list[np.ndarray], size: int, fill=0) -> np.ndarray:
    first = arrs[0]
    out = np.full((len(arrs), size, *first.shape[1:]), fill, dtype=first.dtype)
    for k, a in enumerate(arrs):
        out[k, : len(a)] = a
    return out


def collate(items: list[SceneFeatures]) -> Batch:
    """Pad a list of scenes into one :class:`Batch`."""
    if not items:
        raise ValueError("collate needs at least one scene")
    th = {it.hist_disp.shape[1] for it in items}
    tf = {it.fut.shape[1] for it in items}
    if len(th) != 1 or len(tf) != 1:
        raise ValueError(f"cannot batch scenes with different horizons: history {sorted(th)}, future {sorted(tf)}")
    n = max(len(it.track_id) for it in items)
    nl = max(1, max(len(it.lane_start) for it in items))
    t = torch.from_numpy

    def pad(name: str, size: int, fill=0) -> torch.Tensor:
        return t(_pad([getattr(it, name) for it in items], size, fill))

    agent_mask = np.zeros((len(items), n), bool)
    lane_mask = np.zeros((len(items), nl), bool)
    for k, it in enumerate(items):
        agent_mask[k, : len(it.track_id)] = True
        lane_mask[k, : len(it.lane_start)] = True

    def pad_lanes(name: str, width: int, dtype) -> torch.Tensor:
        out = np.zeros((len(items), nl, width), dtype)
        for k, it in enumerate(items):
            v = getattr(it, name)
            out[k, : len(v)] = v.reshape(len(v), width)
        return t(out)

    return Batch(
        scene_id=[it.scene_id for it in items],
        source=[it.source for it in items],
        city=[it.city for it in items],
        track_id=[list(map(str, it.track_id)) for it in items],
        agent_mask=t(agent_mask),
        agent_type=pad("agent_type", n),
        hist_disp=pad("hist_disp", n),
        hist_mask=pad("hist_mask", n),
        hist_pos=pad("hist_pos", n),
        hist_pos_mask=pad("hist_pos_mask", n),
        pos=pad("pos", n),
        heading=pad("heading", n),
        fut=pad("fut", n),
        fut_mask=pad("fut_mask", n),
        predict_mask=pad("predict_mask", n),
        scored_mask=pad("scored_mask", n),
        focal_index=torch.tensor([it.focal_index for it in items], dtype=torch.long),
        ref_index=torch.tensor([it.ref_index for it in items], dtype=torch.long),
        av_index=torch.tensor([it.av_index for it in items], dtype=torch.long),
        lane_mask=t(lane_mask),
        lane_start=pad_lanes("lane_start", 2, np.float32),
        lane_end=pad_lanes("lane_end", 2, np.float32),
        lane_attr=pad_lanes("lane_attr", 4, np.int64),
        origin=torch.tensor(np.stack([it.origin for it in items]), dtype=torch.float64),
        rotation=torch.tensor([it.rotation for it in items], dtype=torch.float64),
    )
