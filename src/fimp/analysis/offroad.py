"""Where and why the most probable endpoint leaves the map: a breakdown of ``offroad_rate``.

:func:`offroad_records` takes a Batch and the model's agent-frame outputs and returns one record
per agent the metric scores (``scored_mask & predict_mask & agent_mask`` with at least one valid
ground-truth step), with the metric's own quantities and the ones that explain them.
:func:`summarise_offroad` turns the records of many batches into counts, shares and rates by
category. Everything is computed as :meth:`fimp.metrics.ProtocolMetricAccumulator.update_batch`
computes the metric (scene frame, :func:`fimp.metrics.distance_to_segments`, the same
threshold), so the records' offroad share is the metric's ``offroad_rate`` on the same scenes.

Definitions (per scored agent):

* **top mode**: the agent's own highest-probability mode (first maximum, as the metric); its
  **endpoint** is the last future step, the ground truth's endpoint its last valid step.
* **offroad**: the top endpoint is farther than :data:`~fimp.metrics.OFFROAD_THRESHOLD` (2.5 m)
  from every lane centerline segment of the scene. Agents of scenes without lanes get NaN
  distances, ``has_lanes`` False and are left out of the summary (the metric is not defined there).
* **travel**: straight-line displacement from the current position to the position at the last
  valid ground-truth step (the step FDE uses), for the top mode and the ground truth alike, so a
  track that ends early is compared at the same time. Endpoint displacement, not path length: it
  is what puts the endpoint where it is and does not grow with jitter.
* **where** an offroad endpoint lies: ``beyond_map`` when it is farther than
  :data:`BEYOND_MAP_M` (30 m) from every lane; ``outside_lane_hull`` when it lies outside the
  convex hull of the scene's lane points widened by the offroad threshold (past the edge of the
  mapped area, e.g. where the scene's lane crop ends) rather than in a gap between lanes.
* **nearest lane is an intersection**: the nearest segment to the top endpoint carries
  ``is_intersection`` (``lane_attr[..., 0]``; ties count as intersection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from fimp.data.features import Batch
from fimp.data.scene import ObjectType
from fimp.metrics import (
    OFFROAD_THRESHOLD,
    TURN_THRESHOLD_DEG,
    distance_to_segments,
    heading_change,
    renormalise,
    to_numpy,
)

__all__ = [
    "OffroadRecords",
    "offroad_records",
    "concat_records",
    "summarise_offroad",
    "BEYOND_MAP_M",
    "DISTANCE_BINS_M",
    "SPEED_BINS_MPS",
    "TRAVEL_TOLERANCE",
    "MIN_TRAVEL_M",
]

#: an endpoint farther than this from every lane segment lies beyond the map, not between lanes (m)
BEYOND_MAP_M = 30.0
#: bin edges of the offroad endpoint's lane distance (m): 2.5-5, 5-10, 10-30, > 30
DISTANCE_BINS_M = (OFFROAD_THRESHOLD, 5.0, 10.0, BEYOND_MAP_M, math.inf)
#: bin edges of the current speed (m/s): < 1, 1-5, 5-10, 10-15, > 15
SPEED_BINS_MPS = (0.0, 1.0, 5.0, 10.0, 15.0, math.inf)
#: the top mode overshoots (undershoots) when it travels more than (1 + x) (less than 1 - x) times the truth
TRAVEL_TOLERANCE = 0.2
#: below this true travel (m) the agent stands: a travel ratio says nothing there
MIN_TRAVEL_M = 1.0


@dataclass(eq=False)
class OffroadRecords:
    """One row per scored agent (1-d numpy arrays of equal length A; module docstring for terms).

    Attributes:
        scene_id, track_id: str [A].
        agent_type: int [A] (:class:`fimp.data.scene.ObjectType`); focal: bool [A].
        has_lanes: bool [A], the scene has lanes (all distances NaN and flags False otherwise).
        pred_dist: top endpoint's distance to the nearest lane centerline (m); offroad: pred_dist > 2.5 m.
        gt_dist, gt_offroad: the same for the true endpoint.
        top_fde: top mode's endpoint error vs the truth (m, at the last valid step); min_fde: over all modes.
        any_mode_on_map: some mode's endpoint is within 2.5 m of a lane; on_map_prob: their probability mass.
        speed: current speed (m/s; last history displacement / dt, NaN where that step is not valid).
        pred_travel, gt_travel: displacement from the current position (m) of the top mode and the truth.
        heading_change: of the true future (radians, :func:`fimp.metrics.heading_change`; NaN = no direction).
        beyond_map: pred_dist > :data:`BEYOND_MAP_M`; outside_lane_hull: outside the widened lane hull.
        nearest_is_intersection: the lane nearest to the top endpoint is an intersection lane.
    """

    scene_id: np.ndarray
    track_id: np.ndarray
    agent_type: np.ndarray
    focal: np.ndarray
    has_lanes: np.ndarray
    pred_dist: np.ndarray
    offroad: np.ndarray
    gt_dist: np.ndarray
    gt_offroad: np.ndarray
    top_fde: np.ndarray
    min_fde: np.ndarray
    any_mode_on_map: np.ndarray
    on_map_prob: np.ndarray
    speed: np.ndarray
    pred_travel: np.ndarray
    gt_travel: np.ndarray
    heading_change: np.ndarray
    beyond_map: np.ndarray
    outside_lane_hull: np.ndarray
    nearest_is_intersection: np.ndarray

    def __len__(self) -> int:
        return len(self.scene_id)


#: the bool fields of :class:`OffroadRecords` (the rest are floats, ids and agent types)
_BOOL = {"focal", "has_lanes", "offroad", "gt_offroad", "any_mode_on_map", "beyond_map", "outside_lane_hull",
         "nearest_is_intersection"}


def concat_records(parts: list[OffroadRecords]) -> OffroadRecords:
    """The records of several batches as one."""
    if not parts:
        raise ValueError("concat_records needs at least one OffroadRecords")
    return OffroadRecords(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(OffroadRecords)})


def _outside_hull(points: np.ndarray, lane_pts: np.ndarray, margin: float) -> np.ndarray:
    """bool [P]: the points lie outside the convex hull of ``lane_pts`` [L, 2] widened by ``margin``
    (each lane point spread to a square of half-width margin, so one straight lane still has an area)."""
    from scipy.spatial import ConvexHull

    off = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], np.float64) * margin
    hull = ConvexHull((lane_pts[:, None] + off).reshape(-1, 2))
    eq = hull.equations  # [F, 3]: inside iff n . p + c <= 0 for every facet
    return ((points @ eq[:, :2].T + eq[:, 2]) > 1e-9).any(-1)


def offroad_records(batch: Batch, loc: torch.Tensor, prob: torch.Tensor, dt: float = 0.1,
                    threshold: float = OFFROAD_THRESHOLD) -> OffroadRecords:
    """The per-agent offroad records of one batch (module docstring).

    Args:
        batch: the scenes; ``loc`` [B, N, M, T, 2] agent-frame predictions, ``prob`` [B, N, M].
        dt: seconds per step (``Scene.dt``; the Batch does not carry it), for the speed.
        threshold: the offroad distance (the metric's constant by default).
    """
    # the metric's exact path to the scene frame (float32 predictions widened to float64)
    pred = to_numpy(batch.agent_to_scene(loc.detach().float()), np.float64)  # [B, N, M, T, 2]
    p = to_numpy(prob.detach().double(), np.float64)
    gt_local = to_numpy(batch.fut, np.float64)
    gt = to_numpy(batch.agent_to_scene(batch.fut), np.float64)
    gm = to_numpy(batch.fut_mask, bool)
    b, n, m, t, _ = pred.shape
    scored = to_numpy(batch.scored_mask & batch.predict_mask & batch.agent_mask, bool) & gm.any(-1)
    best = np.argmax(p, axis=-1)  # [B, N]; first maximum, as the metric
    last = t - 1 - np.argmax(gm[..., ::-1], axis=-1)  # [B, N] last valid true step
    hc = heading_change(batch.fut, batch.fut_mask)
    lm = to_numpy(batch.lane_mask, bool)
    ls, le = to_numpy(batch.lane_start, np.float64), to_numpy(batch.lane_end, np.float64)
    inter = to_numpy(batch.lane_attr[..., 0], np.int64) == 1
    disp = to_numpy(batch.hist_disp[:, :, -1], np.float64)
    speed = np.where(to_numpy(batch.hist_mask[:, :, -1], bool), np.linalg.norm(disp, axis=-1) / dt, np.nan)
    focal = np.zeros((b, n), bool)
    focal[np.arange(b), to_numpy(batch.focal_index, np.int64)] = True
    agent_type = to_numpy(batch.agent_type, np.int64)

    rows: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(OffroadRecords)}
    for s in range(b):  # one scene at a time: [P, L] distances stay small with many lanes
        idx = np.flatnonzero(scored[s])
        if not len(idx):
            continue
        k = len(idx)
        ends = pred[s, idx, :, -1]  # [k, M, 2] every mode's endpoint
        top = ends[np.arange(k), best[s, idx]]  # [k, 2]
        g_end = gt[s, idx, last[s, idx]]  # [k, 2]
        lanes = bool(lm[s].any())
        if lanes:
            pts = np.concatenate([ends.reshape(-1, 2), g_end])[None]
            d = distance_to_segments(pts, ls[s:s + 1], le[s:s + 1], lm[s:s + 1])[0]
            d_modes, d_gt = d[: k * m].reshape(k, m), d[k * m:]
            d_top = d_modes[np.arange(k), best[s, idx]]
            # the nearest segment is an intersection lane iff the intersection lanes alone are as near
            d_int = distance_to_segments(top[None], ls[s:s + 1], le[s:s + 1], (lm[s] & inter[s])[None])[0]
            lane_pts = np.concatenate([ls[s, lm[s]], le[s, lm[s]]])
            on = d_modes <= threshold
            hull = _outside_hull(top, lane_pts, threshold)
        else:
            d_modes = np.full((k, m), np.nan)
            d_gt = d_top = np.full(k, np.nan)
            d_int = np.full(k, np.inf)
            on = np.zeros((k, m), bool)
            hull = np.zeros(k, bool)
        # errors and travel at the last valid true step (FDE's step), in the agent frame
        at_last = pred[s, idx, :, :, :][np.arange(k), :, last[s, idx]]  # [k, M, 2] (scene frame)
        err = np.linalg.norm(at_last - g_end[:, None], axis=-1)  # [k, M]
        local = to_numpy(loc[s].detach().float(), np.float64)[idx][np.arange(k), best[s, idx], last[s, idx]]
        rows["scene_id"].append(np.full(k, batch.scene_id[s], dtype=object))
        rows["track_id"].append(np.asarray([batch.track_id[s][i] for i in idx], dtype=object))
        rows["agent_type"].append(agent_type[s, idx])
        rows["focal"].append(focal[s, idx])
        rows["has_lanes"].append(np.full(k, lanes))
        rows["pred_dist"].append(d_top)
        rows["offroad"].append(lanes & (d_top > threshold))
        rows["gt_dist"].append(d_gt)
        rows["gt_offroad"].append(lanes & (d_gt > threshold))
        rows["top_fde"].append(err[np.arange(k), best[s, idx]])
        rows["min_fde"].append(err.min(-1))
        rows["any_mode_on_map"].append(on.any(-1))
        rows["on_map_prob"].append(np.where(lanes, (renormalise(p[s, idx]) * on).sum(-1), np.nan))
        rows["speed"].append(speed[s, idx])
        rows["pred_travel"].append(np.linalg.norm(local, axis=-1))
        rows["gt_travel"].append(np.linalg.norm(gt_local[s, idx, last[s, idx]], axis=-1))
        rows["heading_change"].append(hc[s, idx])
        rows["beyond_map"].append(lanes & (d_top > BEYOND_MAP_M))
        rows["outside_lane_hull"].append(hull)
        rows["nearest_is_intersection"].append(lanes & (d_int <= d_top))
    empty = {"scene_id": object, "track_id": object, "agent_type": np.int64}
    return OffroadRecords(**{
        name: np.concatenate(v) if v else np.zeros(0, empty.get(name, bool if name in _BOOL else np.float64))
        for name, v in rows.items()
    })


def _edges_label(lo: float, hi: float) -> str:
    return f">{lo:g}" if math.isinf(hi) else f"{lo:g}-{hi:g}"


def _bin(members: np.ndarray, r: OffroadRecords, num_offroad: int) -> dict[str, Any]:
    """Counts of one bin: agents in it, offroad ones, share of all offroad, rate within the bin."""
    a, o = int(members.sum()), int((members & r.offroad).sum())
    return {
        "agents": a, "agents_share": a / len(r) if len(r) else math.nan,
        "offroad": o, "offroad_share": o / num_offroad if num_offroad else math.nan,
        "rate": o / a if a else math.nan,
        "gt_rate": float(r.gt_offroad[members].mean()) if a else math.nan,
    }


def _mean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def summarise_offroad(records: OffroadRecords) -> dict[str, Any]:
    """Counts, shares and rates of the offroad endpoints by category.

    Only agents of scenes with lanes count. Every bin reports ``agents`` (in the bin),
    ``agents_share`` (of all agents), ``offroad`` (offroad agents in the bin), ``offroad_share``
    (of all offroad agents), ``rate`` (offroad / agents in the bin: where the rate is high, not
    only where the count is) and ``gt_rate`` (the ground truth's offroad rate in the bin).

    Returns:
        ``num_agents``, ``num_without_lanes``, ``num_offroad``, ``offroad_rate``,
        ``gt_offroad_rate``, ``offroad_with_gt_offroad`` (both off the map: the map, not the
        model), ``another_mode_on_map_share`` and ``on_map_prob_mean`` (over the offroad agents),
        ``errors`` (mean top-mode FDE, minFDE, lane distance, speed for offroad and on-map agents),
        and ``bins``: category -> bin label -> counts, for ``distance`` (offroad endpoints' lane
        distance, m), ``where`` (between lanes / past the map edge / beyond the map), ``focal``,
        ``agent_type``, ``turning`` (true heading change > TURN_THRESHOLD_DEG, straight, or no
        direction: the agent stops), ``speed`` (m/s; ``unknown`` only when present), ``travel``
        (top mode vs truth: overshoot / undershoot by more than TRAVEL_TOLERANCE, about right,
        or the truth stands), ``another_mode`` and ``nearest_lane``.
    """
    r = OffroadRecords(**{f.name: getattr(records, f.name)[records.has_lanes] for f in fields(OffroadRecords)})
    off = r.offroad
    no = int(off.sum())
    bins: dict[str, dict[str, Any]] = {}

    def add(cat: str, groups: dict[str, np.ndarray]) -> None:
        bins[cat] = {label: _bin(g, r, no) for label, g in groups.items()}

    dist = {}
    for lo, hi in zip(DISTANCE_BINS_M[:-1], DISTANCE_BINS_M[1:], strict=True):
        dist[_edges_label(lo, hi)] = off & (r.pred_dist > lo) & (r.pred_dist <= hi)
    add("distance", dist)
    add("where", {"between lanes": off & ~r.beyond_map & ~r.outside_lane_hull,
                  "past the map edge": off & ~r.beyond_map & r.outside_lane_hull,
                  f"beyond the map (> {BEYOND_MAP_M:g} m)": off & r.beyond_map})
    add("focal", {"focal": r.focal, "other": ~r.focal})
    add("agent_type", {ObjectType(int(v)).name.lower(): r.agent_type == v for v in np.unique(r.agent_type)})
    turn = np.deg2rad(TURN_THRESHOLD_DEG)
    add("turning", {f"turning (> {TURN_THRESHOLD_DEG:g} deg)": r.heading_change > turn,
                    "straight": r.heading_change <= turn, "no direction (stops)": np.isnan(r.heading_change)})
    speed = {_edges_label(lo, hi): (r.speed >= lo) & (r.speed < hi)
             for lo, hi in zip(SPEED_BINS_MPS[:-1], SPEED_BINS_MPS[1:], strict=True)}
    speed = {(f"<{k.split('-')[1]}" if k.startswith("0-") else k): v for k, v in speed.items()}
    if np.isnan(r.speed).any():
        speed["unknown"] = np.isnan(r.speed)
    add("speed", speed)
    moving = r.gt_travel >= MIN_TRAVEL_M
    ratio = r.pred_travel / np.where(moving, r.gt_travel, 1.0)
    add("travel", {f"overshoot (> +{TRAVEL_TOLERANCE:.0%})": moving & (ratio > 1 + TRAVEL_TOLERANCE),
                   f"undershoot (< -{TRAVEL_TOLERANCE:.0%})": moving & (ratio < 1 - TRAVEL_TOLERANCE),
                   "about right": moving & (np.abs(ratio - 1) <= TRAVEL_TOLERANCE),
                   f"truth stands (< {MIN_TRAVEL_M:g} m)": ~moving})
    # the top mode counts among "any mode": split so that the middle bin is really "another" mode
    add("another_mode", {"top mode on the map": ~off, "top mode off, another mode on the map": off & r.any_mode_on_map,
                         "no mode on the map": ~r.any_mode_on_map})
    add("nearest_lane", {"intersection": r.nearest_is_intersection, "not intersection": ~r.nearest_is_intersection})

    def errors(sel: np.ndarray) -> dict[str, float]:
        return {"agents": int(sel.sum()), "top_fde_mean": _mean(r.top_fde[sel]), "min_fde_mean": _mean(r.min_fde[sel]),
                "lane_dist_median": float(np.median(r.pred_dist[sel])) if sel.any() else math.nan,
                "speed_mean": _mean(r.speed[sel])}

    n = len(r)
    return {
        "num_agents": n,
        "num_without_lanes": int((~records.has_lanes).sum()),
        "num_offroad": no,
        "offroad_rate": no / n if n else math.nan,
        "gt_offroad_rate": float(r.gt_offroad.mean()) if n else math.nan,
        "offroad_with_gt_offroad": int((off & r.gt_offroad).sum()),
        "another_mode_on_map_share": float(r.any_mode_on_map[off].mean()) if no else math.nan,
        "on_map_prob_mean": _mean(r.on_map_prob[off]),
        "errors": {"offroad": errors(off), "on_map": errors(~off)},
        "bins": bins,
        "thresholds": {"offroad_m": OFFROAD_THRESHOLD, "beyond_map_m": BEYOND_MAP_M, "turn_deg": TURN_THRESHOLD_DEG,
                       "travel_tolerance": TRAVEL_TOLERANCE, "min_travel_m": MIN_TRAVEL_M},
    }
