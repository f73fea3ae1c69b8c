"""fimp.analysis: top-k hit rates and the two-model scene comparison, on hand-made inputs where
every number can be worked out by hand, plus one synthetic batch; and the one definition of the
zone-end step and of the most probable world they share with the loss, the plots and the metrics."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from fimp.analysis import analyse_models, compare_batch, paired_stats, summarise_comparison, topk_hit_stats
from fimp.analysis.compare import new_travel
from fimp.analysis.topk import hit_rate_means, hit_rates, selection_mask
from fimp.metrics import MetricAccumulator, world_ranking
from fimp.model.config import FIMPConfig, zone_end_steps


def _batch(pos, fut, predict=None, scored=None, focal=0):
    """A one-scene batch in which the agent frame is the world frame (positions given directly).

    pos: [N, 2] current positions; fut: [N, T, 2] future positions (absolute).
    """
    pos = torch.as_tensor(pos, dtype=torch.float32)[None]
    fut = torch.as_tensor(fut, dtype=torch.float32)[None]
    n = pos.shape[1]
    ones = torch.ones(1, n, dtype=torch.bool)
    return SimpleNamespace(
        pos=pos, fut=fut, fut_mask=torch.ones(fut.shape[:3], dtype=torch.bool), agent_mask=ones,
        predict_mask=ones.clone() if predict is None else torch.as_tensor(predict)[None],
        scored_mask=ones.clone() if scored is None else torch.as_tensor(scored)[None],
        focal_index=torch.tensor([focal]), num_scenes=1, scene_id=["hand-made"],
        agent_to_world=lambda x: x.double(),
    )


def test_zone_end_steps_is_the_one_definition():
    assert zone_end_steps(30, 5) == [5, 11, 17, 23, 29]
    assert zone_end_steps(60, 1) == [59]
    assert FIMPConfig(num_future=30, num_zones=3).zone_end_steps() == [9, 19, 29]
    with pytest.raises(ValueError, match="do not divide"):
        zone_end_steps(30, 7)
    from fimp.viz import _zone_end

    assert [_zone_end(30, 6, z) for z in range(6)] == zone_end_steps(30, 6)


def test_selection_mask_ignores_missing_entries():
    idx = torch.tensor([[2, 0, -1], [-1, -1, -1]])
    m = selection_mask(idx, 4)
    assert m.tolist() == [[True, False, True, False], [False, False, False, False]]


def _line_scene():
    """Agent 0 at the origin; in the future agents 1..4 are 1, 2, 3, 4 m away from it, now they
    are in the reverse order (4 m, 3 m, 2 m, 1 m): nearest-now picks exactly the wrong ones."""
    pos = [[0, 0], [4, 0], [3, 0], [2, 0], [1, 0]]
    fut = np.zeros((5, 2, 2))
    for i in range(1, 5):
        fut[i, :, 0] = i
    return _batch(pos, fut, predict=[True, False, False, False, False])


def test_topk_hit_rates_by_hand():
    batch = _line_scene()
    # one zone (T = 2, zone end = step 1), two modes; mode 1 is the most probable: it selects
    # {1, 3} (1 of the 2 true nearest {1, 2}), mode 0 selects {1, 2} (both)
    topk = torch.full((1, 2, 1, 5, 2), -1, dtype=torch.long)
    topk[0, 0, 0, 0] = torch.tensor([1, 2])
    topk[0, 1, 0, 0] = torch.tensor([1, 3])
    prob = torch.tensor([[[0.3, 0.7]] * 5])
    s = topk_hit_stats(batch, SimpleNamespace(topk_index=topk, prob=prob), k=2)
    assert s["agents"].tolist() == [1.0] and s["focal_agents"].tolist() == [1.0]  # only agent 0 is predicted
    assert s["affinity_best"].item() == pytest.approx(0.5)
    assert s["affinity_all_modes"].item() == pytest.approx(0.75)
    assert s["nearest_now"].item() == pytest.approx(0.0)  # nearest now = {4, 3}, neither is near in the future
    assert s["random"].item() == pytest.approx(2 / 4)
    assert s["affinity_vs_nearest_overlap"].item() == pytest.approx(0.5)  # {1, 3} & {4, 3}
    assert s["affinity_best_recall3"].item() == pytest.approx(2 / 3)  # G3 = {1, 2, 3}
    assert s["nearest_now_recall3"].item() == pytest.approx(1 / 3)
    assert s["random_recall3"].item() == pytest.approx(2 / 4)
    hr = hit_rates(s, k=2)
    assert hr["agents_judged"] == 1 and hr["affinity_topk_best_mode"] == {"mean": 0.5, "per_zone": [0.5]}
    assert hr["focal_nearest_k_current_distance"]["mean"] == 0.0
    assert hit_rate_means(s)["recall3_affinity_topk_best_mode"] == pytest.approx(2 / 3)
    # with k = 4 every other agent is in G (|C| = 4 is not > k): nobody can be judged
    s4 = topk_hit_stats(batch, SimpleNamespace(topk_index=topk, prob=prob), k=4)
    assert s4["agents"].sum() == 0 and "note" in hit_rates(s4, k=4)


def test_most_probable_world_is_ranked_over_scored_agents_as_in_overlap_rate():
    """Agents 0 and 1 are scored and slightly prefer mode 0, whose world puts them on top of each
    other; agent 2 is only predicted and strongly prefers mode 1. Over the scored agents (the
    overlap_rate definition) world 0 is the most probable one; over all predicted agents it would
    be world 1, which has no overlap."""
    pos = [[0, 0], [10, 0], [50, 0]]
    fut = np.zeros((3, 2, 2))
    batch = _batch(pos, fut, scored=[True, True, False])
    loc = torch.zeros(1, 3, 2, 2, 2)
    loc[0, 0, 0] = torch.tensor([5.0, 0.0])  # world 0: agents 0 and 1 both at (5, 0)
    loc[0, 1, 0] = torch.tensor([5.0, 0.0])
    loc[0, 0, 1] = torch.tensor([0.0, 0.0])  # world 1: 10 m apart
    loc[0, 1, 1] = torch.tensor([10.0, 0.0])
    loc[0, 2] = torch.tensor([50.0, 0.0])
    prob = torch.tensor([[[0.6, 0.4], [0.6, 0.4], [0.0, 1.0]]])
    out = SimpleNamespace(loc=loc, prob=prob)
    assert world_ranking(prob.numpy(), batch.scored_mask.numpy(), batch.predict_mask.numpy(), batch.fut_mask.numpy())[0, 0] == 0
    acc = MetricAccumulator()
    acc.update_batch(batch, loc, prob)
    assert acc.compute()["overlap_rate"] == 1.0
    [row] = compare_batch(batch, out, out, new_travel())
    assert row["fimp_overlap"] and row["before_overlap"]  # the world overlap_rate judges
    # without scored agents the predicted ones rank the worlds
    assert world_ranking(prob.numpy(), np.zeros((1, 3), bool), np.ones((1, 3), bool), np.ones((1, 3, 2), bool))[0, 0] == 1


def test_compare_batch_change_focal_error_and_travel_by_hand():
    pos = [[0, 0], [20, 0]]
    fut = np.array([[[1, 0], [2, 0]], [[21, 0], [22, 0]]], float)  # both move 2 m along x
    batch = _batch(pos, fut)
    k = 2
    a = torch.zeros(1, 2, k, 2, 2)
    a[0, 0, :, -1] = torch.tensor([[2.0, 0.0], [4.0, 0.0]])  # agent 0: mode 0 right on the ground truth
    a[0, 1, :, -1] = torch.tensor([[22.0, 0.0], [22.0, 0.0]])
    a[0, 0, :, 0], a[0, 1, :, 0] = torch.tensor([1.0, 0.0]), torch.tensor([21.0, 0.0])  # 20 m apart: no overlap
    b = a.clone()
    b[0, 0, :, -1] += torch.tensor([3.0, 0.0])  # before: agent 0's endpoints 3 m further, (5, 0) and (7, 0)
    prob = torch.tensor([[[0.9, 0.1], [0.5, 0.5]]])
    travel = new_travel()
    [row] = compare_batch(batch, SimpleNamespace(loc=a, prob=prob), SimpleNamespace(loc=b, prob=prob), travel)
    assert row["fimp_minFDE_6"] == pytest.approx(0.0) and row["before_minFDE_6"] == pytest.approx(3.0)
    # Chamfer of agent 0: a -> b nearest distances 3 and 1, b -> a 1 and 3: 2 m; agent 1: 0 m; mean 1 m
    assert row["change_m"] == pytest.approx(1.0) and row["agents"] == 2
    assert not row["fimp_overlap"] and not row["before_overlap"]
    assert travel["agents"] == 2 and travel["gt"] == pytest.approx(2 + 22)  # loc is in the (here: world) frame
    assert travel["fimp"] == pytest.approx(2 + 22) and travel["before"] == pytest.approx(5 + 22)  # most probable modes
    assert travel["fimp_spread"] == pytest.approx(1.0) and travel["before_spread"] == pytest.approx(1.0)


def test_summarise_comparison_flips_and_figure_choice():
    rows = [{"scene_id": "a", "change_m": 5.0, "fimp_minFDE_6": 1.0, "before_minFDE_6": 2.0, "fimp_overlap": False,
             "before_overlap": True, "agents": 2},
            {"scene_id": "b", "change_m": 3.0, "fimp_minFDE_6": 1.0, "before_minFDE_6": 1.0, "fimp_overlap": True,
             "before_overlap": False, "agents": 6},
            {"scene_id": "c", "change_m": 1.0, "fimp_minFDE_6": 1.0, "before_minFDE_6": 1.0, "fimp_overlap": False,
             "before_overlap": True, "agents": 8}]
    travel = {**new_travel(), "agents": 2, "gt": 10.0, "fimp": 8.0}
    s = summarise_comparison(rows, travel, k=10, figures=3)
    assert [r["scene_id"] for r in s["most_changed"]] == ["b", "c"]  # "a" has too few agents to show interaction
    assert s["overlap_flips"] == {"removed": 2, "added": 1}
    assert s["change_m"] == {"mean": 3.0, "p50": 3.0, "max": 5.0}
    assert s["travel_3s_m"]["gt"] == 5.0 and s["travel_3s_m"]["fimp_top_mode"] == 4.0
    assert summarise_comparison([], new_travel(), k=10) == {}


def test_analyse_models_on_a_real_model():
    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene
    from fimp.model import FIMP

    torch.manual_seed(0)
    cfg = FIMPConfig.preset("small")
    import dataclasses

    cfg = dataclasses.replace(cfg, hidden=16, heads=2, encoder_layers=1, history_agent_layers=1, future_agent_layers=1,
                              temporal_layers=1, top_k=3)
    model = FIMP(cfg).eval()
    before = FIMP(dataclasses.replace(cfg, future_agent_agent=False, future_agent_lane=False)).eval()
    batches = [collate([scene_to_features(make_synthetic_scene(num_agents=8, num_lanes=10, seed=s)) for s in (3, 4)])]
    res = analyse_models(model, before, batches, k=3, figures=1)
    assert res["hit_rate"]["k"] == 3 and res["hit_rate"]["agents_judged"] > 0
    assert res["agents_per_scene"]["p50"] == 8 and res["agents_per_scene"]["share_scenes_with_more_than_k_plus_1"] == 1.0
    assert res["paired"]["all"]["scenes"] == 2 and len(res["most_changed"]) == 1
    from fimp.analysis import AnalysisError

    with pytest.raises(AnalysisError, match="top-k"):
        analyse_models(before, None, batches, k=3)


def test_topk_hit_rate_on_a_synthetic_batch():
    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene

    batch = collate([scene_to_features(make_synthetic_scene(num_agents=12, num_lanes=10, seed=s, partial_fraction=0.0))
                     for s in (1, 2)])
    b, n = batch.agent_mask.shape
    m, z, k = 2, 3, 3
    assert batch.fut.shape[2] == 30
    gt = batch.agent_to_world(batch.fut)
    # an oracle selection: at every zone, the k agents nearest in the ground truth at the zone's end
    oracle = torch.full((b, m, z, n, k), -1, dtype=torch.long)
    for zi in range(z):
        tz = [9, 19, 29][zi]  # written out: the last step of each of 3 zones of 30 steps
        d = torch.cdist(gt[:, :, tz], gt[:, :, tz])
        d = d.masked_fill(torch.eye(n, dtype=torch.bool), float("inf"))
        d = d.masked_fill(~(batch.agent_mask & batch.fut_mask[:, :, tz])[:, None, :], float("inf"))
        oracle[:, :, zi] = d.topk(k, largest=False).indices[:, None]
    prob = torch.full((b, n, m), 1.0 / m)
    s = topk_hit_stats(batch, SimpleNamespace(topk_index=oracle, prob=prob), k)
    agents = s["agents"]
    assert float(agents.sum()) > 0
    assert torch.allclose(s["affinity_best"] / agents, torch.ones(z, dtype=torch.float64))
    assert torch.allclose(s["affinity_best_recall3"] / agents, torch.ones(z, dtype=torch.float64))  # k = 3
    # the nearest-by-current-distance selection is a real baseline: at most perfect, and above chance here
    near = s["nearest_now"] / agents
    assert bool((near <= 1 + 1e-9).all())
    rnd = s["random"] / agents
    assert bool((rnd < 1).all()) and bool((rnd > 0).all())
    # a selection of nobody judges nobody: no agent counted
    empty = torch.full_like(oracle, -1)
    s2 = topk_hit_stats(batch, SimpleNamespace(topk_index=empty, prob=prob), k)
    assert float(s2["agents"].sum()) == 0


def test_paired_stats_sign_and_agent_bins():
    rows = [{"fimp_minFDE_6": 1.0, "before_minFDE_6": 2.0, "fimp_overlap": False, "before_overlap": True, "agents": 5},
            {"fimp_minFDE_6": 3.0, "before_minFDE_6": 2.0, "fimp_overlap": False, "before_overlap": False, "agents": 30},
            {"fimp_minFDE_6": 1.0, "before_minFDE_6": 1.5, "fimp_overlap": True, "before_overlap": True, "agents": 15}]
    p = paired_stats(rows, k=10)
    assert p["all"]["scenes"] == 3 and p["all"]["diff_mean"] == pytest.approx(0.5 / 3)
    assert p["all"]["share_fimp_better"] == pytest.approx(2 / 3)
    assert p["all"]["before_overlap_rate"] == pytest.approx(2 / 3) and p["all"]["fimp_overlap_rate"] == pytest.approx(1 / 3)
    bins = p["by_agents"]
    assert [b["scenes"] for b in bins.values()] == [1, 1, 1]  # <= 11, 12-21, > 21 agents
    assert bins["<= 11 agents"]["diff_mean"] == pytest.approx(1.0) and bins["> 21 agents"]["diff_mean"] == pytest.approx(-1.0)




def test_scene_size_stats_counts_where_topk_has_a_choice():
    from fimp.analysis import AnalysisError, batch_scene_sizes, scene_size_stats

    s = scene_size_stats([3, 11, 12, 30], k=10)
    assert s == {"mean": 14.0, "p50": 11.5, "share_scenes_with_more_than_k_plus_1": 0.5}  # 12 and 30 > 11
    with pytest.raises(AnalysisError):
        scene_size_stats([], k=10)
    b = SimpleNamespace(agent_mask=torch.tensor([[True, True, False], [True, True, True]]))
    assert batch_scene_sizes([b, b], k=1) == {"mean": 2.5, "p50": 2.5, "share_scenes_with_more_than_k_plus_1": 0.5}
