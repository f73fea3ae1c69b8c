"""The common scene representation: validation messages, predictability flags, lane cutting."""

from __future__ import annotations

import numpy as np
import pytest

from fimp.data.scene import (
    MIN_HISTORY_STEPS,
    AgentTracks,
    LaneSegments,
    LaneType,
    ObjectType,
    Scene,
    SceneError,
    TurnDirection,
)
from fimp.data.synthetic import make_synthetic_scene

TH, TF = 5, 4


def _scene(num_agents: int = 3, scene_id: str = "scene-xyz") -> Scene:
    """Agents driving east at 1 m/step, all observed at every step; agent 0 focal, 1 AV."""
    steps = TH + TF
    pos = np.zeros((num_agents, steps, 2))
    pos[:, :, 0] = np.arange(steps)
    pos[:, :, 1] = 4.0 * np.arange(num_agents)[:, None]
    valid = np.ones((num_agents, steps), bool)
    focal = np.zeros(num_agents, bool)
    focal[0] = True
    av = np.zeros(num_agents, bool)
    av[1] = True
    agents = AgentTracks(
        track_id=np.asarray([f"t{i}" for i in range(num_agents)]),
        object_type=np.full(num_agents, ObjectType.VEHICLE, np.int8),
        is_focal=focal,
        is_scored=focal.copy(),
        is_av=av,
        position=pos,
        heading=np.zeros((num_agents, steps), np.float32),
        heading_valid=valid.copy(),
        valid=valid,
    )
    lanes = LaneSegments.from_polylines([np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])], ["L0"], [False])
    return Scene(scene_id, "test", "nowhere", 0.1, TH, TF, agents, lanes)


def test_valid_scene_passes_and_returns_itself():
    s = _scene()
    assert s.validate(TH, TF) is s
    assert s.current_step == TH - 1 and s.num_steps == TH + TF
    assert s.focal_index == 0 and s.av_index == 1 and s.has_future


def test_empty_scene_is_refused_with_its_id():
    s = _scene()
    s.agents = AgentTracks.empty(TH + TF)
    with pytest.raises(SceneError, match=r"scene scene-xyz: .*empty"):
        s.validate()


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_are_refused(value: float):
    s = _scene()
    s.agents.position[2, 3, 1] = value
    with pytest.raises(SceneError, match=r"scene scene-xyz: non-finite position for track t2 at step 3"):
        s.validate()


def test_non_finite_at_an_invalid_step_is_ignored_but_lanes_are_checked():
    s = _scene()
    s.agents.valid[2, 3] = False
    s.agents.position[2, 3] = np.nan  # masked out: not data
    s.validate()
    s.lanes.end[0, 0] = np.inf
    with pytest.raises(SceneError, match=r"scene scene-xyz: non-finite lane"):
        s.validate()


def test_horizons_inconsistent_with_config():
    s = _scene()
    with pytest.raises(SceneError, match=rf"scene scene-xyz: has {TH} history steps but the config expects 20"):
        s.validate(num_history=20)
    with pytest.raises(SceneError, match=rf"scene scene-xyz: has {TF} future steps but the config expects 30"):
        s.validate(num_future=30)
    # arrays that do not match the declared horizons
    s.num_future = TF + 1
    with pytest.raises(SceneError, match=r"scene scene-xyz: agents.position has shape"):
        s.validate()


@pytest.mark.parametrize("case", ["one_step", "not_current"])
def test_focal_needs_two_history_steps_including_current(case: str):
    s = _scene()
    if case == "one_step":
        s.agents.valid[0, : TH - 1] = False  # only the current step
    else:
        s.agents.valid[0, TH - 1] = False  # not observed at the current step
    s.agents.position[~s.agents.valid] = 0.0
    # a focal missing only at the current step is reported as such, not as "has 19 valid history steps"
    msg = r"focal track t0 has 1 valid history step" if case == "one_step" else r"focal track t0 is not observed at the current step"
    with pytest.raises(SceneError, match=rf"scene scene-xyz: {msg}"):
        s.validate()


def test_scored_agent_must_be_predictable():
    s = _scene()
    s.agents.is_scored[2] = True
    s.agents.valid[2, : TH - 1] = False
    with pytest.raises(SceneError, match=r"scene scene-xyz: scored track t2 cannot be predicted"):
        s.validate()


def test_other_structural_errors_name_the_scene():
    s = _scene()
    s.agents.track_id = np.asarray(["a", "a", "b"])
    with pytest.raises(SceneError, match=r"scene scene-xyz: duplicate track ids"):
        s.validate()
    s = _scene()
    s.agents.is_focal[:] = False
    with pytest.raises(SceneError, match=r"scene scene-xyz: expected exactly one focal agent, found 0"):
        s.validate()
    s = _scene()
    s.agents.is_av[:] = True
    with pytest.raises(SceneError, match=r"scene scene-xyz: more than one AV"):
        s.validate()
    s = _scene()
    s.dt = 0.0
    with pytest.raises(SceneError, match=r"scene scene-xyz: step duration"):
        s.validate()


def test_short_history_agents_are_context_not_dropped():
    s = _scene(5)
    v = s.agents.valid
    v[2, : TH - 1] = False  # only the current step: too short
    v[3, TH - 1 :] = False  # left before the current step
    v[4, : TH - 2] = False  # exactly 2 steps: predictable
    s.agents.position[~v] = 0.0
    s.validate()  # unscored context agents are fine
    assert len(s.agents) == 5  # kept
    np.testing.assert_array_equal(s.predictable(), [True, True, False, False, True])
    np.testing.assert_array_equal(s.history_counts(), [TH, TH, 1, TH - 1, 2])
    assert MIN_HISTORY_STEPS == 2


def test_test_split_scene_has_no_future():
    s = _scene()
    s.agents.valid[:, TH:] = False
    s.agents.position[:, TH:] = 0.0
    assert not s.validate().has_future


def test_from_polylines_segments_and_attributes():
    lines = [
        np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]),  # 3 segments
        np.array([[5.0, 5.0]]),  # a single point: no segment
        np.array([[0.0, 0.0, 9.0], [0.0, 2.0, 9.0]]),  # 3-D points: z dropped, 1 segment
    ]
    seg = LaneSegments.from_polylines(
        lines,
        ["a", "b", "c"],
        is_intersection=[True, False, False],
        has_traffic_control=[False, True, True],
        turn_direction=[TurnDirection.LEFT, TurnDirection.NONE, TurnDirection.RIGHT],
        lane_type=[LaneType.BUS, LaneType.VEHICLE, LaneType.BIKE],
    )
    assert len(seg) == 4
    np.testing.assert_array_equal(seg.start, [[0, 0], [1, 0], [2, 0], [0, 0]])
    np.testing.assert_array_equal(seg.end, [[1, 0], [2, 0], [3, 0], [0, 2]])
    np.testing.assert_array_equal(seg.polyline_index, [0, 0, 0, 2])
    np.testing.assert_array_equal(seg.polyline_id, ["a", "b", "c"])
    np.testing.assert_array_equal(seg.is_intersection, [True, True, True, False])
    np.testing.assert_array_equal(seg.has_traffic_control, [False, False, False, True])
    np.testing.assert_array_equal(seg.turn_direction, [1, 1, 1, 2])
    np.testing.assert_array_equal(seg.lane_type, [LaneType.BUS] * 3 + [LaneType.BIKE])
    assert seg.start.dtype == np.float64 and seg.polyline_index.dtype == np.int32
    assert seg.turn_direction.dtype == np.int8 and seg.lane_type.dtype == np.int8
    # defaults: no traffic control, no turn, vehicle lanes
    d = LaneSegments.from_polylines(lines[:1], ["a"], [False])
    assert not d.has_traffic_control.any() and (d.turn_direction == 0).all() and (d.lane_type == 0).all()
    with pytest.raises(ValueError, match="one id per polyline"):
        LaneSegments.from_polylines(lines, ["a"], [False] * 3)
    empty = LaneSegments.from_polylines([np.zeros((1, 2))], ["x"], [False])
    assert len(empty) == 0 and list(empty.polyline_id) == ["x"]


def test_bad_polyline_index_is_refused():
    s = _scene()
    s.lanes.polyline_index[:] = 3
    with pytest.raises(SceneError, match=r"scene scene-xyz: lane polyline_index out of range"):
        s.validate()


def test_select_and_equals():
    s = _scene(4)
    sub = s.agents.select(np.array([0, 2]))
    assert list(sub.track_id) == ["t0", "t2"] and sub.position.shape == (2, TH + TF, 2)
    other = _scene(4)
    assert s.equals(other)
    other.agents.position[1, 2, 0] += 1e-9
    assert not s.equals(other)
    other = _scene(4)
    other.lanes.polyline_id = np.asarray(["L1"])
    assert not s.equals(other)


def test_synthetic_scene_is_valid_and_sized():
    s = make_synthetic_scene(num_agents=12, num_lanes=50, seed=3)
    s.validate(20, 30)
    assert len(s.agents) == 12 and len(s.lanes) == 50
    assert s.focal_index == 0 and s.av_index == 1


def test_from_polylines_rejects_attribute_lists_of_the_wrong_length():
    import numpy as np
    import pytest

    from fimp.data.scene import LaneSegments

    lines = [np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])]
    with pytest.raises(ValueError, match="turn_direction must have one value per polyline"):
        LaneSegments.from_polylines(lines, ["a", "b"], [False, True], None, [0])
    seg = LaneSegments.from_polylines(lines, ["a", "b"], [False, True], None, [0, 1])
    assert len(seg) == 3 and seg.turn_direction.tolist() == [0, 1, 1]
