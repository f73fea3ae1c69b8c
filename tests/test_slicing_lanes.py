"""The SUMO slicer's lane set must cover where the scene's agents can go, from the history only.

Generator version 4: besides the lanes around the focal, a scene keeps the lanes within each
agent's reach (current speed x horizon + a T^2 / 2 + margin). Before, the true endpoints of
agents near the scene's edge lay beyond every lane of the scene (16% of the scored agents of the
AV2-horizon bench data), which made the offroad metric of the ground truth itself 0.16.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fimp.data.scene import LaneSegments, LaneType, ObjectType, TurnDirection
from fimp.data.simtraffic.lanes import NetLanes
from fimp.data.simtraffic.simulate import DT, Tracks
from fimp.data.simtraffic.slicing import SliceConfig, agent_reach, slice_scenes
from fimp.metrics import distance_to_segments

TH, TF = 20, 30
CFG = SliceConfig(num_history=TH, num_future=TF, stride=50, radius=30.0, neighbour_radius=20.0, av_radius=20.0)
SPEED = 10.0  # m/s of the agent that drives out of the focal's radius


def _road() -> NetLanes:
    """One straight eastbound lane from x = -100 to 400 m in 5 m segments, and a side road at x = 300."""
    xs = np.arange(-100.0, 400.0, 5.0)
    start = np.stack([xs, np.zeros_like(xs)], -1)
    end = start + [5.0, 0.0]
    ys = np.arange(5.0, 200.0, 5.0)
    s2 = np.stack([np.full_like(ys, 300.0), ys], -1)
    start, end = np.concatenate([start, s2]), np.concatenate([end, s2 + [0.0, 5.0]])
    n = len(start)
    seg = LaneSegments(start=start, end=end, is_intersection=np.zeros(n, bool),
                       has_traffic_control=np.zeros(n, bool),
                       turn_direction=np.full(n, int(TurnDirection.NONE), np.int8),
                       lane_type=np.full(n, int(LaneType.VEHICLE), np.int8),
                       polyline_index=np.zeros(n, np.int32), polyline_id=np.asarray(["road"]))
    return NetLanes(segments=seg, midpoints=0.5 * (start + end), passenger_lane_km=0.5,
                    junction_points=np.zeros((0, 2)))


def _tracks() -> Tracks:
    s = TH + TF
    t = np.arange(s, dtype=np.float64)
    pos = np.zeros((3, s, 2))
    speed = np.zeros((3, s), np.float32)
    pos[0, :, 0] = 0.5 * t  # the focal drives east at 5 m/s (current position x = 9.5)
    speed[0] = 5.0
    pos[1, :, 0] = 0.5 * t - 10.0  # the AV follows 10 m behind
    speed[1] = 5.0
    # 25 m ahead of the focal now, driving east at 10 m/s: 30 m further at the end, beyond the 30 m radius
    pos[2, :, 0] = 9.5 + 25.0 + SPEED * DT * (t - (TH - 1))
    speed[2] = SPEED
    return Tracks(ids=np.asarray(["focal", "av", "leaver"]),
                  object_type=np.full(3, int(ObjectType.VEHICLE), np.int8), position=pos,
                  heading=np.zeros((3, s), np.float32), speed=speed, valid=np.ones((3, s), bool), begin=0.0)


def _scene(tracks: Tracks, cfg: SliceConfig = CFG):
    scenes, _ = slice_scenes(tracks, _road(), cfg, np.random.default_rng(0), "lanes", "test")
    assert len(scenes) == 1
    return scenes[0]


def _endpoint_distance(scene) -> np.ndarray:
    a = scene.agents
    end = a.position[:, -1][None]
    ln = scene.lanes
    return distance_to_segments(end, ln.start[None], ln.end[None], np.ones((1, len(ln.start)), bool))[0]


def test_agent_reach_formula():
    np.testing.assert_allclose(agent_reach(np.array([0.0, 10.0]), 3.0, 2.0, 10.0), [19.0, 49.0])


def test_every_scored_agents_true_endpoint_lies_on_a_kept_lane():
    scene = _scene(_tracks())
    a = scene.agents
    assert list(a.track_id) == ["focal", "av", "leaver"] and a.is_scored.all()
    d = _endpoint_distance(scene)
    assert (d <= 2.5).all(), d
    # the leaver ends 55 m from the focal's current position: covered only by its own reach
    mids = 0.5 * (scene.lanes.start + scene.lanes.end)
    assert mids[:, 0].max() >= a.position[2, -1, 0]
    # the leaver's reach: 10 m/s x 3 s + 2 x 9 / 2 + 10 = 49 m around x = 34.5 (midpoints up to 82.5)
    np.testing.assert_allclose(mids[:, 0].max(), 82.5)
    # the AV's reach: 5 x 3 + 9 + 10 = 34 m around x = -0.5 (midpoints from -32.5)
    assert mids[:, 0].min() == pytest.approx(-32.5)
    assert (mids[:, 1] == 0.0).all()  # the side road at x = 300 is out of everyone's reach


def test_without_reach_the_old_lane_set_leaves_the_endpoint_off_the_map():
    scene = _scene(_tracks(), dataclasses.replace(CFG, lane_reach=False))
    mids = 0.5 * (scene.lanes.start + scene.lanes.end)
    assert np.abs(mids[:, 0] - 9.5).max() <= 30.0
    assert _endpoint_distance(scene)[2] > 2.5  # the generator-version-3 behaviour the metric suffered from


def test_lane_set_does_not_depend_on_the_future():
    base = _scene(_tracks())
    tr = _tracks()
    # the leaver turns around after the current step, and drives away far faster than it could
    tr.position[2, TH:, 0] = tr.position[2, TH - 1, 0] - np.linspace(0.5, 15.0, TF)
    tr.speed[2, TH:] = 30.0
    other = _scene(tr)
    np.testing.assert_array_equal(base.lanes.start, other.lanes.start)
    np.testing.assert_array_equal(base.lanes.end, other.lanes.end)


def test_reach_grows_with_the_current_speed():
    slow = _tracks()
    slow.speed[2] = 0.0
    mids = 0.5 * (_scene(slow).lanes.start + _scene(slow).lanes.end)
    # 0 m/s: 9 + 10 = 19 m around x = 34.5
    np.testing.assert_allclose(mids[:, 0].max(), 52.5)
