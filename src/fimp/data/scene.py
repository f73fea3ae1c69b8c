"""The common scene representation shared by every data source.

Every adapter (Argoverse 1, Argoverse 2, the SUMO simulator, ...) produces :class:`Scene`
objects; the model never sees anything else (it consumes the tensors built from scenes by
:mod:`fimp.data.features`). A scene is stored in *world* coordinates, float64, exactly as the
source gives it; all normalisation happens later.

Layout is struct-of-arrays (like av2's typed dataclasses, but vectorised): agents are rows of
:class:`AgentTracks`, lane segments rows of :class:`LaneSegments`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from fimp.data.errors import SceneError

__all__ = [
    "ObjectType",
    "TurnDirection",
    "LaneType",
    "AgentTracks",
    "LaneSegments",
    "Scene",
    "SceneError",
    "MIN_HISTORY_STEPS",
    "MAX_ABS_COORDINATE",
]

#: an agent needs this many valid history steps (including the current one) to be predicted
MIN_HISTORY_STEPS = 2
#: the largest |x| or |y| (metres) a valid agent position or lane point may have. Real maps span
#: a few tens of km (AV2's UTM-like city frames stay below 1e5 m); beyond 1e6 m a float32 model
#: input loses centimetre resolution and 1e300 overflows it, so such a scene is refused.
MAX_ABS_COORDINATE = 1e6


class ObjectType(enum.IntEnum):
    """Agent object type. Adapters map their own vocabularies onto this one."""

    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    BUS = 3
    MOTORCYCLIST = 4
    STATIC = 5
    UNKNOWN = 6


class TurnDirection(enum.IntEnum):
    NONE = 0
    LEFT = 1
    RIGHT = 2


class LaneType(enum.IntEnum):
    VEHICLE = 0
    BIKE = 1
    BUS = 2
    PEDESTRIAN = 3
    UNKNOWN = 4


@dataclass(eq=False)
class AgentTracks:
    """All agents of one scene, one row each.

    Attributes:
        track_id: source track ids, kept as strings (AV2 uses "AV" and numeric strings).
        object_type: :class:`ObjectType` values, int8 [N].
        is_focal: the scene's focal agent (exactly one), bool [N].
        is_scored: agents scored by the benchmark (AV2 SCORED + FOCAL; AV1 only the AGENT), bool [N].
        is_av: the ego / AV track (at most one), bool [N].
        position: world-frame x, y per step, float64 [N, T_h + T, 2]; 0 where invalid.
        heading: world-frame yaw in radians (counter-clockwise from +x) per step, float32
            [N, T_h + T]; only meaningful where ``heading_valid``.
        heading_valid: True where the source gives a heading, bool [N, T_h + T]
            (all False for Argoverse 1, which has none).
        valid: True where the agent was observed at that step, bool [N, T_h + T].
    """

    track_id: np.ndarray
    object_type: np.ndarray
    is_focal: np.ndarray
    is_scored: np.ndarray
    is_av: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    heading_valid: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return int(self.position.shape[0])

    @classmethod
    def empty(cls, num_steps: int) -> AgentTracks:
        return cls(
            track_id=np.zeros((0,), dtype="<U1"),
            object_type=np.zeros((0,), np.int8),
            is_focal=np.zeros((0,), bool),
            is_scored=np.zeros((0,), bool),
            is_av=np.zeros((0,), bool),
            position=np.zeros((0, num_steps, 2), np.float64),
            heading=np.zeros((0, num_steps), np.float32),
            heading_valid=np.zeros((0, num_steps), bool),
            valid=np.zeros((0, num_steps), bool),
        )

    def select(self, index: np.ndarray) -> AgentTracks:
        """Rows ``index`` (an int or bool array) as a new AgentTracks."""
        return AgentTracks(**{k: getattr(self, k)[index] for k in AGENT_FIELDS})


@dataclass(eq=False)
class LaneSegments:
    """Lane centerline segments (one straight piece each) of one scene.

    Attributes:
        start, end: world-frame segment endpoints, float64 [L, 2]; the direction of travel
            goes from start to end.
        is_intersection: bool [L].
        has_traffic_control: bool [L] (False where the source does not say, e.g. AV2).
        turn_direction: :class:`TurnDirection`, int8 [L] (NONE where the source does not say).
        lane_type: :class:`LaneType`, int8 [L].
        polyline_index: index into ``polyline_id`` of the lane the segment was cut from, int32 [L].
        polyline_id: source lane ids, strings [P].
    """

    start: np.ndarray
    end: np.ndarray
    is_intersection: np.ndarray
    has_traffic_control: np.ndarray
    turn_direction: np.ndarray
    lane_type: np.ndarray
    polyline_index: np.ndarray
    polyline_id: np.ndarray

    def __len__(self) -> int:
        return int(self.start.shape[0])

    @classmethod
    def empty(cls) -> LaneSegments:
        return cls(
            start=np.zeros((0, 2), np.float64),
            end=np.zeros((0, 2), np.float64),
            is_intersection=np.zeros((0,), bool),
            has_traffic_control=np.zeros((0,), bool),
            turn_direction=np.zeros((0,), np.int8),
            lane_type=np.zeros((0,), np.int8),
            polyline_index=np.zeros((0,), np.int32),
            polyline_id=np.zeros((0,), dtype="<U1"),
        )

    @classmethod
    def from_polylines(
        cls,
        polylines: list[np.ndarray],
        polyline_ids: list[str],
        is_intersection: list[bool] | np.ndarray,
        has_traffic_control: list[bool] | np.ndarray | None = None,
        turn_direction: list[int] | np.ndarray | None = None,
        lane_type: list[int] | np.ndarray | None = None,
    ) -> LaneSegments:
        """Cut each centerline polyline [P_k, 2] into its consecutive segments.

        Per-polyline attributes are repeated onto every segment of that polyline. A polyline
        with fewer than 2 points gives no segment.
        """
        n = len(polylines)
        if len(polyline_ids) != n:
            raise ValueError("polyline_ids must have one id per polyline")
        htc = np.zeros(n, bool) if has_traffic_control is None else np.asarray(has_traffic_control, bool)
        turn = np.zeros(n, np.int8) if turn_direction is None else np.asarray(turn_direction, np.int8)
        ltype = np.zeros(n, np.int8) if lane_type is None else np.asarray(lane_type, np.int8)
        inter = np.asarray(is_intersection, bool)
        for name, arr in (("is_intersection", inter), ("has_traffic_control", htc), ("turn_direction", turn), ("lane_type", ltype)):
            if arr.shape != (n,):
                raise ValueError(f"{name} must have one value per polyline ({n}), got shape {arr.shape}")
        starts, ends, owner = [], [], []
        for k, line in enumerate(polylines):
            line = np.asarray(line, np.float64)[:, :2]
            if len(line) < 2:
                continue
            starts.append(line[:-1])
            ends.append(line[1:])
            owner.append(np.full(len(line) - 1, k, np.int32))
        if not starts:
            seg = cls.empty()
            seg.polyline_id = np.asarray(polyline_ids, dtype=str) if n else seg.polyline_id
            return seg
        owner_a = np.concatenate(owner)
        return cls(
            start=np.concatenate(starts),
            end=np.concatenate(ends),
            is_intersection=inter[owner_a],
            has_traffic_control=htc[owner_a],
            turn_direction=turn[owner_a],
            lane_type=ltype[owner_a],
            polyline_index=owner_a,
            polyline_id=np.asarray(polyline_ids, dtype=str),
        )


AGENT_FIELDS = (
    "track_id",
    "object_type",
    "is_focal",
    "is_scored",
    "is_av",
    "position",
    "heading",
    "heading_valid",
    "valid",
)
LANE_FIELDS = (
    "start",
    "end",
    "is_intersection",
    "has_traffic_control",
    "turn_direction",
    "lane_type",
    "polyline_index",
)


@dataclass(eq=False)
class Scene:
    """One scenario: agents over T_h history + T future steps and the lane segments around them.

    Step ``num_history - 1`` is the *current* step (t = T_h in the paper's 1-based notation).
    Test-split scenes carry ``num_future`` future steps that are all invalid.
    """

    scene_id: str
    source: str
    city: str
    dt: float
    num_history: int
    num_future: int
    agents: AgentTracks
    lanes: LaneSegments = field(default_factory=LaneSegments.empty)

    @property
    def num_steps(self) -> int:
        return self.num_history + self.num_future

    @property
    def current_step(self) -> int:
        return self.num_history - 1

    @property
    def focal_index(self) -> int:
        idx = np.flatnonzero(self.agents.is_focal)
        if len(idx) != 1:
            raise SceneError(f"scene {self.scene_id}: expected exactly one focal agent, found {len(idx)}")
        return int(idx[0])

    @property
    def av_index(self) -> int | None:
        idx = np.flatnonzero(self.agents.is_av)
        return int(idx[0]) if len(idx) else None

    @property
    def has_future(self) -> bool:
        return bool(self.agents.valid[:, self.num_history :].any())

    def history_counts(self) -> np.ndarray:
        """Valid history steps per agent, int [N]."""
        return self.agents.valid[:, : self.num_history].sum(axis=1)

    def predictable(self) -> np.ndarray:
        """Agents the model can predict: observed at the current step with >= 2 history steps.

        The others are kept as context (their last observed pose still informs interaction).
        """
        v = self.agents.valid
        return v[:, self.current_step] & (self.history_counts() >= MIN_HISTORY_STEPS)

    def validate(self, num_history: int | None = None, num_future: int | None = None,
                 dataset_rules: bool = True) -> Scene:
        """Check the scene; raise :class:`SceneError` naming the scene and the problem.

        Args:
            num_history, num_future: when given, the step counts the config expects.
            dataset_rules: also check the rules of a benchmark scene (the focal agent is observed
                now with >= 2 history steps, every scored agent is predictable). False checks only
                what the model needs of its input (shapes, finite coordinates within
                ``MAX_ABS_COORDINATE``, known types, one focal agent, lanes): the Predictor's check,
                which also takes the partial scenes of a live stream.
        Returns:
            the scene itself, so adapters can ``return scene.validate()``.
        """
        sid = self.scene_id
        a = self.agents
        n, steps = a.position.shape[0], self.num_steps
        if num_history is not None and num_history != self.num_history:
            raise SceneError(
                f"scene {sid}: has {self.num_history} history steps but the config expects {num_history}"
            )
        if num_future is not None and num_future != self.num_future:
            raise SceneError(
                f"scene {sid}: has {self.num_future} future steps but the config expects {num_future}"
            )
        if self.num_history < MIN_HISTORY_STEPS or self.num_future < 1:
            raise SceneError(f"scene {sid}: needs >= {MIN_HISTORY_STEPS} history and >= 1 future step, got {self.num_history}/{self.num_future}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise SceneError(f"scene {sid}: step duration dt must be positive, got {self.dt}")
        if n == 0:
            raise SceneError(f"scene {sid}: the scene is empty (no agents)")
        shapes = {
            "position": (n, steps, 2),
            "heading": (n, steps),
            "heading_valid": (n, steps),
            "valid": (n, steps),
        }
        for name, shape in shapes.items():
            got = getattr(a, name).shape
            if got != shape:
                raise SceneError(f"scene {sid}: agents.{name} has shape {got}, expected {shape} (T_h + T = {steps})")
        for name in ("track_id", "object_type", "is_focal", "is_scored", "is_av"):
            if getattr(a, name).shape != (n,):
                raise SceneError(f"scene {sid}: agents.{name} must have shape ({n},)")
        if a.position.dtype.kind != "f" or a.valid.dtype != bool or a.heading_valid.dtype != bool:
            raise SceneError(f"scene {sid}: agents.position must be float and agents.valid / heading_valid bool")
        pos_ok = np.isfinite(a.position).all(axis=-1)
        bad = a.valid & ~pos_ok
        if bad.any():
            i, t = np.argwhere(bad)[0]
            raise SceneError(f"scene {sid}: non-finite position for track {a.track_id[i]} at step {t}")
        far = a.valid & (np.abs(np.where(pos_ok[..., None], a.position, 0.0)) > MAX_ABS_COORDINATE).any(axis=-1)
        if far.any():
            i, t = np.argwhere(far)[0]
            raise SceneError(
                f"scene {sid}: track {a.track_id[i]} at step {t} is at ({a.position[i, t, 0]:.6g}, "
                f"{a.position[i, t, 1]:.6g}), outside |x|, |y| <= {MAX_ABS_COORDINATE:.0e} m"
            )
        known = np.isin(a.object_type, [int(t) for t in ObjectType])
        if not known.all():
            i = int(np.flatnonzero(~known)[0])
            raise SceneError(f"scene {sid}: track {a.track_id[i]} has unknown object type {int(a.object_type[i])}")
        hbad = a.heading_valid & a.valid & ~np.isfinite(a.heading)
        if hbad.any():
            i, t = np.argwhere(hbad)[0]
            raise SceneError(f"scene {sid}: non-finite heading for track {a.track_id[i]} at step {t}")
        if len(np.unique(a.track_id)) != n:
            raise SceneError(f"scene {sid}: duplicate track ids")
        if a.is_av.sum() > 1:
            raise SceneError(f"scene {sid}: more than one AV track")
        fi = self.focal_index
        if not dataset_rules:
            pass
        elif not a.valid[fi, self.current_step]:
            raise SceneError(
                f"scene {sid}: focal track {a.track_id[fi]} is not observed at the current step "
                f"{self.current_step} (the last history step), so it cannot be predicted"
            )
        elif self.history_counts()[fi] < MIN_HISTORY_STEPS:
            raise SceneError(
                f"scene {sid}: focal track {a.track_id[fi]} has {int(self.history_counts()[fi])} valid history "
                f"step(s) (needs >= {MIN_HISTORY_STEPS}, including the current step {self.current_step})"
            )
        scored_bad = a.is_scored & ~self.predictable() & dataset_rules
        if scored_bad.any():
            i = int(np.flatnonzero(scored_bad)[0])
            raise SceneError(
                f"scene {sid}: scored track {a.track_id[i]} cannot be predicted "
                f"(needs >= {MIN_HISTORY_STEPS} valid history steps including the current one)"
            )
        lanes = self.lanes
        nl = len(lanes)
        for name in LANE_FIELDS:
            arr = getattr(lanes, name)
            if arr.shape[0] != nl:
                raise SceneError(f"scene {sid}: lanes.{name} has {arr.shape[0]} rows, expected {nl}")
        if nl and not (np.isfinite(lanes.start).all() and np.isfinite(lanes.end).all()):
            raise SceneError(f"scene {sid}: non-finite lane segment coordinates")
        if nl and max(np.abs(lanes.start).max(), np.abs(lanes.end).max()) > MAX_ABS_COORDINATE:
            raise SceneError(f"scene {sid}: lane segment coordinates outside |x|, |y| <= {MAX_ABS_COORDINATE:.0e} m")
        if nl and (lanes.polyline_index.min() < 0 or lanes.polyline_index.max() >= len(lanes.polyline_id)):
            raise SceneError(f"scene {sid}: lane polyline_index out of range")
        return self

    def equals(self, other: Scene) -> bool:
        """Exact equality of every field (used by cache round-trip tests)."""
        if not isinstance(other, Scene):
            return False
        meta = ("scene_id", "source", "city", "dt", "num_history", "num_future")
        if any(getattr(self, k) != getattr(other, k) for k in meta):
            return False
        for k in AGENT_FIELDS:
            x, y = getattr(self.agents, k), getattr(other.agents, k)
            if x.shape != y.shape or x.dtype.kind != y.dtype.kind or not np.array_equal(x, y):
                return False
        for k in (*LANE_FIELDS, "polyline_id"):
            x, y = getattr(self.lanes, k), getattr(other.lanes, k)
            if x.shape != y.shape or x.dtype.kind != y.dtype.kind or not np.array_equal(x, y):
                return False
        return True
