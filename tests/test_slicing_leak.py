"""The SUMO slicer must choose, order and frame a scene's agents from the history steps only.

Built on hand-made tracks (no SUMO needed): an agent that is far during the history and comes
near only in the future must not be in the scene (issue 12 item 9, generator version 3).
"""

from __future__ import annotations

import numpy as np

from fimp.data.scene import LaneSegments, ObjectType
from fimp.data.simtraffic.lanes import NetLanes
from fimp.data.simtraffic.simulate import Tracks
from fimp.data.simtraffic.slicing import SliceConfig, slice_scenes

TH, TF = 20, 30
CFG = SliceConfig(num_history=TH, num_future=TF, stride=50, radius=30.0, neighbour_radius=20.0, av_radius=20.0)


def _tracks() -> Tracks:
    s = TH + TF
    t = np.arange(s, dtype=np.float64)
    cur = TH - 1
    fx = 0.5 * t  # the focal drives east at 5 m/s; its current position is (9.5, 0)
    fpos = np.array([fx[cur], 0.0])
    pos = np.zeros((6, s, 2))
    pos[0] = np.stack([fx, np.zeros(s)], -1)
    pos[1] = fpos + [-10.0, 3.5]  # parked vehicle 10.6 m away: the neighbour and the AV
    # far (60 m) during the whole history, then 2 m per step towards the focal's position: 30 m after 15 steps
    k = np.clip(t - cur, 0, None)
    pos[2] = np.stack([np.full(s, fpos[0]), 60.0 - 2.0 * k], -1)
    # 25 m away during the history, then comes to 1 m in the future
    pos[3] = np.stack([np.full(s, fpos[0] - 25.0), np.zeros(s)], -1)
    pos[3, TH:, 0] = np.linspace(fpos[0] - 25.0, fpos[0] - 1.0, TF)
    # 10 m away during the history, then leaves to 29 m
    pos[4] = np.stack([np.full(s, fpos[0]), np.full(s, -10.0)], -1)
    pos[4, TH:, 1] = np.linspace(-10.0, -29.0, TF)
    # never within 30 m
    pos[5] = fpos + [0.0, 90.0]
    kinds = [ObjectType.VEHICLE, ObjectType.VEHICLE] + [ObjectType.CYCLIST] * 4
    return Tracks(
        ids=np.asarray(["focal", "av", "comes-later", "near-later", "near-now", "far"]),
        object_type=np.asarray([int(x) for x in kinds], np.int8),
        position=pos,
        heading=np.zeros((6, s), np.float32),
        speed=np.zeros((6, s), np.float32),
        valid=np.ones((6, s), bool),
        begin=0.0,
    )


def _lanes() -> NetLanes:
    return NetLanes(segments=LaneSegments.empty(), midpoints=np.zeros((0, 2)), passenger_lane_km=0.0,
                    junction_points=np.zeros((0, 2)))


def test_agent_that_comes_near_only_in_the_future_is_not_in_the_scene():
    scenes, _ = slice_scenes(_tracks(), _lanes(), CFG, np.random.default_rng(0), "leak", "test")
    assert len(scenes) == 1
    ids = list(scenes[0].agents.track_id)
    assert "comes-later" not in ids and "far" not in ids


def test_scene_agents_are_ordered_by_their_history_distance_only():
    (scene,), _ = slice_scenes(_tracks(), _lanes(), CFG, np.random.default_rng(0), "leak", "test")
    a = scene.agents
    # focal, AV, then nearest-in-history first: "near-now" (10 m) before "near-later" (25 m, 1 m in the future)
    assert list(a.track_id) == ["focal", "av", "near-now", "near-later"]
    assert a.is_focal[0] and a.is_av[1] and a.is_av.sum() == 1


def test_av_needs_a_fully_observed_history_not_a_future():
    tr = _tracks()
    tr.valid[1, TH + 5:] = False  # the AV candidate leaves after the current step: still a valid AV
    (scene,), _ = slice_scenes(tr, _lanes(), CFG, np.random.default_rng(0), "leak", "test")
    assert scene.agents.track_id[scene.av_index] == "av"
    assert not scene.agents.is_scored[scene.av_index]
