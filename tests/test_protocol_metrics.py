"""ETH/UCY best-of-K (separate minima), collision, offroad and turning metrics; sampled constant
velocity; K = M keys in ``fimp eval`` (hand-computed values)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_train import make_cache

from fimp.baselines import constant_velocity, sampled_constant_velocity
from fimp.data.features import collate, scene_to_features
from fimp.data.scene import AgentTracks, LaneSegments, Scene
from fimp.metrics import (
    MetricAccumulator,
    ProtocolMetricAccumulator,
    agent_collisions,
    distance_to_segments,
    heading_change,
    metric_ks,
)


def _acc_update(acc, pred, prob, gt, focal=0, scored=None, predict=None, **kw):
    b, n = 1, pred.shape[0]
    scored = np.ones(n, bool) if scored is None else np.asarray(scored)
    predict = np.ones(n, bool) if predict is None else np.asarray(predict)
    acc.update(pred[None], None if prob is None else prob[None], gt[None], np.ones((b, n, gt.shape[1]), bool),
               np.array([focal]), scored[None], predict[None], **kw)


def test_metric_ks():
    assert metric_ks(6) == (1, 6) and metric_ks(20) == (1, 6, 20) and metric_ks(1) == (1, 6)


def test_separate_minima_differ_from_argoverse_minade():
    gt = np.array([[[1.0, 0.0], [2.0, 0.0]]])  # one agent, T = 2
    a = [[1.0, 0.0], [2.0, 3.0]]  # errors 0, 3: ADE 1.5, FDE 3
    b = [[1.0, 2.4], [2.0, 1.0]]  # errors 2.4, 1: ADE 1.7, FDE 1
    pred = np.array([[a, b]])  # [N=1, K=2, T=2, 2]
    prob = np.array([[0.5, 0.5]])
    p, m = ProtocolMetricAccumulator(ks=(2,)), MetricAccumulator(ks=(2,))
    _acc_update(p, pred, prob, gt)
    _acc_update(m, pred, prob, gt)
    pr, mr = p.compute(), m.compute()
    assert pr["all_sepminADE_2"] == pytest.approx(1.5) and pr["sepminADE_2"] == pytest.approx(1.5)
    assert mr["all_minADE_2"] == pytest.approx(1.7) and mr["all_minFDE_2"] == pytest.approx(1.0)


def test_collisions_in_the_most_probable_world():
    t = 3
    gt = np.zeros((3, t, 2))
    gt[1, :, 0] = 5.0  # far apart in the ground truth, except agent 2 at 0.15 m from agent 0 at step 1
    gt[2, :, 1] = 10.0
    gt[2, 1] = [0.15, 0.0]
    pred = np.zeros((3, 2, t, 2))  # K = 2 worlds
    pred[1, 0, :, 0] = 5.0  # world 0: apart
    pred[2, :, :, 1] = 10.0
    pred[1, 1, :, 0] = 0.19  # world 1: agent 1 at 0.19 m from agent 0 (a collision, strictly < 0.2)
    prob = np.array([[0.2, 0.8], [0.2, 0.8], [0.5, 0.5]])  # world 1 is the most probable
    acc = ProtocolMetricAccumulator(ks=(1,))
    _acc_update(acc, pred, prob, gt)
    r = acc.compute()
    assert r["collision_rate"] == pytest.approx(2 / 3) and r["collision_rate_scenes"] == 1.0
    assert r["gt_collision_rate"] == pytest.approx(2 / 3)
    # world 0 most probable: no collision; 0.2 m exactly is no collision either
    pred[1, 1, :, 0] = 0.2
    acc = ProtocolMetricAccumulator(ks=(1,))
    _acc_update(acc, pred, prob, gt)
    assert acc.compute()["collision_rate"] == 0.0
    # a scored agent colliding with an unscored (but predicted) one counts; the unscored one is not a subject
    pred[1, 1, :, 0] = 0.1
    acc = ProtocolMetricAccumulator(ks=(1,))
    _acc_update(acc, pred, prob, gt, scored=[True, False, True])
    assert acc.compute()["collision_rate"] == pytest.approx(1 / 2)


def test_agent_collisions_ignores_invalid_steps():
    xy = np.zeros((1, 2, 2, 2))
    xy[0, 1, 1] = [5.0, 0.0]
    steps = np.array([[[False, True], [True, True]]])  # agent 0 invalid at step 0, where both coincide
    both = np.ones((1, 2), bool)
    assert not agent_collisions(xy, steps, both, both).any()
    assert agent_collisions(xy, np.ones((1, 2, 2), bool), both, both).all()


def test_distance_to_segments_by_hand():
    start = np.array([[[0.0, 0.0], [100.0, 100.0]]])
    end = np.array([[[10.0, 0.0], [101.0, 100.0]]])
    pts = np.array([[[5.0, 2.0], [5.0, -3.0], [13.0, 4.0], [-1.0, 0.0]]])
    d = distance_to_segments(pts, start, end, np.array([[True, True]]))
    np.testing.assert_allclose(d, [[2.0, 3.0, 5.0, 1.0]])
    assert np.isinf(distance_to_segments(pts, start, end, np.array([[False, False]]))).all()


def test_offroad_rate_of_the_most_probable_endpoint():
    t = 2
    gt = np.zeros((2, t, 2))
    gt[0, -1] = [5.0, 1.0]  # on the road
    gt[1, -1] = [5.0, 4.0]  # off (4 m)
    pred = np.zeros((2, 2, t, 2))
    pred[0, 0, -1] = [5.0, 2.4]  # mode 0 on (2.4 m), mode 1 off
    pred[0, 1, -1] = [5.0, 9.0]
    pred[1, 0, -1] = [5.0, 0.0]
    pred[1, 1, -1] = [5.0, 2.6]  # agent 1's most probable mode: 2.6 m > 2.5 m, off
    prob = np.array([[0.6, 0.4], [0.3, 0.7]])
    lanes = {"lane_start": np.array([[[0.0, 0.0]]]), "lane_end": np.array([[[10.0, 0.0]]])}
    acc = ProtocolMetricAccumulator(ks=(1,))
    _acc_update(acc, pred, prob, gt, lane_mask=np.array([[True]]), **lanes)
    r = acc.compute()
    assert r["offroad_rate"] == pytest.approx(0.5) and r["gt_offroad_rate"] == pytest.approx(0.5)
    acc = ProtocolMetricAccumulator(ks=(1,))
    _acc_update(acc, pred, prob, gt, lane_mask=np.array([[False]]), **lanes)
    r = acc.compute()
    assert math.isnan(r["offroad_rate"]) and math.isnan(r["gt_offroad_rate"])  # not defined without lanes


def test_heading_change_and_turning_focal_metrics():
    t = 12
    fut = np.zeros((1, 3, t, 2))
    fut[0, 0, :, 0] = np.arange(1, t + 1)  # straight along the agent's heading
    fut[0, 1, :10, 0] = np.arange(1, 11)  # then turns left by 90 degrees for the last 2 steps
    fut[0, 1, 10:, 0] = 10.0
    fut[0, 1, 10:, 1] = [1.0, 2.0]
    # agent 2 stands still: no direction at the end
    hc = heading_change(fut, np.ones((1, 3, t), bool))
    assert hc[0, 0] == pytest.approx(0.0) and hc[0, 1] == pytest.approx(math.pi / 2) and math.isnan(hc[0, 2])
    pred = np.repeat(fut[0][:, None], 2, 1)
    pred[:, 0, -1, 0] += 3.0  # mode 0 misses by 3 m, mode 1 is exact
    acc = ProtocolMetricAccumulator(ks=(1, 2))
    prob = np.array([[0.9, 0.1]] * 3)
    _acc_update(acc, pred, prob, fut[0], focal=1, heading_change_rad=hc)
    r = acc.compute()
    assert r["num_turning"] == 1 and r["turning_minFDE_1"] == pytest.approx(3.0) and r["turning_minFDE_2"] == 0.0
    acc = ProtocolMetricAccumulator(ks=(1,))
    _acc_update(acc, pred, prob, fut[0], focal=0, heading_change_rad=hc)
    assert acc.compute()["num_turning"] == 0 and math.isnan(acc.compute()["turning_minFDE_1"])


def _walker_scene(n: int = 40) -> Scene:
    th, tf = 8, 12
    rng = np.random.default_rng(0)
    pos = np.zeros((n, th + tf, 2))
    v = rng.normal(size=(n, 2))
    pos[:] = rng.normal(size=(n, 1, 2)) * 20 + v[:, None] * 0.4 * np.arange(th + tf)[None, :, None]
    z = np.zeros(n, bool)
    agents = AgentTracks(
        track_id=np.array([str(i) for i in range(n)]), object_type=np.ones(n, np.int8), is_focal=np.eye(n, dtype=bool)[0],
        is_scored=np.ones(n, bool), is_av=z, position=pos, heading=np.zeros((n, th + tf), np.float32),
        heading_valid=np.zeros((n, th + tf), bool), valid=np.ones((n, th + tf), bool),
    )
    return Scene("w:0", "test", "none", 0.4, th, tf, agents, LaneSegments.empty()).validate()


def test_sampled_constant_velocity():
    batch = collate([scene_to_features(_walker_scene())])
    cv, _ = constant_velocity(batch)
    s, p = sampled_constant_velocity(batch, num_samples=20, seed=3)
    assert s.shape == (1, 40, 20, 12, 2) and torch.allclose(p, torch.full_like(p, 0.05))
    torch.testing.assert_close(s[:, :, 0], cv[:, :, 0])  # sample 0 is plain constant velocity
    torch.testing.assert_close(s.norm(dim=-1), cv.norm(dim=-1).expand(-1, -1, 20, -1))  # speeds unchanged
    ang = torch.atan2(s[..., -1, 1], s[..., -1, 0]) - torch.atan2(cv[..., -1, 1], cv[..., -1, 0])
    ang = torch.remainder(ang[:, :, 1:] + math.pi, 2 * math.pi) - math.pi
    assert 20 < math.degrees(float(ang.std())) < 30  # N(0, 25 deg)
    torch.testing.assert_close(sampled_constant_velocity(batch, 20, seed=3)[0], s)
    assert not torch.allclose(sampled_constant_velocity(batch, 20, seed=4)[0], s)


@pytest.mark.parametrize("modes,zones", [(6, 5), (20, 3)])
def test_eval_reports_k_equals_m(modes, zones, tmp_path):
    from fimp.evaluate import evaluate, markdown_table
    from fimp.model import FIMPConfig
    from fimp.predict import Predictor
    from fimp.train.module import FimpLightningModule

    cache = make_cache(tmp_path / "c", shards=1, per_shard=3, num_history=8, num_future=12) if zones == 3 else \
        make_cache(tmp_path / "c", shards=1, per_shard=3)
    kw = {"num_history": 8, "num_future": 12} if zones == 3 else {}
    cfg = FIMPConfig.preset("small", hidden=16, heads=2, encoder_layers=1, history_agent_layers=1, future_agent_layers=1,
                            temporal_layers=1, top_k=3, num_modes=modes, num_zones=zones, **kw).to_dict()
    torch.manual_seed(0)
    path = tmp_path / "m.ckpt"
    module = FimpLightningModule(cfg)
    torch.save({"fimp": module.checkpoint_meta(), "state_dict": module.state_dict()}, path)
    r = evaluate(Predictor.from_checkpoint(path), cache, batch_size=2, progress=False)
    f = r["models"]["fimp"]
    assert r["ks"] == list(metric_ks(modes)) and r["thresholds"]["collision_m"] == 0.2
    if modes == 20:
        assert set(r["models"]) == {"fimp", "constant_velocity", "constant_velocity_sampled"}
        for key in ("minADE_20", "minFDE_20", "all_minADE_20", "all_minFDE_20", "all_sepminADE_20"):
            assert f[key] is not None and f[key] > 0
        assert f["all_sepminADE_20"] <= f["all_minADE_20"] + 1e-9 and f["all_minFDE_20"] <= f["all_minFDE_6"] + 1e-9
        cv, cvs = r["models"]["constant_velocity"], r["models"]["constant_velocity_sampled"]
        assert cvs["all_minFDE_20"] <= cv["all_minFDE_20"] + 1e-9 and cvs["collision_rate"] == cv["collision_rate"]
        assert "best-of-20 ADE, separate minima" in markdown_table(r)
    else:
        assert set(r["models"]) == {"fimp", "constant_velocity"} and "minFDE_20" not in f
        assert f["minFDE_6"] is not None and f["offroad_rate"] is not None  # synthetic scenes have lanes
    for key in ("collision_rate", "gt_collision_rate", "num_turning"):
        assert key in f
