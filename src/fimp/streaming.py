"""Streaming inference: feed observations tick by tick, predict every tracked agent at any time.

Example::

    from fimp import Predictor, StreamingPredictor

    stream = StreamingPredictor(Predictor.from_checkpoint("best.ckpt"), scene_or_lanes, av_id="AV")
    for t, observations in sensor_ticks():          # t in seconds, at the dataset rate (dt)
        stream.update(t, observations)              # [(track_id, x, y, heading or None, type), ...]
        pred = stream.predict()                     # world-frame trajectories of every tracked agent
        pred.trajectories[pred.predicted]           # [n, M, T, 2]

The predictor keeps, per agent, the last ``num_history`` steps (the model's history window) in a
ring buffer. At :meth:`StreamingPredictor.predict` it lays the window out as a
:class:`~fimp.data.scene.Scene` whose current step is the latest update and runs the offline
path unchanged (``scene_to_features`` -> ``collate`` -> model), so frames, masks and the agent
rules are exactly those of training (module docstring of :mod:`fimp.data.features`):

* a step without an observation of an agent (a tick it was missed, or a tick that never came:
  ``t`` jumped by several ``dt``) is an unobserved step; its motion vectors are masked;
* an agent not observed at the latest tick, or with a single observation in the window, is kept
  as *context* (it informs the others, ``predicted`` is False for it);
* an agent with no observation left in the window is forgotten; when its track id comes back
  later it starts a new history;
* without a dataset heading (``heading=None``) the heading comes from the motion, as for
  Argoverse 1.

Agents are listed in the order they were first seen (within one update, in the order given).
The map's lane segments are cropped per prediction to those within reach of some agent (the
model's largest lane radius plus a margin), which leaves the model's output unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from fimp.data.scene import AgentTracks, LaneSegments, ObjectType, Scene
from fimp.predict import Prediction, Predictor

__all__ = ["Observation", "StreamingError", "StreamingPredictor", "observations_from_scene"]


#: ring slot that holds no observation (window steps before the first tick are negative)
_EMPTY = np.iinfo(np.int64).min


class StreamingError(ValueError):
    """Bad input to the streaming predictor (time going backwards, a malformed observation, ...)."""


class Observation(NamedTuple):
    """One agent at one tick, world frame (metres, radians counter-clockwise from +x)."""

    track_id: str
    x: float
    y: float
    heading: float | None = None
    object_type: int | str = ObjectType.VEHICLE


def _object_type(value: int | str, track_id: str) -> int:
    if isinstance(value, str):
        try:
            return int(ObjectType[value.upper()])
        except KeyError:
            raise StreamingError(
                f"track {track_id}: unknown object type {value!r} (one of {', '.join(t.name.lower() for t in ObjectType)})"
            ) from None
    try:
        return int(ObjectType(int(value)))
    except ValueError:
        raise StreamingError(f"track {track_id}: unknown object type {value!r}") from None


def _as_observation(o: Any) -> Observation:
    if isinstance(o, Observation):
        return o
    try:
        return Observation(**o) if isinstance(o, Mapping) else Observation(*o)
    except TypeError as e:
        raise StreamingError(
            f"an observation must be (track_id, x, y[, heading[, object_type]]) or a dict of those fields, got {o!r} ({e})"
        ) from None


def observations_from_scene(scene: Scene, step: int) -> list[Observation]:
    """The observations of ``scene`` at ``step`` (its agents observed then, in scene order), as a
    tracker would deliver them; used to replay prepared scenes."""
    a = scene.agents
    rows = np.flatnonzero(a.valid[:, step])
    return [
        Observation(
            str(a.track_id[i]),
            float(a.position[i, step, 0]),
            float(a.position[i, step, 1]),
            float(a.heading[i, step]) if a.heading_valid[i, step] else None,
            int(a.object_type[i]),
        )
        for i in rows
    ]


class StreamingPredictor:
    """Incremental multi-agent prediction over a live stream of observations (module docstring).

    Args:
        model: a :class:`~fimp.predict.Predictor` (its backend is used), a FIMP module, or a
            checkpoint path.
        map: the lane segments (world frame), or a scene whose lanes are used.
        av_id: track id of the ego vehicle; when observed at the latest tick it is the
            reference agent of the scene frame, as in training.
        focal_id: track id used as the focal agent (the reference when the AV is not observed);
            default: the AV, else the first agent observed at the latest tick.
        dt: seconds between ticks (the dataset rate the model was trained at; 0.1 for
            Argoverse and the SUMO data).
        map_radius: metres around the agents within which lane segments are kept (default: the
            model's largest lane region plus 10 m); ``math.inf`` keeps every segment.
    """

    def __init__(
        self,
        model: Predictor | torch.nn.Module | str | Path,
        map: LaneSegments | Scene,
        av_id: str | None = None,
        focal_id: str | None = None,
        dt: float = 0.1,
        map_radius: float | None = None,
        source: str = "stream",
        city: str = "",
    ) -> None:
        if isinstance(model, (str, Path)):
            model = Predictor.from_checkpoint(model)
        elif isinstance(model, torch.nn.Module):
            cfg = getattr(model, "cfg", None)
            if cfg is None:
                raise StreamingError(f"a {type(model).__name__} has no FIMPConfig (model.cfg); pass a Predictor")
            model = Predictor(model, {"model_config": cfg.to_dict()})
        if not isinstance(model, Predictor):
            raise StreamingError(f"model must be a Predictor, a FIMP module or a checkpoint path, got {type(model).__name__}")
        lanes = map.lanes if isinstance(map, Scene) else map
        if not isinstance(lanes, LaneSegments):
            raise StreamingError(f"map must be LaneSegments or a Scene, got {type(map).__name__}")
        if not dt > 0:
            raise StreamingError(f"dt must be > 0, got {dt}")
        self.predictor = model
        cfg = model.model.cfg
        self.num_history: int = int(cfg.num_history)
        self.num_future: int = int(cfg.num_future)
        self.lanes = lanes
        self.av_id = None if av_id is None else str(av_id)
        self.focal_id = None if focal_id is None else str(focal_id)
        self.dt = float(dt)
        reach = max(cfg.lane_radius, cfg.future_lane_radius + abs(cfg.future_lane_shift))
        self.map_radius = float(map_radius) if map_radius is not None else reach + 10.0
        if not self.map_radius > 0:
            raise StreamingError(f"map_radius must be > 0, got {map_radius}")
        self.source, self.city = source, city
        self._t0: float | None = None
        self._t: float | None = None
        self._step = -1
        w = self.num_history
        self._ids: list[str] = []
        self._row: dict[str, int] = {}
        self._pos = np.zeros((0, w, 2))
        self._head = np.zeros((0, w), np.float32)
        self._head_ok = np.zeros((0, w), bool)
        self._step_at = np.full((0, w), _EMPTY, np.int64)  # absolute step held by each ring slot
        self._type = np.zeros(0, np.int8)

    # ------------------------------------------------------------------ state
    @property
    def time(self) -> float | None:
        """Time of the latest update (None before the first)."""
        return self._t

    @property
    def track_ids(self) -> list[str]:
        """The agents in the history window, in first-seen order."""
        return list(self._ids)

    def reset(self) -> None:
        """Forget every agent and the clock."""
        self._t0 = self._t = None
        self._step = -1
        self._keep(np.zeros(len(self._ids), bool))

    def _add(self, track_id: str) -> int:
        k = len(self._ids)
        if k == len(self._pos):  # grow by doubling
            cap = max(8, 2 * k)

            def grow(a: np.ndarray, fill: Any) -> np.ndarray:
                out = np.full((cap, *a.shape[1:]), fill, a.dtype)
                out[:k] = a[:k]
                return out

            self._pos, self._head = grow(self._pos, 0.0), grow(self._head, 0.0)
            self._head_ok, self._step_at, self._type = grow(self._head_ok, False), grow(self._step_at, _EMPTY), grow(self._type, 0)
        self._ids.append(track_id)
        self._row[track_id] = k
        return k

    def _keep(self, keep: np.ndarray) -> None:
        """Keep only rows ``keep`` (bool over the tracked agents), preserving their order."""
        n = len(self._ids)
        idx = np.flatnonzero(keep)
        for name in ("_pos", "_head", "_head_ok", "_step_at", "_type"):
            a = getattr(self, name)
            a[: len(idx)] = a[:n][idx]
            a[len(idx):n] = _EMPTY if name == "_step_at" else 0
        self._ids = [self._ids[i] for i in idx]
        self._row = {t: k for k, t in enumerate(self._ids)}

    # ------------------------------------------------------------------ input
    def update(self, t: float, observations: Iterable[Any]) -> None:
        """Add the observations of one tick at time ``t`` (seconds).

        ``t`` must be later than the previous tick and on its ``dt`` grid (ticks that never
        came are missing steps). Each observation is an :class:`Observation`, a tuple
        ``(track_id, x, y[, heading[, object_type]])`` or a dict of those fields; ``heading``
        None means the tracker gives none; ``object_type`` is an ``ObjectType`` value or name.

        Raises:
            StreamingError: time not increasing or off the grid, a track twice in one tick,
                non-finite values, an unknown object type.
        """
        t = float(t)
        if not math.isfinite(t):
            raise StreamingError(f"t must be finite, got {t}")
        if self._t0 is None:
            step = 0
        else:
            rel = (t - self._t0) / self.dt
            step = int(round(rel))
            if abs(rel - step) > 0.25:
                raise StreamingError(f"t={t} is not on the dt={self.dt} s grid of the stream (started at t={self._t0})")
            if step <= self._step:
                raise StreamingError(f"t={t} is not after the previous tick t={self._t}")
        obs = [_as_observation(o) for o in observations]
        seen: set[str] = set()
        parsed = []
        for o in obs:
            tid = str(o.track_id)
            if tid in seen:
                raise StreamingError(f"track {tid} is observed twice at t={t}")
            seen.add(tid)
            x, y = float(o.x), float(o.y)
            h = None if o.heading is None else float(o.heading)
            if not (math.isfinite(x) and math.isfinite(y)) or (h is not None and not math.isfinite(h)):
                raise StreamingError(f"track {tid}: non-finite position or heading at t={t}")
            parsed.append((tid, x, y, h, _object_type(o.object_type, tid)))
        # all checks passed: change the state
        if self._t0 is None:
            self._t0 = t
        self._t, self._step = t, step
        slot = step % self.num_history
        for tid, x, y, h, ot in parsed:
            k = self._row.get(tid)
            if k is None:
                k = self._add(tid)
            self._pos[k, slot] = (x, y)
            self._head[k, slot] = 0.0 if h is None else h
            self._head_ok[k, slot] = h is not None
            self._step_at[k, slot] = step
            self._type[k] = ot
        # forget agents with no observation left in the window
        n = len(self._ids)
        if n:
            alive = self._step_at[:n].max(axis=1) > step - self.num_history
            if not alive.all():
                self._keep(alive)

    # ------------------------------------------------------------------ output
    def scene(self) -> Scene | None:
        """The current history window as a :class:`Scene` (future steps all unobserved), or
        None before any agent was seen. This is what :meth:`predict` runs the model on."""
        n = len(self._ids)
        if n == 0 or self._t is None:
            return None
        th, tf = self.num_history, self.num_future
        steps = np.arange(self._step - th + 1, self._step + 1)
        slots = steps % th
        valid_h = self._step_at[:n][:, slots] == steps[None, :]
        pos = np.zeros((n, th + tf, 2))
        pos[:, :th] = np.where(valid_h[..., None], self._pos[:n][:, slots], 0.0)
        head = np.zeros((n, th + tf), np.float32)
        head[:, :th] = np.where(valid_h, self._head[:n][:, slots], 0.0)
        head_ok = np.zeros((n, th + tf), bool)
        head_ok[:, :th] = valid_h & self._head_ok[:n][:, slots]
        valid = np.zeros((n, th + tf), bool)
        valid[:, :th] = valid_h
        ids = np.asarray(self._ids, dtype=str)
        now = valid_h[:, -1]
        is_av = (ids == self.av_id) if self.av_id is not None else np.zeros(n, bool)
        focal = self._focal_row(ids, now, is_av)
        is_focal = np.zeros(n, bool)
        is_focal[focal] = True
        agents = AgentTracks(
            track_id=ids, object_type=self._type[:n].copy(), is_focal=is_focal, is_scored=is_focal.copy(),
            is_av=is_av, position=pos, heading=head, heading_valid=head_ok, valid=valid,
        )  # fmt: skip
        return Scene(
            scene_id=f"{self.source}@{self._t:.3f}", source=self.source, city=self.city, dt=self.dt,
            num_history=th, num_future=tf, agents=agents, lanes=self._crop_lanes(pos[:, :th], valid_h),
        )  # fmt: skip

    def _focal_row(self, ids: np.ndarray, now: np.ndarray, is_av: np.ndarray) -> int:
        if self.focal_id is not None:
            hit = np.flatnonzero(ids == self.focal_id)
            if len(hit):
                return int(hit[0])
        if (is_av & now).any():
            return int(np.flatnonzero(is_av & now)[0])
        return int(np.flatnonzero(now)[0]) if now.any() else 0

    def _crop_lanes(self, pos: np.ndarray, valid: np.ndarray) -> LaneSegments:
        """Lane segments within ``map_radius`` of some agent's observed positions (order kept)."""
        lanes = self.lanes
        if len(lanes) == 0 or math.isinf(self.map_radius):
            return lanes
        pts = pos[valid]  # [P, 2]
        seg = lanes.end - lanes.start
        ln2 = np.maximum((seg**2).sum(-1), 1e-12)
        # distance of every segment to the nearest observed point, by point chunks (bounded memory)
        best = np.full(len(lanes), np.inf)
        for c in range(0, len(pts), 256):
            q = pts[c : c + 256][:, None, :]
            u = np.clip(((q - lanes.start) * seg).sum(-1) / ln2, 0.0, 1.0)
            d = np.linalg.norm(lanes.start + u[..., None] * seg - q, axis=-1)
            best = np.minimum(best, d.min(axis=0))
        keep = best <= self.map_radius
        if keep.all():
            return lanes
        return LaneSegments(
            start=lanes.start[keep], end=lanes.end[keep], is_intersection=lanes.is_intersection[keep],
            has_traffic_control=lanes.has_traffic_control[keep], turn_direction=lanes.turn_direction[keep],
            lane_type=lanes.lane_type[keep], polyline_index=lanes.polyline_index[keep], polyline_id=lanes.polyline_id,
        )  # fmt: skip

    def predict(self) -> Prediction:
        """Predictions of every agent in the window, world frame (see :class:`~fimp.predict.Prediction`):
        ``trajectories`` [N, M, T, 2] for future ticks 1..T after the latest update, ``probabilities``
        [N, M], ``predicted`` False for context agents (not observed at the latest tick, or a single
        observation), rows in :attr:`track_ids` order."""
        scene = self.scene()
        if scene is None:
            m = self.predictor.model.cfg.num_modes
            return Prediction(
                scene_id=f"{self.source}@empty", track_id=np.zeros(0, dtype=str),
                trajectories=np.zeros((0, m, self.num_future, 2)), probabilities=np.zeros((0, m), np.float32),
                predicted=np.zeros(0, bool), scored=np.zeros(0, bool), focal_index=-1,
            )  # fmt: skip
        return self.predictor.predict(scene)
