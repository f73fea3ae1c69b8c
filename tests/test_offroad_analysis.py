"""fimp.analysis.offroad and benchmarks/offroad.py: hand-placed endpoints land in the right bins, the
records agree with the metric's offroad_rate, distances do not depend on the world frame, scenes
without lanes are left out as the metric leaves them out, and the benchmark runs end to end."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_checkpoint import tiny_model, write_checkpoint

from fimp.analysis.offroad import concat_records, offroad_records, summarise_offroad
from fimp.data.features import collate, scene_to_features
from fimp.data.scene import AgentTracks, LaneSegments, Scene
from fimp.data.synthetic import make_synthetic_scene
from fimp.metrics import ProtocolMetricAccumulator

TH, TF = 20, 30
REPO = Path(__file__).resolve().parents[1]


def _cross_scene(theta: float = 0.0, offset=(0.0, 0.0), lanes: bool = True, sid: str = "cross") -> Scene:
    """Lane 1 along x (y = 0, x in [-100, 100]); lane 2 along y at x = 50, an intersection lane.

    Agent a (focal, AV) drives lane 1 at 10 m/s from the origin; agent b (scored) drives lane 2
    north at 5 m/s from (50, -30). Everything rotated by ``theta`` and shifted by ``offset``.
    """
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])

    def w(xy: np.ndarray) -> np.ndarray:
        return xy @ rot.T + np.asarray(offset)

    t = np.arange(TH + TF) - (TH - 1)
    pos = np.zeros((2, TH + TF, 2))
    pos[0] = np.stack([1.0 * t, np.zeros_like(t, dtype=float)], -1)
    pos[1] = np.stack([np.full(t.shape, 50.0), -30.0 + 0.5 * t], -1)
    heading = np.stack([np.full(TH + TF, theta), np.full(TH + TF, theta + math.pi / 2)]).astype(np.float32)
    agents = AgentTracks(
        track_id=np.array(["a", "b"]), object_type=np.zeros(2, np.int8), is_focal=np.array([True, False]),
        is_scored=np.array([True, True]), is_av=np.array([True, False]), position=w(pos), heading=heading,
        heading_valid=np.ones((2, TH + TF), bool), valid=np.ones((2, TH + TF), bool),
    )
    ticks = np.arange(-100.0, 100.1, 10.0)
    polys = [w(np.stack([ticks, np.zeros_like(ticks)], -1)), w(np.stack([np.full_like(ticks, 50.0), ticks], -1))]
    segs = LaneSegments.from_polylines(polys, ["l1", "l2"], [False, True]) if lanes else LaneSegments.empty()
    return Scene(sid, "test", "none", 0.1, TH, TF, agents, segs).validate()


def _lines(ends: list[list[tuple[float, float]]]) -> torch.Tensor:
    """Agent-frame straight-line predictions [1, N, M, T, 2] from the origin to each given endpoint."""
    frac = torch.arange(1, TF + 1, dtype=torch.float32) / TF
    e = torch.tensor(ends, dtype=torch.float32)  # [N, M, 2]
    return (e[:, :, None, :] * frac[None, None, :, None])[None]


# a: top mode 30 m ahead on its lane; b: top mode 20 m ahead and 7 m to its left, mode 2 on its lane
ENDS = [[(30.0, 0.0), (25.0, 0.0), (35.0, 40.0)], [(20.0, 7.0), (20.0, 0.0), (20.0, -40.0)]]
PROB = torch.tensor([[[0.6, 0.3, 0.1], [0.5, 0.3, 0.2]]])


def test_on_lane_and_seven_metres_aside():
    batch = collate([scene_to_features(_cross_scene())])
    r = offroad_records(batch, _lines(ENDS), PROB)
    assert list(r.track_id) == ["a", "b"] and list(r.focal) == [True, False]
    assert r.pred_dist[0] == pytest.approx(0.0, abs=1e-4) and not r.offroad[0]
    assert r.pred_dist[1] == pytest.approx(7.0, abs=1e-4) and r.offroad[1]
    np.testing.assert_allclose(r.gt_dist, 0.0, atol=1e-4)
    assert not r.gt_offroad.any()
    # errors at the last true step: a's truth is 30 m ahead, b's 15 m ahead
    np.testing.assert_allclose(r.top_fde, [0.0, math.hypot(5.0, 7.0)], atol=1e-4)
    np.testing.assert_allclose(r.min_fde, [0.0, 5.0], atol=1e-4)
    np.testing.assert_allclose(r.speed, [10.0, 5.0], atol=1e-3)
    np.testing.assert_allclose(r.pred_travel, [30.0, math.hypot(20.0, 7.0)], atol=1e-4)
    np.testing.assert_allclose(r.gt_travel, [30.0, 15.0], atol=1e-4)
    np.testing.assert_allclose(r.heading_change, 0.0, atol=1e-4)
    # b's endpoint (43, -10) lies in the gap between the two lanes, nearest to the intersection lane
    assert not r.beyond_map.any() and not r.outside_lane_hull.any()
    assert list(r.nearest_is_intersection) == [False, True]

    s = summarise_offroad(r)
    assert s["num_agents"] == 2 and s["num_offroad"] == 1 and s["offroad_rate"] == 0.5 and s["gt_offroad_rate"] == 0
    d = s["bins"]["distance"]
    assert d["5-10"]["offroad"] == 1 and sum(v["offroad"] for v in d.values()) == 1
    assert s["bins"]["where"]["between lanes"]["offroad"] == 1
    assert s["bins"]["focal"]["other"] == {"agents": 1, "agents_share": 0.5, "offroad": 1, "offroad_share": 1.0,
                                           "rate": 1.0, "gt_rate": 0.0}
    assert s["bins"]["focal"]["focal"]["rate"] == 0.0
    assert s["bins"]["speed"]["1-5"]["agents"] == 0 and s["bins"]["speed"]["5-10"]["rate"] == 1.0
    assert s["bins"]["speed"][">15"]["agents"] == 0 and "unknown" not in s["bins"]["speed"]
    assert s["bins"]["travel"]["overshoot (> +20%)"]["offroad"] == 1  # 21.2 m against 15 m
    assert s["bins"]["travel"]["about right"]["agents"] == 1
    assert s["bins"]["turning"]["straight"]["agents"] == 2
    assert s["bins"]["nearest_lane"]["intersection"]["offroad_share"] == 1.0


def test_another_mode_on_the_map_and_its_probability():
    batch = collate([scene_to_features(_cross_scene())])
    r = offroad_records(batch, _lines(ENDS), PROB)
    assert r.any_mode_on_map.all()
    np.testing.assert_allclose(r.on_map_prob, [0.9, 0.3], atol=1e-6)  # a: modes 1-2 on lane 1; b: mode 2 only
    ends = [ENDS[0], [(20.0, 7.0), (20.0, 9.0), (20.0, -40.0)]]
    r2 = offroad_records(batch, _lines(ends), PROB)
    assert not r2.any_mode_on_map[1] and r2.on_map_prob[1] == 0.0
    s = summarise_offroad(r2)
    assert s["another_mode_on_map_share"] == 0.0 and s["bins"]["another_mode"]["no mode on the map"]["offroad"] == 1
    assert summarise_offroad(r)["another_mode_on_map_share"] == 1.0
    # the middle bin holds only offroad agents (their top mode is off, so the on-map mode is another one)
    mid = s["bins"]["another_mode"]["top mode off, another mode on the map"]
    assert mid["agents"] == mid["offroad"] == int((r2.offroad & r2.any_mode_on_map).sum())
    assert s["bins"]["another_mode"]["top mode on the map"]["offroad"] == 0


def test_past_the_map_edge_and_beyond_the_map():
    batch = collate([scene_to_features(_cross_scene())])
    # a: 110 m ahead, 10 m past the end of lane 1; b: 60 m behind and 45 m to its right, at (95, -90),
    # 45 m from lane 2 and far from lane 1
    ends = [[(110.0, 0.0), (0.0, 0.0), (0.0, 0.0)], [(-60.0, -45.0), (0.0, 0.0), (0.0, 0.0)]]
    r = offroad_records(batch, _lines(ends), PROB)
    np.testing.assert_allclose(r.pred_dist, [10.0, 45.0], atol=1e-4)
    assert list(r.outside_lane_hull) == [True, True] and list(r.beyond_map) == [False, True]
    s = summarise_offroad(r)
    assert s["bins"]["where"]["past the map edge"]["offroad"] == 1
    assert s["bins"]["where"]["beyond the map (> 30 m)"]["offroad"] == 1
    assert s["bins"]["distance"]["5-10"]["offroad"] == 1 and s["bins"]["distance"][">30"]["offroad"] == 1


def test_distances_do_not_depend_on_the_world_frame():
    loc = _lines(ENDS)
    base = offroad_records(collate([scene_to_features(_cross_scene())]), loc, PROB)
    moved = offroad_records(collate([scene_to_features(_cross_scene(theta=2.1, offset=(4200.0, -1300.0)))]), loc, PROB)
    for name in ("pred_dist", "gt_dist", "top_fde", "min_fde", "on_map_prob", "speed", "pred_travel", "gt_travel",
                 "heading_change"):
        np.testing.assert_allclose(getattr(moved, name), getattr(base, name), atol=2e-3, err_msg=name)
    for name in ("offroad", "any_mode_on_map", "outside_lane_hull", "nearest_is_intersection"):
        np.testing.assert_array_equal(getattr(moved, name), getattr(base, name), err_msg=name)


def test_scenes_without_lanes_are_left_out_as_the_metric_does():
    batch = collate([scene_to_features(_cross_scene(lanes=False))])
    r = offroad_records(batch, _lines(ENDS), PROB)
    assert len(r) == 2 and not r.has_lanes.any() and np.isnan(r.pred_dist).all() and np.isnan(r.gt_dist).all()
    assert not r.offroad.any() and np.isnan(r.on_map_prob).all()
    s = summarise_offroad(r)
    assert s["num_agents"] == 0 and s["num_without_lanes"] == 2 and math.isnan(s["offroad_rate"])
    acc = ProtocolMetricAccumulator()
    acc.update_batch(batch, _lines(ENDS), PROB)
    assert math.isnan(acc.compute()["offroad_rate"])


def test_offroad_share_equals_the_metric():
    """Random multi-modal predictions on synthetic scenes (one without lanes, every agent scored)."""
    scenes = [make_synthetic_scene(num_agents=9, num_lanes=nl, seed=s) for s, nl in ((0, 12), (1, 0), (2, 40), (3, 6))]
    batch = collate([scene_to_features(sc) for sc in scenes])
    batch = dataclasses.replace(batch, scored_mask=batch.agent_mask.clone())
    g = torch.Generator().manual_seed(0)
    b, n = batch.agent_mask.shape
    loc = torch.cumsum(torch.randn(b, n, 6, TF, 2, generator=g) * 1.5, dim=3)
    prob = torch.softmax(torch.randn(b, n, 6, generator=g), -1)
    acc = ProtocolMetricAccumulator()
    acc.update_batch(batch, loc, prob)
    ref = acc.compute()
    parts = [offroad_records(batch, loc, prob)]
    r = concat_records(parts)
    s = summarise_offroad(r)
    assert 0.1 < s["offroad_rate"] < 0.9  # the test means something
    assert s["offroad_rate"] == pytest.approx(ref["offroad_rate"], abs=1e-12)
    assert s["gt_offroad_rate"] == pytest.approx(ref["gt_offroad_rate"], abs=1e-12)
    assert s["num_without_lanes"] == int((batch.agent_mask[1] & batch.predict_mask[1] & batch.fut_mask[1].any(-1)).sum())
    # the bins of one category split the agents and the offroad agents without overlap
    for cat in ("focal", "turning", "travel", "another_mode", "nearest_lane", "agent_type"):
        assert sum(v["agents"] for v in s["bins"][cat].values()) == s["num_agents"], cat
        assert sum(v["offroad"] for v in s["bins"][cat].values()) == s["num_offroad"], cat
    for cat in ("distance", "where"):
        assert sum(v["offroad"] for v in s["bins"][cat].values()) == s["num_offroad"], cat


# ---- benchmarks/offroad.py ---------------------------------------------------------------------

def _bench():
    spec = importlib.util.spec_from_file_location("offroad_bench", REPO / "benchmarks" / "offroad.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from fimp.data.cache import CacheWriter

    root = tmp_path_factory.mktemp("offroad")
    w = CacheWriter(root / "val", "synthetic", TH, TF)
    w.write("000", [make_synthetic_scene(num_agents=5, num_lanes=20, seed=k, scene_id=f"v{k}") for k in range(5)])
    w.finalize()
    ckpt = write_checkpoint(tiny_model(TH, TF), root / "m.ckpt")
    return root, ckpt


def test_benchmark_writes_json_and_markdown(tiny_run, capsys):
    root, ckpt = tiny_run
    bench = _bench()
    out = root / "out"
    assert bench.main(["--ckpt", str(ckpt), "--data", str(root / "val"), "--limit", "4", "--name", "t",
                       "--out", str(out), "--batch-size", "3", "--no-progress"]) == 0
    res = json.loads((out / "t.json").read_text())
    assert res["num_scenes"] == 4 and res["checkpoint"] == str(ckpt) and res["machine"]
    s = res["summary"]
    assert s["num_agents"] >= 4
    ref = res["metric"]["offroad_rate"]
    assert (s["offroad_rate"] is None and ref is None) or s["offroad_rate"] == pytest.approx(ref)
    md = (out / "t.md").read_text()
    assert "| 5-10 |" in md and "rate in bin" in md and "offroad" in capsys.readouterr().out


def test_benchmark_errors_are_one_line(tiny_run, tmp_path):
    from fimp.data.cache import CacheWriter

    root, ckpt = tiny_run
    bench = _bench()
    with pytest.raises(SystemExit, match="no scene cache"):
        bench.main(["--ckpt", str(ckpt), "--data", str(tmp_path / "missing"), "--limit", "2", "--name", "x",
                    "--out", str(tmp_path)])
    w = CacheWriter(tmp_path / "short", "synthetic", TH, 12)
    w.write("000", [make_synthetic_scene(num_agents=3, num_lanes=5, num_history=TH, num_future=12, seed=1)])
    w.finalize()
    with pytest.raises(SystemExit, match="future steps"):
        bench.main(["--ckpt", str(ckpt), "--data", str(tmp_path / "short"), "--limit", "2", "--name", "x",
                    "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="offroad:"):
        bench.main(["--ckpt", str(tmp_path / "nope.ckpt"), "--data", str(root / "val"), "--limit", "2", "--name", "x",
                    "--out", str(tmp_path)])
