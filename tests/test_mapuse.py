"""fimp.analysis.mapuse: recomputed lane attention equals the model's, the lane gather matches the
encoder's, hand-made geometry lands in the right lane groups, the summary statistics of known
weight patterns, and the inference ablations change only what they say."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from fimp.analysis.mapuse import (
    AttentionAccumulator,
    LaneAttentionRecorder,
    attention_summary,
    constant_lane_attributes,
    cross_attention_weights,
    embedding_sensitivity,
    gather_lanes,
    lane_groups,
    lane_regions,
    mode_path_groups,
    quantiles,
    segment_distance,
    strip_lanes,
    turn_lane_approach,
)
from fimp.data.features import collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.model import FIMP
from fimp.model.config import FIMPConfig
from fimp.model.layers import _merge_heads, _split_heads

TINY = FIMPConfig(hidden=16, heads=2, ffn_ratio=2, dropout=0.0, num_modes=3, num_zones=5, encoder_layers=1,
                  history_agent_layers=1, future_agent_layers=1, temporal_layers=1, top_k=3,
                  lane_radius=15.0, future_lane_radius=30.0)


def _batch(seeds=(0, 1)):
    return collate([scene_to_features(make_synthetic_scene(num_agents=6, num_lanes=60, seed=s)) for s in seeds])


@pytest.mark.parametrize("fast", [False, True])
def test_recomputed_weights_reproduce_the_block_output(fast):
    torch.manual_seed(0)
    model = FIMP(TINY, fast_path=fast).eval()
    block = model.history.lane[0]
    x = torch.randn(5, 3, 16)
    keys = torch.randn(5, 7, 16)
    mask = torch.rand(5, 7) > 0.4
    mask[:, 0] = True
    proj = model.lanes.mlp.net[-1] if fast else None
    with torch.no_grad():
        y = block(x, keys, mask, proj)
        w = cross_attention_weights(block, x, keys, mask, proj)
        emb = keys if proj is None else proj(keys)
        v = block.kv(emb)[..., 16:]
        o = _merge_heads(w @ _split_heads(v, 2))
        ref = x + block.out(o)
        ref = ref + block.ffn(block.norm2(ref))
    assert w.shape == (5, 2, 3, 7)
    torch.testing.assert_close(w.sum(-1), torch.ones(5, 2, 3))
    assert bool((w[~mask[:, None, None].expand_as(w)] == 0).all())
    torch.testing.assert_close(ref, y, atol=1e-5, rtol=1e-5)


def test_recorder_sees_both_modules_and_changes_nothing():
    torch.manual_seed(0)
    model = FIMP(TINY, fast_path=True).eval()
    batch = _batch()
    with torch.no_grad():
        plain = model(batch).loc
        with LaneAttentionRecorder(model) as rec:
            hooked = model(batch).loc
        after = model(batch).loc
    torch.testing.assert_close(plain, hooked)
    torch.testing.assert_close(plain, after)
    assert not model.history.lane[0]._forward_hooks  # removed on exit
    a = int(batch.agent_mask.sum())
    g = gather_lanes(model.lanes, batch)
    assert set(rec.records) == {"history/0", "future/0"}
    assert rec.records["history/0"].shape == (a, 2, 1, g.index.shape[1])
    assert rec.records["future/0"].shape == (a, 2, 3, g.index.shape[1])
    # the gather repeats the encoder's: same key count, same masks in the same order
    assert torch.equal(rec.masks["history/0"], g.history)
    assert torch.equal(rec.masks["future/0"], g.future)
    assert bool((g.history <= g.valid).all()) and bool((g.future <= g.valid).all())


def test_gather_geometry_is_the_agent_frame():
    batch = _batch((3,))
    model = FIMP(TINY).eval()
    g = gather_lanes(model.lanes, batch)
    b, n = int(g.agent_batch[0]), int(g.agent_slot[0])
    lane = int(g.index[0, 0])
    # rotate the gathered start back into the scene frame: it must be the lane's own start point
    h = batch.heading[b, n]
    c, s = torch.cos(h), torch.sin(h)
    sx = c * g.start[0, 0, 0] - s * g.start[0, 0, 1] + batch.pos[b, n, 0]
    sy = s * g.start[0, 0, 0] + c * g.start[0, 0, 1] + batch.pos[b, n, 1]
    torch.testing.assert_close(torch.stack([sx, sy]), batch.lane_start[b, lane], atol=1e-4, rtol=0)
    torch.testing.assert_close(g.attr[0, 0], batch.lane_attr[b, lane])


def _lanes(start, vec):
    start = torch.tensor(start, dtype=torch.float32)[None]
    vec = torch.tensor(vec, dtype=torch.float32)[None]
    k = start.shape[1]
    return SimpleNamespace(start=start, vec=vec, valid=torch.ones(1, k, dtype=torch.bool))


def test_lane_groups_of_hand_made_segments():
    lanes = _lanes(
        [[-2.0, 0.0], [0.0, 1.0], [-30.0, 0.0], [10.0, 3.0], [40.0, 20.0]],
        [[5.0, 0.0], [0.0, 5.0], [5.0, 0.0], [5.0, 0.0], [5.0, 0.0]],
    )
    # the agent drives straight on at y = 3 from x = 8 (it changes lane)
    fut = torch.tensor([[[8.0 + t, 3.0] for t in range(5)]])
    g = lane_groups(lanes, fut, torch.ones(1, 5, dtype=torch.bool))
    assert g["near5"][0].tolist() == [True, True, False, False, False]
    assert g["own_lane"][0].tolist() == [True, False, False, False, False]  # segment 1 points sideways
    assert g["behind"][0].tolist() == [False, False, True, False, False]
    assert g["on_path"][0].tolist() == [False, False, False, True, False]
    # masked future steps do not count
    g2 = lane_groups(lanes, fut, torch.zeros(1, 5, dtype=torch.bool))
    assert not bool(g2["on_path"].any())
    modes = mode_path_groups(lanes, torch.stack([fut[0], fut[0] + torch.tensor([32.0, 17.0])])[None])
    assert modes[0].tolist() == [[False, False, False, True, False], [False, False, False, False, True]]


def test_segment_distance():
    d = segment_distance(torch.tensor([[0.0, 1.0], [7.0, 0.0], [-3.0, 4.0]]),
                         torch.tensor([[0.0, 0.0]]), torch.tensor([[5.0, 0.0]]))
    torch.testing.assert_close(d[:, 0], torch.tensor([1.0, 2.0, 5.0]))


def test_summary_of_uniform_and_focused_attention():
    k = 8
    mask = torch.ones(2, k, dtype=torch.bool)
    group = torch.zeros(2, k, dtype=torch.bool)
    group[:, :2] = True
    uniform = torch.full((2, 1, 1, k), 1.0 / k)
    s = attention_summary(uniform, mask, {"near5": group})
    acc = AttentionAccumulator()
    acc.add("u", s)
    m = acc.means()["u"]
    assert m["norm_entropy_mean"] == pytest.approx(1.0)
    assert m["eff_lanes_mean"] == pytest.approx(k)
    assert m["top1_mean"] == pytest.approx(1 / k)
    assert m["lift_near5_mean"] == pytest.approx(1.0)
    focused = torch.zeros(2, 1, 1, k)
    focused[..., 0] = 1.0
    acc.add("f", attention_summary(focused, mask, {"near5": group}))
    f = acc.means()["f"]
    assert f["norm_entropy_mean"] == pytest.approx(0.0, abs=1e-9)
    assert f["eff_lanes_mean"] == pytest.approx(1.0)
    assert f["lift_near5_mean"] == pytest.approx(k / 2)
    assert f["top10_mean"] == pytest.approx(1.0)
    # rows are additive over batches; rows without keys or outside ``rows`` are left out
    mask2 = mask.clone()
    mask2[1] = False
    s2 = attention_summary(focused, mask2, {"near5": group}, rows=torch.tensor([True, True]))
    assert float(s2["count"][0]) == 1.0


def test_summary_with_per_query_groups_and_mode_spread():
    k = 4
    mask = torch.ones(1, k, dtype=torch.bool)
    w = torch.zeros(1, 1, 2, k)
    w[0, 0, 0, 0] = 1.0  # query 0 looks at lane 0, query 1 at lane 3
    w[0, 0, 1, 3] = 1.0
    per_query = torch.tensor([[[True, False, False, False], [False, False, False, True]]])
    m = attention_summary(w, mask, {"on_mode_path": per_query})
    assert float(m["mass_on_mode_path"][0]) == pytest.approx(2.0)  # both queries hit their own lane
    assert float(m["share_on_mode_path"][0]) == pytest.approx(0.5)  # 1/4 each
    acc = AttentionAccumulator()
    acc.add("disjoint", m)
    acc.add("same", attention_summary(torch.full((1, 1, 2, k), 0.25), mask, {}))
    means = acc.means()
    assert means["disjoint"]["mode_tv_mean"] == pytest.approx(1.0)  # disjoint distributions
    assert means["disjoint"]["lift_on_mode_path_mean"] == pytest.approx(4.0)
    assert means["same"]["mode_tv_mean"] == pytest.approx(0.0)


def test_ablations_change_only_what_they_name():
    torch.manual_seed(0)
    model = FIMP(TINY).eval()
    batch = _batch()
    full = gather_lanes(model.lanes, batch)
    with lane_regions(model, history=(5.0, 0.0), future=(5.0, 0.0)):
        near = gather_lanes(model.lanes, batch)
        assert near.valid.sum() < full.valid.sum()
        d = segment_distance(near.start.new_zeros(near.start.shape[0], 1, 2), near.start, near.vec)[:, 0]
        assert bool((d[near.valid] <= 5.0 + 1e-4).all())
    assert model.lanes.history_region == (15.0, 0.0) and model.lanes.future_region == (30.0, 0.0)
    assert gather_lanes(model.lanes, strip_lanes(batch)) is None
    flat = constant_lane_attributes(batch)
    assert int(flat.lane_attr.abs().sum()) == 0 and torch.equal(flat.lane_start, batch.lane_start)
    with torch.no_grad():
        out_full, out_none = model(batch).loc, model(strip_lanes(batch)).loc
    assert not torch.allclose(out_full, out_none)


def test_quantiles():
    q = quantiles([1.0, 2.0, 3.0, 4.0, 5.0])
    assert q["mean"] == 3.0 and q["p50"] == 3.0
    assert math.isnan(quantiles([])["mean"])


def test_embedding_sensitivity_shows_the_layernorm_washing_out_far_lanes():
    # Linear -> LayerNorm on raw metres: far away the start point dominates the first layer, so
    # direction and attributes stop mattering (any weights; here an untrained encoder)
    torch.manual_seed(0)
    enc = FIMP(TINY).lanes
    s = embedding_sensitivity(enc, radii=(1.0, 1e4), angles=4)
    assert set(s) == {"1", "10000"}
    for k in ("direction", "attributes", "distance"):
        assert -1.0 <= s["1"][k] <= 1.0
        assert s["10000"][k] > 0.999
    assert s["1"]["direction"] < s["10000"]["direction"]
    assert s["1"]["attributes"] < 0.999


def test_turn_lane_approach_of_a_hand_made_turn():
    # one scene, focal agent at the origin heading +x at 5 m/s, turning right 90 degrees after 3 m;
    # a straight lane (no turn) under it and a right-turn piece starting at x = 3
    t = torch.arange(1, 31, dtype=torch.float32) * 0.5
    fut = torch.where(t[:, None] <= 3.0, torch.stack([t, torch.zeros_like(t)], -1),
                      torch.stack([torch.full_like(t, 3.0), -(t - 3.0)], -1))
    batch = SimpleNamespace(
        num_scenes=1, focal_index=torch.tensor([0]), pos=torch.zeros(1, 1, 2), heading=torch.zeros(1, 1),
        fut=fut[None, None], fut_mask=torch.ones(1, 1, 30, dtype=torch.bool),
        hist_disp=torch.tensor([[[[0.5, 0.0]] * 20]]),
        lane_start=torch.tensor([[[-10.0, 0.0], [3.0, 0.0]]]), lane_end=torch.tensor([[[10.0, 0.0], [3.0, -5.0]]]),
        lane_mask=torch.ones(1, 2, dtype=torch.bool), lane_attr=torch.tensor([[[0, 0, 0, 0], [1, 1, 2, 0]]]),
    )
    (dist, time, speed), = turn_lane_approach(batch)
    assert dist == pytest.approx(2.0) and time == pytest.approx(0.4) and speed == pytest.approx(5.0)
    # no turn-marked piece: nothing to report; a straight agent is not a turning one
    assert turn_lane_approach(SimpleNamespace(**{**vars(batch), "lane_attr": torch.zeros(1, 2, 4, dtype=torch.long)})) == []
    straight = torch.stack([t, torch.zeros_like(t)], -1)[None, None]
    assert turn_lane_approach(SimpleNamespace(**{**vars(batch), "fut": straight})) == []
