"""Scene -> model inputs: frame conventions, heading estimation, SE(2) invariance, masks, collation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fimp.data.features import LANE_ATTR_CARDINALITY, collate, scene_to_features
from fimp.data.geometry import agent_neighbours, lane_neighbours, lanes_in_agent_frames, lanes_within, relative_poses
from fimp.data.scene import AgentTracks, LaneSegments, ObjectType, Scene
from fimp.data.synthetic import make_synthetic_scene

TH, TF, DT = 6, 5, 0.1


def _make(tracks: list[np.ndarray], valid: list[np.ndarray] | None = None, headings=None, lanes=None,
          av: int | None = None, scene_id: str = "feat") -> Scene:  # fmt: skip
    """A scene from world-frame tracks [TH+TF, 2]; agent 0 is focal (and scored)."""
    n = len(tracks)
    steps = TH + TF
    pos = np.stack(tracks).astype(np.float64)
    v = np.ones((n, steps), bool) if valid is None else np.stack(valid)
    pos[~v] = 0.0
    focal = np.zeros(n, bool)
    focal[0] = True
    is_av = np.zeros(n, bool)
    if av is not None:
        is_av[av] = True
    hv = np.zeros((n, steps), bool) if headings is None else v.copy()
    head = np.zeros((n, steps), np.float32) if headings is None else np.stack(headings).astype(np.float32)
    agents = AgentTracks(
        track_id=np.asarray([f"a{i}" for i in range(n)]),
        object_type=np.full(n, ObjectType.VEHICLE, np.int8),
        is_focal=focal,
        is_scored=focal.copy(),
        is_av=is_av,
        position=pos,
        heading=np.where(hv, head, 0.0).astype(np.float32),
        heading_valid=hv,
        valid=v,
    )
    return Scene(scene_id, "test", "c", DT, TH, TF, agents, lanes or LaneSegments.empty()).validate()


def _line(start, velocity, steps: int = TH + TF) -> np.ndarray:
    """Constant-velocity track; step TH-1 (the current step) sits at ``start``."""
    k = np.arange(steps) - (TH - 1)
    return np.asarray(start, float) + k[:, None] * np.asarray(velocity, float) * DT


@pytest.mark.parametrize("with_heading", [False, True])
@pytest.mark.parametrize("yaw", [0.0, np.pi / 2, 2.5])
def test_straight_driver_gets_unit_displacements_in_its_frame(with_heading: bool, yaw: float):
    vel = 10.0 * np.array([np.cos(yaw), np.sin(yaw)])  # 10 m/s = 1 m per 0.1 s step
    tracks = [_line([100.0, -50.0], vel), _line([130.0, -40.0], [0.0, -5.0])]
    heads = [np.full(TH + TF, yaw), np.full(TH + TF, -np.pi / 2)] if with_heading else None
    f = scene_to_features(_make(tracks, headings=heads))
    np.testing.assert_allclose(f.hist_disp[0, 1:], np.tile([1.0, 0.0], (TH - 1, 1)), atol=1e-5)
    np.testing.assert_allclose(f.hist_disp[0, 0], [0.0, 0.0])  # no step before the first
    assert not f.hist_mask[0, 0] and f.hist_mask[0, 1:].all()
    k = np.arange(1, TF + 1)
    np.testing.assert_allclose(f.fut[0], np.stack([k, np.zeros(TF)], -1), atol=1e-4)
    # the scene frame is the focal's (no AV): the focal sits at the origin facing +x
    np.testing.assert_allclose(f.pos[0], [0.0, 0.0], atol=1e-6)
    assert f.heading[0] == pytest.approx(0.0, abs=1e-6)
    assert f.origin == pytest.approx([100.0, -50.0]) and f.rotation == pytest.approx(np.arctan2(vel[1], vel[0]))
    # agent 1 drives at 5 m/s towards -y in the world: 0.5 m per step along its own x
    np.testing.assert_allclose(f.hist_disp[1, 1:], np.tile([0.5, 0.0], (TH - 1, 1)), atol=1e-5)
    assert f.ref_index == 0 and f.av_index == -1 and f.focal_index == 0


def test_heading_from_the_most_recent_displacement_over_half_a_metre():
    # drives north for a while, then creeps east 0.2 m per step: east is the latest motion
    steps = TH + TF
    p = np.zeros((steps, 2))
    for t in range(1, steps):
        p[t] = p[t - 1] + ([0.0, 2.0] if t < 2 else [0.2, 0.0])
    # the displacement 0 -> 1 is north, but every later point lies east: > 0.5 m reached going back
    p = p - p[TH - 1]
    f = scene_to_features(_make([_line([0, 0], [10, 0]), p]))
    # agent 1's frame x-axis is east (= focal's x-axis): scene heading 0
    assert f.heading[1] == pytest.approx(0.0, abs=1e-6)
    # only 0.2 m per step: displacements just above the threshold are far back, so heading is east
    np.testing.assert_allclose(f.hist_disp[1, 2:], np.tile([0.2, 0.0], (TH - 2, 1)), atol=1e-5)


def test_stationary_agent_with_jitter_faces_its_lane_or_heading_zero():
    rng = np.random.default_rng(0)
    steps = TH + TF
    parked = np.array([20.0, 10.0]) + rng.normal(0.0, 0.05, size=(steps, 2))  # GPS jitter only
    far = np.array([-40.0, 35.0]) + rng.normal(0.0, 0.05, size=(steps, 2))
    lane_yaw = 0.6
    d = np.array([np.cos(lane_yaw), np.sin(lane_yaw)])
    side = 1.5 * np.array([-d[1], d[0]])  # the lane passes 1.5 m beside the car
    lane = [np.array([20.0, 10.0]) - 5 * d + side, np.array([20.0, 10.0]) + 5 * d + side]
    lanes = LaneSegments.from_polylines([np.stack(lane)], ["l"], [False])
    focal_yaw = 0.3
    focal = _line([0.0, 0.0], 10 * np.array([np.cos(focal_yaw), np.sin(focal_yaw)]))
    f = scene_to_features(_make([focal, parked, far], lanes=lanes))
    # parked car within 3 m of the lane faces along it (world yaw 0.6 -> scene yaw 0.3)
    assert f.heading[1] == pytest.approx(lane_yaw - focal_yaw, abs=1e-5)
    # no lane nearby: heading 0 in the scene frame (documented)
    assert f.heading[2] == pytest.approx(0.0, abs=1e-6)
    # the jitter stays small in the agent frame, and is not turned into a heading
    assert np.abs(f.hist_disp[1]).max() < 0.5


@pytest.mark.parametrize("with_heading", [False, True])
def test_features_are_se2_invariant(with_heading: bool):
    scene = make_synthetic_scene(num_agents=12, num_lanes=60, num_history=TH, num_future=TF, seed=4,
                                 with_heading=with_heading, partial_fraction=0.4)  # fmt: skip
    theta, shift = 2.1, np.array([4321.0, -2718.0])  # far from the origin, like AV1 city coordinates
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    moved = make_synthetic_scene(num_agents=12, num_lanes=60, num_history=TH, num_future=TF, seed=4,
                                 with_heading=with_heading, partial_fraction=0.4)  # fmt: skip
    a = moved.agents
    a.position = np.where(a.valid[..., None], a.position @ rot.T + shift, 0.0)
    a.heading = (a.heading + theta).astype(np.float32)
    moved.lanes.start = moved.lanes.start @ rot.T + shift
    moved.lanes.end = moved.lanes.end @ rot.T + shift
    f0, f1 = scene_to_features(scene), scene_to_features(moved)
    for name in ("hist_disp", "fut", "pos", "hist_pos", "lane_start", "lane_end"):
        np.testing.assert_allclose(getattr(f1, name), getattr(f0, name), atol=1e-4, err_msg=name)
    dh = (f1.heading - f0.heading + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(dh, 0.0, atol=1e-4)
    for name in ("hist_mask", "fut_mask", "predict_mask", "scored_mask", "lane_attr"):
        np.testing.assert_array_equal(getattr(f1, name), getattr(f0, name), err_msg=name)
    np.testing.assert_allclose(f1.origin, rot @ f0.origin + shift, atol=1e-6)
    assert (f1.rotation - f0.rotation - theta + np.pi) % (2 * np.pi) - np.pi == pytest.approx(0.0, abs=1e-6)
    # and the way back to the world follows the moved world
    b0, b1 = collate([f0]), collate([f1])
    w0, w1 = b0.agent_to_world(b0.fut), b1.agent_to_world(b1.fut)
    m = b0.fut_mask
    np.testing.assert_allclose(w1[m].numpy(), w0[m].numpy() @ rot.T + shift, atol=1e-4)


def test_context_agents_future_only_tracks_and_masks():
    steps = TH + TF
    full = np.ones(steps, bool)
    left = full.copy()
    left[TH - 2 :] = False  # last seen at step TH-3: context with its last observed pose
    short = full.copy()
    short[: TH - 1] = False  # only the current step: context
    future_only = np.zeros(steps, bool)
    future_only[TH:] = True
    holes = full.copy()
    holes[[1, 3]] = False  # history holes
    holes[TH + 2] = False  # future hole
    tracks = [_line([0, 0], [10, 0]), _line([5, 5], [10, 0]), _line([9, 9], [0, 10]),
              _line([-5, 3], [10, 0]), _line([3, -8], [5, 0])]  # fmt: skip
    scene = _make(tracks, valid=[full, left, short, future_only, holes])
    f = scene_to_features(scene)
    assert list(f.track_id) == ["a0", "a1", "a2", "a4"]  # the future-only track is dropped
    np.testing.assert_array_equal(f.predict_mask, [True, False, False, True])
    np.testing.assert_array_equal(f.scored_mask, [True, False, False, False])
    # a1's pose is its last observed one (step TH-3, i.e. 2 steps = 2 m behind (5, 5))
    np.testing.assert_allclose(f.pos[1], [5.0 - 2.0, 5.0], atol=1e-5)
    assert not f.fut_mask[1].any() and not f.fut_mask[2].any()
    # hist_mask needs both t-1 and t observed
    np.testing.assert_array_equal(f.hist_mask[3], [False, False, False, False, False, True])
    np.testing.assert_array_equal(f.hist_pos_mask[3], holes[:TH])
    np.testing.assert_array_equal(f.fut_mask[3], holes[TH:])
    # padded / invalid values are exactly zero
    assert (f.hist_disp[~f.hist_mask] == 0).all() and (f.fut[~f.fut_mask] == 0).all()
    assert (f.hist_pos[~f.hist_pos_mask] == 0).all()
    np.testing.assert_allclose(f.hist_disp[3, 5], [0.5, 0.0], atol=1e-5)


def test_reference_frame_is_the_av_when_observed():
    tracks = [_line([0, 0], [10, 0]), _line([10, 20], [0, 10])]
    f = scene_to_features(_make(tracks, av=1))
    assert f.ref_index == 1 and f.av_index == 1
    np.testing.assert_allclose(f.pos[1], [0, 0], atol=1e-6)
    # the focal at world (0, 0) seen from the AV at (10, 20) facing north
    np.testing.assert_allclose(f.pos[0], [-20.0, 10.0], atol=1e-5)
    assert f.heading[0] == pytest.approx(-np.pi / 2, abs=1e-5)
    # an AV not observed at the current step is not the reference
    v_av = np.ones(TH + TF, bool)
    v_av[TH - 1] = False
    g = scene_to_features(_make(tracks, valid=[np.ones(TH + TF, bool), v_av], av=1))
    assert g.ref_index == 0 and g.av_index == -1


def _scenes():
    return [
        make_synthetic_scene(num_agents=n, num_lanes=nl, num_history=TH, num_future=TF, seed=s, origin=(2500.0, -1300.0))
        for n, nl, s in ((5, 20, 0), (9, 35, 1), (3, 0, 2))
    ]


def test_collate_pads_with_masks():
    feats = [scene_to_features(s) for s in _scenes()]
    b = collate(feats)
    assert b.num_scenes == 3 and b.num_history == TH and b.num_future == TF
    assert b.agent_mask.shape == (3, 9) and b.lane_mask.shape == (3, 35)
    np.testing.assert_array_equal(b.agent_mask.sum(1).numpy(), [len(f.track_id) for f in feats])
    np.testing.assert_array_equal(b.lane_mask.sum(1).numpy(), [20, 35, 0])
    for k, f in enumerate(feats):
        n, nl = len(f.track_id), len(f.lane_start)
        np.testing.assert_array_equal(b.hist_disp[k, :n].numpy(), f.hist_disp)
        np.testing.assert_array_equal(b.fut[k, :n].numpy(), f.fut)
        np.testing.assert_array_equal(b.lane_start[k, :nl].numpy(), f.lane_start)
        np.testing.assert_array_equal(b.lane_attr[k, :nl].numpy(), f.lane_attr)
        assert b.track_id[k] == list(f.track_id)
        # padding is zero and masked everywhere
        for name in ("hist_disp", "fut", "pos", "heading", "hist_pos"):
            assert (getattr(b, name)[k, n:] == 0).all(), name
        for name in ("hist_mask", "fut_mask", "predict_mask", "scored_mask", "hist_pos_mask"):
            assert not getattr(b, name)[k, n:].any(), name
        assert (b.lane_start[k, nl:] == 0).all() and (b.lane_attr[k, nl:] == 0).all()
    assert b.hist_disp.dtype == torch.float32 and b.origin.dtype == torch.float64
    assert b.agent_type.dtype == torch.long and b.lane_attr.dtype == torch.long
    for col, card in enumerate(LANE_ATTR_CARDINALITY):
        assert int(b.lane_attr[..., col].max()) < card
    assert b.to("cpu").hist_disp is not None


def test_agent_to_world_inverts_the_transform():
    scenes = _scenes()
    b = collate([scene_to_features(s) for s in scenes])
    fut_w = b.agent_to_world(b.fut)
    hist_w = b.scene_to_world(b.hist_pos)
    assert fut_w.dtype == torch.float64
    for k, s in enumerate(scenes):
        keep = np.flatnonzero(s.agents.valid[:, :TH].any(1))
        world = s.agents.position[keep]
        n = len(keep)
        m = b.fut_mask[k, :n].numpy()
        err = np.linalg.norm(fut_w[k, :n].numpy()[m] - world[:, TH:][m], axis=-1)
        assert err.max() < 1e-4
        hm = b.hist_pos_mask[k, :n].numpy()
        assert np.linalg.norm(hist_w[k, :n].numpy()[hm] - world[:, :TH][hm], axis=-1).max() < 1e-4
    # extra dims (modes) broadcast: [B, N, M, T, 2]
    multi = b.agent_to_world(b.fut[:, :, None].expand(-1, -1, 3, -1, -1))
    np.testing.assert_allclose(multi[:, :, 2].numpy(), fut_w.numpy())
    # the local origin maps to the agent's current world position
    origin_w = b.agent_to_world(torch.zeros(3, b.agent_mask.shape[1], 2))
    s0 = scenes[0]
    np.testing.assert_allclose(origin_w[0, 0].numpy(), s0.agents.position[0, TH - 1], atol=1e-4)


def test_collate_refuses_mixed_horizons_and_empty_lists():
    a = scene_to_features(make_synthetic_scene(num_agents=3, num_lanes=5, num_history=TH, num_future=TF))
    b = scene_to_features(make_synthetic_scene(num_agents=3, num_lanes=5, num_history=TH, num_future=TF + 1))
    with pytest.raises(ValueError, match="different horizons"):
        collate([a, b])
    with pytest.raises(ValueError, match="at least one"):
        collate([])


def test_geometry_helpers_are_relative_and_respect_masks():
    b = collate([scene_to_features(s) for s in _scenes()])
    p, th = relative_poses(b.pos, b.heading)
    # p_ij is j's position in frame i: rotating it back and adding pos_i gives pos_j
    c, s = torch.cos(b.heading)[:, :, None], torch.sin(b.heading)[:, :, None]
    back = torch.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1) + b.pos[:, :, None]
    torch.testing.assert_close(back, b.pos[:, None].expand_as(back), atol=1e-4, rtol=0)
    assert (th.abs() <= np.pi + 1e-6).all()
    nb = agent_neighbours(b.pos, b.agent_mask, 1e9)
    assert not nb.diagonal(dim1=1, dim2=2).any()
    np.testing.assert_array_equal(nb.sum(-1)[0].numpy(), [4] * 5 + [0] * 4)
    start, vec = lanes_in_agent_frames(b.pos, b.heading, b.lane_start, b.lane_end)
    ln = lane_neighbours(start, vec, b.agent_mask, b.lane_mask, 1e9)
    assert not ln[2].any() and not ln[0, :, 20:].any() and ln[0, :5, :20].all()


def test_lanes_within_scene_frame_equals_the_agent_frame_rule():
    # random segments (some of length 0) around random agent poses: the scene-frame test the model
    # uses must select exactly the lanes of the agent-frame rule, for a plain and a shifted disc
    g = torch.Generator().manual_seed(3)
    pos, heading = torch.rand(2, 7, 2, generator=g) * 80 - 40, torch.rand(2, 7, generator=g) * 6.3 - 3.15
    ls = torch.rand(2, 300, 2, generator=g) * 120 - 60
    le = ls + torch.randn(2, 300, 2, generator=g) * 4
    le[:, :10] = ls[:, :10]
    start, vec = lanes_in_agent_frames(pos, heading, ls, le)
    ones, all_lanes = torch.ones(2, 7, dtype=torch.bool), torch.ones(2, 300, dtype=torch.bool)
    for radius, shift in ((20.0, 0.0), (30.0, 20.0), (5.0, -7.5)):
        want = lane_neighbours(start, vec, ones, all_lanes, radius, shift)
        centre = pos + shift * torch.stack([torch.cos(heading), torch.sin(heading)], -1)
        got = lanes_within(centre, ls, le, radius)
        assert 0 < int(want.sum()) < want.numel()
        assert torch.equal(got, want), (radius, shift, int((got != want).sum()))


def test_lane_key_sets_are_each_agents_region_lanes_in_index_order():
    from fimp.model import FIMP, FIMPConfig

    b = collate([scene_to_features(make_synthetic_scene(num_agents=n, num_lanes=nl, seed=s))
                 for n, nl, s in ((6, 80, 0), (3, 40, 1))])
    model = FIMP(FIMPConfig.preset("small", hidden=16, heads=2, lane_radius=15.0, future_lane_radius=20.0,
                                   future_lane_shift=10.0))
    bi, hist, fut, union = model.lanes.regions(b)
    g = model.lanes.gather(b)
    counts = union.sum(-1)
    assert g.k == int(counts.max()) and int(counts.min()) < g.k  # some agent's key set is padded
    index, valid = g.layout(g.lane), g.layout(g.union)
    for a in range(union.shape[0]):
        lanes = torch.nonzero(union[a]).flatten()
        assert torch.equal(index[a, : len(lanes)], lanes) and valid[a, : len(lanes)].all() and not valid[a, len(lanes):].any()
        torch.testing.assert_close(g.layout(g.history)[a, : len(lanes)], hist[a, lanes])
        torch.testing.assert_close(g.layout(g.future)[a, : len(lanes)], fut[a, lanes])
    lanes_set = model.lanes(b)
    assert lanes_set.keys.shape[:2] == (union.shape[0], g.k) and (lanes_set.keys[~valid] == 0).all()


def test_real_av2_scene_frames_and_inverse():
    root = Path(__file__).resolve().parents[2] / "shared" / "data" / "argoverse2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    if not root.is_dir():
        pytest.skip(f"real AV2 sample scenario not found at {root}")
    from fimp.data.argoverse2 import load_scenario

    scene = load_scenario(root)
    f = scene_to_features(scene)
    assert f.av_index >= 0 and f.ref_index == f.av_index  # AV2 always has the AV: it is the reference
    # with the dataset's headings, moving agents move along their own +x axis
    moving = f.hist_mask & (np.linalg.norm(f.hist_disp, axis=-1) > 0.3)
    d = f.hist_disp[moving]
    assert (d[:, 0] > 0).mean() > 0.9 and np.median(np.abs(d[:, 1]) / np.abs(d[:, 0])) < 0.1
    b = collate([f])
    keep = np.flatnonzero(scene.agents.valid[:, : scene.num_history].any(1))
    world = scene.agents.position[keep][:, scene.num_history :]
    m = b.fut_mask[0].numpy()
    assert m.sum() > 100
    assert np.abs(b.agent_to_world(b.fut)[0].numpy()[m] - world[m]).max() < 1e-4
