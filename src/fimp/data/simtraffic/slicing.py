"""Cut a simulation recording into Argoverse-like scenes around interacting focal agents.

Windows of ``num_history + num_future`` steps are taken every ``stride`` steps. In each
window, focal candidates are vehicles observed over all steps that move more than 2 m and
have another agent within 30 m at the current step; each candidate is tagged with the
interaction categories it shows: ``junction`` (drives through a real junction), ``queue``
(below 1 m/s with an agent 0.5-15 m ahead), ``turning`` (heading changes by more than 30
degrees), ``braking`` (decelerates harder than 2 m/s^2 over 0.5 s), else ``following`` (only
the neighbour within 30 m). Reacting to others (queue, braking) scores 1, the map (junction,
turning) 0.5, plus a random term of up to 0.3; the best-scoring candidates at least
``focal_spacing`` metres apart become focal agents.

A scene holds every agent that comes within ``radius`` of the focal's current position at
an observed (history) step, and every lane segment whose midpoint lies within ``radius`` of
it or within *reach* of a kept agent observed at the current step: ``v T + a T^2 / 2 +
reach_margin`` around its current position, with v its current speed, T the future's duration
and a = ``reach_accel``, so that the map covers where the agents can go within the horizon
(generator version 4; versions <= 3 kept only the lanes around the focal, and about 16% of the
scored agents' true AV2-horizon endpoints lay beyond every lane of their scene). With
``max_agents`` set, only that many of them, the focal, the AV and then the nearest (by their
nearest history distance to the focal). Which agents a scene holds, their order (focal, AV, then by their nearest history
distance to the focal) and the choice of the AV (the nearest other vehicle observed over the
whole history, within ``av_radius`` at the current step) use the history steps only: an
agent's presence or position in the list must not tell the model that it will come near
(generator version 3; versions <= 2 kept agents that came within the radius in the future).
The lane reach uses the current step's speed only, so the map does not tell the future either.
Scenes where a kept agent teleports (a gap inside its track or a step longer than physically
possible) are dropped.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from fimp.data.geometry import wrap_angle
from fimp.data.scene import AgentTracks, ObjectType, Scene
from fimp.data.simtraffic.lanes import NetLanes
from fimp.data.simtraffic.simulate import DT, Tracks
from fimp.data.simtraffic.sumo_env import NoScenarioError

__all__ = ["SliceConfig", "SliceStats", "slice_scenes", "CATEGORIES", "MAX_STEP_M", "track_defects"]

#: the longest distance an agent may move in one 0.1 s step (45 m/s); longer is a teleport
MAX_STEP_M = 4.5
CATEGORIES = ("junction", "queue", "turning", "braking", "following")
_PRIMARY_ORDER = ("queue", "braking", "turning", "junction", "following")
_FOCAL_TYPES = (int(ObjectType.VEHICLE), int(ObjectType.BUS))


@dataclass(frozen=True)
class SliceConfig:
    num_history: int = 20
    num_future: int = 30
    stride: int = 50
    max_focal_per_window: int = 8
    max_scenes: int | None = None
    radius: float = 100.0
    neighbour_radius: float = 30.0
    focal_spacing: float = 80.0
    av_radius: float = 50.0
    min_focal_motion: float = 2.0
    max_agents: int | None = None  # keep at most this many agents per scene (focal, AV, then nearest)
    #: lanes within reach of each kept agent: v T + reach_accel T^2 / 2 + reach_margin (m) around it;
    #: 2 m/s^2 is about the mean acceleration of SUMO's passenger types (drawn around 2.6, see demand.py)
    lane_reach: bool = True
    reach_accel: float = 2.0
    reach_margin: float = 10.0

    @property
    def window(self) -> int:
        return self.num_history + self.num_future


@dataclass
class SliceStats:
    windows: int = 0
    candidates: int = 0
    scenes: int = 0
    dropped_teleport: int = 0
    no_av: int = 0
    categories: Counter = field(default_factory=Counter)
    primary: Counter = field(default_factory=Counter)


def track_defects(tracks: Tracks) -> np.ndarray:
    """bool [V, S]: step t is a teleport (a jump > MAX_STEP_M from t-1, or a reappearance after a gap)."""
    v = tracks.valid
    step = np.zeros(v.shape, np.float64)
    step[:, 1:] = np.hypot(*(tracks.position[:, 1:] - tracks.position[:, :-1]).transpose(2, 0, 1))
    both = np.zeros_like(v)
    both[:, 1:] = v[:, 1:] & v[:, :-1]
    jump = both & (step > MAX_STEP_M)
    seen_before = np.zeros_like(v)
    seen_before[:, 1:] = np.cumsum(v, axis=1)[:, :-1] > 0
    prev_invalid = np.zeros_like(v)
    prev_invalid[:, 1:] = ~v[:, :-1]
    reappear = v & prev_invalid & seen_before
    return jump | reappear


def _categories(tracks: Tracks, cand: np.ndarray, others: np.ndarray, s: int, e: int, cur: int,
                junction_tree: cKDTree | None) -> np.ndarray:
    """bool [C, 4]: junction, queue, turning, braking for candidate rows ``cand``."""
    pos = tracks.position[cand, s:e]  # [C, W, 2]
    yaw = tracks.heading[cand, s:e].astype(np.float64)
    spd = tracks.speed[cand, s:e].astype(np.float64)
    sub = np.arange(0, e - s, 5)
    out = np.zeros((len(cand), 4), bool)
    if junction_tree is not None:
        d, _ = junction_tree.query(pos[:, sub].reshape(-1, 2), k=1, distance_upper_bound=4.0)
        out[:, 0] = np.isfinite(d).reshape(len(cand), len(sub)).any(axis=1)
    # queue: slow with another agent just ahead (0.5-15 m along the heading, < 2 m aside);
    # checked with one KD-tree per sampled step so the cost stays linear in the agent count
    for _k, t in enumerate(sub):
        slow = np.flatnonzero(spd[:, t] < 1.0)
        if len(slow) == 0:
            continue
        ov = others[tracks.valid[others, s + t]]
        tree = cKDTree(tracks.position[ov, s + t])
        for i, nb in zip(slow, tree.query_ball_point(pos[slow, t], 15.0), strict=False):
            if out[i, 1] or len(nb) < 2:
                continue
            rel = tracks.position[ov[nb], s + t] - pos[i, t]
            c, sn = np.cos(yaw[i, t]), np.sin(yaw[i, t])
            lon = rel[:, 0] * c + rel[:, 1] * sn
            lat = -rel[:, 0] * sn + rel[:, 1] * c
            out[i, 1] = bool(((lon > 0.5) & (lon < 15.0) & (np.abs(lat) < 2.0)).any())
    out[:, 2] = np.abs(wrap_angle(yaw[:, -1] - yaw[:, 0])) > np.radians(30)
    acc = (spd[:, 5:] - spd[:, :-5]) / (5 * DT)
    out[:, 3] = (acc < -2.0).any(axis=1)
    return out


def slice_scenes(
    tracks: Tracks,
    lanes: NetLanes,
    cfg: SliceConfig,
    rng: np.random.Generator,
    scene_prefix: str,
    city: str,
    what: str = "slicing",
) -> tuple[list[Scene], SliceStats]:
    """All scenes of one recording (see the module docstring); raises :class:`NoScenarioError` if none."""
    W, th = cfg.window, cfg.num_history
    n_steps = tracks.valid.shape[1]
    starts = list(range(0, n_steps - W + 1, cfg.stride))
    stats = SliceStats(windows=len(starts))
    if not starts:
        raise NoScenarioError(f"{what}: the recording ({n_steps} steps) is shorter than one scene ({W} steps)")
    defects = np.cumsum(track_defects(tracks), axis=1)
    lane_tree = cKDTree(lanes.midpoints) if len(lanes.midpoints) else None
    inter = lanes.segments.is_intersection
    junction_tree = cKDTree(lanes.midpoints[inter]) if inter.any() else None
    per_window = cfg.max_focal_per_window
    if cfg.max_scenes is not None:
        per_window = min(per_window, max(1, -(-cfg.max_scenes // len(starts))))
    focal_type = np.isin(tracks.object_type, _FOCAL_TYPES)
    scenes: list[Scene] = []
    for wi, s in enumerate(starts):
        e, cur = s + W, s + th - 1
        win_valid = tracks.valid[:, s:e]
        present = np.flatnonzero(win_valid.any(axis=1))
        if len(present) == 0:
            continue
        affected = (defects[:, e - 1] - defects[:, s]) > 0
        full = win_valid.all(axis=1) & ~affected
        pos = tracks.position[:, s:e]
        path = np.hypot(*np.diff(pos, axis=1).transpose(2, 0, 1)).sum(axis=1)
        at_cur = np.flatnonzero(tracks.valid[:, cur])
        cur_tree = cKDTree(tracks.position[at_cur, cur])
        counts = np.asarray([len(x) - 1 for x in cur_tree.query_ball_point(
            tracks.position[at_cur, cur], cfg.neighbour_radius)], np.int64)
        neigh = np.zeros(len(tracks.ids), np.int64)
        neigh[at_cur] = counts
        cand = np.flatnonzero(full & focal_type & (path > cfg.min_focal_motion) & (neigh > 0))
        stats.candidates += len(cand)
        if len(cand) == 0:
            continue
        cats = _categories(tracks, cand, present, s, e, cur, junction_tree)
        # reacting to other agents (queueing, braking) ranks first, then the map (junction, turn);
        # the random term keeps the mix of focal behaviours close to that of the candidates
        score = (1.0 * (cats[:, 1] | cats[:, 3]) + 0.5 * (cats[:, 0] | cats[:, 2])
                 + 0.1 * np.minimum(neigh[cand], 5) / 5 + rng.uniform(0, 0.3, len(cand)))
        order = cand[np.argsort(-score, kind="stable")]
        cat_of = {int(r): cats[i] for i, r in enumerate(cand)}
        chosen: list[int] = []
        for f in order:
            if len(chosen) >= per_window or (cfg.max_scenes is not None and len(scenes) >= cfg.max_scenes):
                break
            p = tracks.position[f, cur]
            if any(np.hypot(*(tracks.position[g, cur] - p)) < cfg.focal_spacing for g in chosen):
                continue
            scene = _make_scene(tracks, lanes, lane_tree, cfg, present, f, s, e, cur, full, affected,
                                f"{scene_prefix}-w{wi:03d}-{tracks.ids[f]}", city)
            if scene is None:
                stats.dropped_teleport += 1
                continue
            chosen.append(int(f))
            scenes.append(scene)
            c = cat_of[int(f)]
            names = [CATEGORIES[k] for k in range(4) if c[k]] or ["following"]
            stats.categories.update(names)
            # the primary category is the most specific one the focal shows
            stats.primary[next(n for n in _PRIMARY_ORDER if n in names)] += 1
            if scene.av_index is None:
                stats.no_av += 1
        if cfg.max_scenes is not None and len(scenes) >= cfg.max_scenes:
            break
    stats.scenes = len(scenes)
    if not scenes:
        raise NoScenarioError(
            f"{what}: no valid scenario in {len(starts)} windows ({stats.candidates} focal candidates, "
            f"{stats.dropped_teleport} dropped for teleports): no vehicle moved with a neighbour within "
            f"{cfg.neighbour_radius:.0f} m over a whole window"
        )
    return scenes, stats


def agent_reach(speed: np.ndarray, horizon_s: float, accel: float, margin: float) -> np.ndarray:
    """How far (m) an agent at ``speed`` (m/s) may get within ``horizon_s``: ``v T + a T^2 / 2 + margin``."""
    return np.asarray(speed, np.float64) * horizon_s + 0.5 * accel * horizon_s ** 2 + margin


def _scene_lanes(tracks: Tracks, lane_tree: cKDTree, cfg: SliceConfig, rows: np.ndarray, f: int, cur: int) -> np.ndarray:
    """Lane segments (midpoints) within ``radius`` of the focal and, with ``lane_reach``, within reach of
    every kept agent observed at the current step: one ball query with a radius per centre."""
    centres, radii = tracks.position[[f], cur], np.array([cfg.radius])
    if cfg.lane_reach:
        now = rows[tracks.valid[rows, cur]]
        reach = agent_reach(np.abs(tracks.speed[now, cur]), cfg.num_future * DT, cfg.reach_accel, cfg.reach_margin)
        centres, radii = np.concatenate([centres, tracks.position[now, cur]]), np.concatenate([radii, reach])
    hits = lane_tree.query_ball_point(centres, radii)
    return np.unique(np.concatenate([np.asarray(h, np.int64) for h in hits]))


def _make_scene(tracks: Tracks, lanes: NetLanes, lane_tree: cKDTree | None, cfg: SliceConfig,
                present: np.ndarray, f: int, s: int, e: int, cur: int, full: np.ndarray, affected: np.ndarray,
                scene_id: str, city: str) -> Scene | None:
    fpos = tracks.position[f, cur]
    th = cfg.num_history
    # selection, order and AV choice see the history steps only (no future leak, see the docstring)
    hvalid = tracks.valid[present, s:s + th]
    d = np.hypot(*(tracks.position[present, s:s + th] - fpos).transpose(2, 0, 1))
    d = np.where(hvalid, d, np.inf)
    near = (d <= cfg.radius).any(axis=1)
    rows = present[near]
    dmin = d[near].min(axis=1)
    # the AV: the nearest other vehicle observed over the whole history, within av_radius now
    dcur = d[near][:, th - 1]
    av_ok = (hvalid[near].all(axis=1) & (tracks.object_type[rows] == int(ObjectType.VEHICLE)) & (rows != f)
             & (dcur <= cfg.av_radius))
    av = int(rows[np.argmin(np.where(av_ok, dcur, np.inf))]) if av_ok.any() else -1
    rank = np.where(rows == f, -2.0, np.where(rows == av, -1.0, dmin))
    rows = rows[np.lexsort((rows, rank))]
    if cfg.max_agents is not None:
        rows = rows[:cfg.max_agents]
    if affected[rows].any():
        return None
    v = tracks.valid[rows, s:e]
    pos = np.where(v[..., None], tracks.position[rows, s:e], 0.0)
    heading = np.where(v, tracks.heading[rows, s:e], np.float32(0)).astype(np.float32)
    agents = AgentTracks(
        track_id=np.asarray(tracks.ids[rows], dtype=str),
        object_type=tracks.object_type[rows].astype(np.int8),
        is_focal=rows == f,
        is_scored=full[rows] & v.all(axis=1),
        is_av=rows == av,
        position=pos.astype(np.float64),
        heading=heading,
        heading_valid=v.copy(),
        valid=v.copy(),
    )
    if lane_tree is not None:
        lane_segs = lanes.select(_scene_lanes(tracks, lane_tree, cfg, rows, f, cur))
    else:
        lane_segs = lanes.select(np.zeros(0, np.int64))
    return Scene(scene_id=scene_id, source="sumo", city=city, dt=DT, num_history=cfg.num_history,
                 num_future=cfg.num_future, agents=agents, lanes=lane_segs).validate()
