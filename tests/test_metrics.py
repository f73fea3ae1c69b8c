"""fimp.metrics against av2's official metric functions, hand-computed values and masking rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fimp.metrics import (
    MetricAccumulator,
    agent_metrics,
    displacement_errors,
    gt_overlaps,
    topk_by_probability,
    world_metrics,
    world_overlaps,
    world_probability,
)

av2m = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics", reason="av2 is not installed")


def _random_case(rng: np.random.Generator, b: int, n: int, k: int, t: int, spread: float = 3.0):
    gt = np.cumsum(rng.normal(0.0, 1.0, size=(b, n, t, 2)), axis=2)
    pred = gt[:, :, None] + rng.normal(0.0, spread, size=(b, n, k, t, 2))
    logits = rng.normal(0.0, 1.5, size=(b, n, k))
    prob = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    return pred, prob, gt


# ----------------------------------------------------------------------------- per agent vs av2


def test_displacement_errors_equal_av2_on_complete_tracks():
    rng = np.random.default_rng(0)
    pred, _, gt = _random_case(rng, 3, 5, 6, 30)
    ade, fde, has = displacement_errors(pred, gt)
    assert has.all()
    for b in range(3):
        for i in range(5):
            np.testing.assert_allclose(ade[b, i], av2m.compute_ade(pred[b, i], gt[b, i]), rtol=1e-12)
            np.testing.assert_allclose(fde[b, i], av2m.compute_fde(pred[b, i], gt[b, i]), rtol=1e-12)


@pytest.mark.parametrize("num_modes, k", [(6, 6), (6, 1), (10, 6), (3, 6)])
def test_agent_metrics_equal_av2_protocol(num_modes: int, k: int):
    rng = np.random.default_rng(1 + num_modes + k)
    pred, prob, gt = _random_case(rng, 4, 6, num_modes, 30)
    am = agent_metrics(pred, prob, gt, None, k=k, miss_threshold=2.0)
    for b in range(4):
        for i in range(6):
            # official protocol: top-k by probability, renormalise, best = min FDE
            order = np.argsort(-prob[b, i], kind="stable")[: min(k, num_modes)]
            f, g, p = pred[b, i][order], gt[b, i], prob[b, i][order]
            fde = av2m.compute_fde(f, g)
            j = int(np.argmin(fde))
            assert am.best_mode[b, i] == order[j]
            assert am.min_fde[b, i] == pytest.approx(fde[j], rel=1e-12)
            assert am.min_ade[b, i] == pytest.approx(av2m.compute_ade(f, g)[j], rel=1e-12)
            assert am.miss[b, i] == av2m.compute_is_missed_prediction(f, g, miss_threshold_m=2.0)[j]
            brier = av2m.compute_brier_fde(f, g, p, normalize=True)[j]
            assert am.brier_fde[b, i] == pytest.approx(brier, rel=1e-12)
    if k == 1:
        # the most likely forecast has renormalised probability 1: brier equals minFDE
        np.testing.assert_allclose(am.brier_fde, am.min_fde)
        np.testing.assert_array_equal(am.best_mode, prob.argmax(-1))
    # both outcomes of the miss test occur, so the comparison above is not vacuous
    assert am.miss.any() and not am.miss.all()


def test_topk_selection_by_probability_not_by_order():
    pred = np.arange(4, dtype=float)[:, None, None] * np.ones((4, 2, 2))  # mode j sits at (j, j)
    prob = np.array([0.1, 0.4, 0.2, 0.3])
    pk, pp, idx = topk_by_probability(pred, prob, 2)
    np.testing.assert_array_equal(idx, [1, 3])
    np.testing.assert_allclose(pp, [0.4 / 0.7, 0.3 / 0.7])
    np.testing.assert_allclose(pk[:, 0, 0], [1.0, 3.0])
    # without probabilities: the first k, uniform (AV1 server rule); ties keep the given order
    _, pu, iu = topk_by_probability(pred, None, 3)
    np.testing.assert_array_equal(iu, [0, 1, 2])
    np.testing.assert_allclose(pu, 1 / 3)
    _, _, it = topk_by_probability(pred, np.full(4, 0.25), 2)
    np.testing.assert_array_equal(it, [0, 1])


def test_hand_computed_tiny_case():
    gt = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    m0 = gt + np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 2.5]])  # ADE 0.8333, FDE 2.5 (most likely)
    m1 = gt + np.array([[0.0, 3.0], [3.0, 0.0], [0.0, 1.0]])  # ADE 2.3333, FDE 1.0
    m2 = gt + np.array([[0.0, 4.0], [0.0, 4.0], [0.0, 4.0]])  # ADE 4, FDE 4
    pred = np.stack([m0, m1, m2])
    prob = np.array([0.5, 0.3, 0.2])
    am6 = agent_metrics(pred, prob, gt, k=6)
    assert am6.min_fde == pytest.approx(1.0)
    assert am6.min_ade == pytest.approx(7.0 / 3.0)  # ADE of the min-FDE forecast, not the min ADE
    assert am6.brier_fde == pytest.approx(1.0 + 0.7**2)
    assert not am6.miss
    am1 = agent_metrics(pred, prob, gt, k=1)
    assert am1.min_fde == pytest.approx(2.5)
    assert am1.min_ade == pytest.approx(2.5 / 3.0)
    assert am1.brier_fde == pytest.approx(2.5)
    assert am1.miss  # 2.5 > 2.0
    am2 = agent_metrics(pred, prob, gt, k=2)  # top-2 renormalised: p(m1) = 0.3 / 0.8
    assert am2.brier_fde == pytest.approx(1.0 + (1 - 0.375) ** 2)
    # the threshold is strict: exactly 2.0 m is not a miss
    exact = agent_metrics(gt[None] + np.array([0.0, 2.0]), None, gt, k=1)
    assert not exact.miss


def test_masked_steps_ignored_fde_at_last_valid_step():
    rng = np.random.default_rng(3)
    pred, prob, gt = _random_case(rng, 2, 3, 6, 20)
    mask = np.ones((2, 3, 20), bool)
    mask[0, 0, 15:] = False  # track ends early
    mask[0, 1, [0, 4, 7]] = False  # holes
    mask[1, 2] = False  # no ground truth at all
    ade, fde, has = displacement_errors(pred, gt, mask)
    np.testing.assert_allclose(ade[0, 0], av2m.compute_ade(pred[0, 0, :, :15], gt[0, 0, :15]))
    np.testing.assert_allclose(fde[0, 0], av2m.compute_fde(pred[0, 0, :, :15], gt[0, 0, :15]))
    keep = np.flatnonzero(mask[0, 1])
    np.testing.assert_allclose(ade[0, 1], av2m.compute_ade(pred[0, 1][:, keep], gt[0, 1][keep]))
    assert not has[1, 2] and np.isnan(ade[1, 2]).all() and np.isnan(fde[1, 2]).all()
    # values at masked steps (of prediction or ground truth) change nothing
    pred2, gt2 = pred.copy(), gt.copy()
    pred2[~mask[:, :, None, :].repeat(6, 2)] = 1e6
    gt2[~mask] = -1e6
    a2 = agent_metrics(pred2, prob, gt2, mask)
    a1 = agent_metrics(pred, prob, gt, mask)
    np.testing.assert_array_equal(a1.min_fde[has], a2.min_fde[has])
    np.testing.assert_array_equal(a1.min_ade[has], a2.min_ade[has])
    assert not a1.miss[1, 2] and np.isnan(a1.min_fde[1, 2])


# ----------------------------------------------------------------------------- worlds vs av2


@pytest.mark.parametrize("num_modes, k", [(6, 6), (8, 6), (6, 1)])
def test_world_metrics_equal_av2(num_modes: int, k: int):
    rng = np.random.default_rng(10 + num_modes + k)
    b, n, t = 5, 7, 30
    pred, prob, gt = _random_case(rng, b, n, num_modes, t, spread=2.0)
    scored = rng.random((b, n)) < 0.6
    scored[:, 0] = True
    wm = world_metrics(pred, prob, gt, None, scored, k=k)
    for s in range(b):
        m = np.flatnonzero(scored[s])
        wp = prob[s, m].mean(0)
        order = np.argsort(-wp, kind="stable")[: min(k, num_modes)]
        f = pred[s, m][:, order]  # (M, k, T, 2)
        g = gt[s, m]
        wfde = av2m.compute_world_fde(f, g)
        j = int(np.argmin(wfde))
        assert wm.best_world[s] == order[j]
        assert wm.min_fde[s] == pytest.approx(wfde[j], rel=1e-12)
        assert wm.min_ade[s] == pytest.approx(av2m.compute_world_ade(f, g)[j], rel=1e-12)
        assert wm.miss_rate[s] == pytest.approx(av2m.compute_world_misses(f, g, 2.0)[:, j].mean())
        brier = av2m.compute_world_brier_fde(f, g, wp[order] / wp[order].sum(), normalize=False)[j]
        assert wm.brier_fde[s] == pytest.approx(brier, rel=1e-12)
    assert 0 < wm.miss_rate.mean() < 1


def test_world_probability_is_mean_of_scored_agents():
    prob = np.array([[[0.9, 0.1], [0.3, 0.7], [0.0, 1.0]]])
    mask = np.array([[True, True, False]])
    np.testing.assert_allclose(world_probability(prob, mask), [[0.6, 0.4]])
    np.testing.assert_allclose(world_probability(prob, np.zeros((1, 3), bool)), [[0.5, 0.5]])


def test_world_overlaps_equal_av2_collisions():
    rng = np.random.default_rng(5)
    b, n, k, t = 40, 4, 6, 8
    pred = rng.uniform(0.0, 12.0, size=(b, n, k, t, 2))
    mask = rng.random((b, n)) < 0.8
    ours = world_overlaps(pred, mask, threshold=1.0)
    for s in range(b):
        m = np.flatnonzero(mask[s])
        ref = av2m.compute_world_collisions(pred[s, m], 1.0).any(0) if len(m) > 1 else np.zeros(k, bool)
        np.testing.assert_array_equal(ours[s], ref)
    assert ours.any() and not ours.all()
    # threshold is a parameter and strict
    two = np.zeros((1, 2, 1, 3, 2))
    two[0, 1, 0, :, 0] = [5.0, 2.0, 5.0]
    assert not world_overlaps(two, np.ones((1, 2), bool), 2.0)[0, 0]
    assert world_overlaps(two, np.ones((1, 2), bool), 2.01)[0, 0]
    # an agent never overlaps with itself or with a padded agent
    assert not world_overlaps(two, np.array([[True, False]]), 10.0)[0, 0]


def test_gt_overlaps_need_both_valid_at_the_same_step():
    gt = np.zeros((1, 2, 3, 2))
    gt[0, 1, :, 0] = [5.0, 0.5, 5.0]
    mask = np.ones((1, 2, 3), bool)
    assert gt_overlaps(gt, mask, np.ones((1, 2), bool))[0]
    mask[0, 0, 1] = False
    assert not gt_overlaps(gt, mask, np.ones((1, 2), bool))[0]


# ----------------------------------------------------------------------------- accumulator


def _random_batch(rng: np.random.Generator, b: int, n: int, k: int = 6, t: int = 12):
    pred, prob, gt = _random_case(rng, b, n, k, t, spread=1.5)
    pred = pred * 3.0  # spread agents so some worlds overlap and some do not
    gt = gt * 3.0
    gt_mask = rng.random((b, n, t)) < 0.9
    predict = rng.random((b, n)) < 0.8
    focal = rng.integers(0, n, size=b)
    predict[np.arange(b), focal] = True
    scored = predict & (rng.random((b, n)) < 0.5)
    scored[np.arange(b), focal] = True
    gt_mask &= predict[..., None]
    gt_mask[0] = False  # a test-split scene: skipped and counted
    return pred, prob, gt, gt_mask, focal, scored, predict


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((x.shape[0], n, *x.shape[2:]), x.dtype)
    out[:, : x.shape[1]] = x
    return out


def test_accumulator_over_batches_equals_concatenated():
    rng = np.random.default_rng(7)
    batches = [_random_batch(rng, 4, n) for n in (5, 9, 3)]
    acc = MetricAccumulator()
    for i, bt in enumerate(batches):
        if i == 1:  # torch input works the same as numpy
            bt = tuple(torch.from_numpy(np.asarray(x)) for x in bt)
        acc.update(*bt)
    res = acc.compute()
    nmax = 9
    cat = [np.concatenate([_pad(bt[j], nmax) if j != 4 else bt[j] for bt in batches]) for j in range(7)]
    one = MetricAccumulator()
    one.update(*cat)
    ref = one.compute()
    assert set(res) == set(ref)
    for key in ref:
        assert res[key] == pytest.approx(ref[key], rel=1e-9, nan_ok=True), key
    required = [
        "minADE_6", "minFDE_6", "MR_6", "brierFDE_6", "minADE_1", "minFDE_1", "MR_1", "all_minADE_6",
        "all_minFDE_6", "world_minADE_6", "world_minFDE_6", "world_MR_6", "world_brierFDE_6",
        "overlap_rate", "overlap_rate_all_worlds", "num_scenes", "all_predicted_minADE_6",
        "all_predicted_minFDE_6", "gt_overlap_rate", "num_skipped_scenes",
    ]  # fmt: skip
    assert all(key in ref for key in required)
    assert ref["num_scenes"] == 9 and ref["num_skipped_scenes"] == 3
    assert 0 < ref["overlap_rate_all_worlds"] < 1
    assert all(math.isfinite(ref[key]) for key in required)
    # focal value equals a direct per-agent computation over the evaluated scenes
    pred, prob, gt, gm, fi, sm, pm = cat
    am = agent_metrics(pred, prob, gt, gm, k=6)
    rows = np.arange(len(fi))
    ok = gm[rows, fi].any(-1)
    assert ref["minFDE_6"] == pytest.approx(am.min_fde[rows, fi][ok].mean())
    assert ref["num_focal"] == ok.sum()
    allm = sm & gm.any(-1)
    assert ref["all_minADE_6"] == pytest.approx(am.min_ade[allm].mean())
    assert ref["num_all_predicted_agents"] == (pm & gm.any(-1)).sum()


def test_accumulator_k1_predictions_and_hand_values():
    # one scene, two agents driving along x, 6 m apart in y
    t = 4
    gt = np.zeros((1, 2, t, 2))
    gt[0, :, :, 0] = np.arange(1, t + 1)
    gt[0, 1, :, 1] = 6.0
    pred = gt[:, :, None].copy()  # K = 1 (e.g. a constant-velocity baseline)
    pred[0, 0, 0, -1, 1] += 2.5  # focal misses its endpoint by 2.5 m: ADE 0.625, endpoint (4, 2.5)
    pred[0, 1, 0, -1, 1] -= 0.5  # agent 1: 0.5 m, endpoint (4, 5.5), 3 m from the focal's
    mask = np.ones((1, 2, t), bool)
    acc = MetricAccumulator()
    acc.update(pred, np.ones((1, 2, 1)), gt, mask, np.array([0]), np.array([[True, False]]), np.ones((1, 2), bool))
    r = acc.compute()
    # with one forecast the K = 6 metrics equal the K = 1 ones
    assert r["minFDE_1"] == pytest.approx(2.5) and r["minFDE_6"] == pytest.approx(2.5)
    assert r["minADE_6"] == r["minADE_1"] == pytest.approx(0.625)
    assert r["MR_1"] == 1.0 and r["MR_6"] == 1.0
    assert r["brierFDE_6"] == pytest.approx(2.5)
    assert r["all_minFDE_6"] == pytest.approx(2.5)  # only the focal is scored
    assert r["all_predicted_minFDE_6"] == pytest.approx((2.5 + 0.5) / 2)
    assert r["world_minFDE_6"] == pytest.approx(2.5) and r["world_MR_6"] == 1.0
    assert r["overlap_rate"] == 0.0 and r["gt_overlap_rate"] == 0.0
    # agent 1's endpoint 0.4 m from the focal's: the single world overlaps
    pred[0, 1, 0, -1] = [4.0, 2.9]
    acc2 = MetricAccumulator(overlap_threshold=1.0)
    acc2.update(pred, None, gt, mask, np.array([0]), np.array([[True, True]]), np.ones((1, 2), bool))
    r2 = acc2.compute()
    assert r2["overlap_rate"] == 1.0 and r2["overlap_rate_all_worlds"] == 1.0
    assert r2["overlap_rate_scored"] == 1.0
    # only the focal is scored: no scored pair can overlap, the predicted pair still does
    acc4 = MetricAccumulator()
    acc4.update(pred, None, gt, mask, np.array([0]), np.array([[True, False]]), np.ones((1, 2), bool))
    assert acc4.compute()["overlap_rate_scored"] == 0.0 and acc4.compute()["overlap_rate"] == 1.0
    assert r2["world_minFDE_6"] == pytest.approx((2.5 + 3.1) / 2)
    assert r2["world_MR_6"] == 1.0
    assert r2["world_minADE_6"] == pytest.approx((0.625 + 3.1 / 4) / 2)
    # the threshold is a parameter
    acc3 = MetricAccumulator(overlap_threshold=0.3)
    acc3.update(pred, None, gt, mask, np.array([0]), np.array([[True, True]]), np.ones((1, 2), bool))
    assert acc3.compute()["overlap_rate"] == 0.0


def test_overlap_rate_uses_the_most_probable_world():
    # two agents; world 1 collides, world 0 does not
    t, k = 3, 2
    pred = np.zeros((1, 2, k, t, 2))
    pred[0, 1, :, :, 1] = 5.0
    pred[0, 1, 1, :, 1] = 0.5  # in world 1 agent 1 sits 0.5 m from agent 0
    gt = pred[:, :, 0].copy()
    mask = np.ones((1, 2, t), bool)
    both = np.ones((1, 2), bool)
    for p_world1, expected in ((0.2, 0.0), (0.8, 1.0)):
        prob = np.array([[[1 - p_world1, p_world1]] * 2])
        acc = MetricAccumulator()
        acc.update(pred, prob, gt, mask, np.array([0]), both, both)
        r = acc.compute()
        assert r["overlap_rate"] == expected
        assert r["overlap_rate_scored"] == expected
        assert r["overlap_rate_all_worlds"] == 0.5
        assert r["gt_overlap_rate"] == 0.0


def test_update_batch_maps_agent_frame_to_world():
    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene

    batch = collate([scene_to_features(make_synthetic_scene(num_agents=6, num_lanes=40, seed=s)) for s in (1, 2)])
    perfect = batch.fut[:, :, None]  # K = 1, exactly the ground truth
    acc = MetricAccumulator()
    acc.update_batch(batch, perfect, torch.ones(perfect.shape[:3]))
    r = acc.compute()
    assert r["num_scenes"] == 2
    for key in ("minADE_6", "minFDE_1", "all_predicted_minFDE_6", "world_minFDE_6", "brierFDE_6"):
        assert r[key] == pytest.approx(0.0, abs=1e-4), key
    # a 3 m sideways offset in every agent frame is a 3 m error in the world frame
    shifted = perfect + torch.tensor([0.0, 3.0])
    acc.reset()
    acc.update_batch(batch, shifted, None)
    assert acc.compute()["all_predicted_minFDE_6"] == pytest.approx(3.0, abs=1e-4)


def test_bad_input_is_refused():
    acc = MetricAccumulator()
    with pytest.raises(ValueError, match="pred must be"):
        acc.update(np.zeros((1, 2, 6, 2)), None, np.zeros((1, 2, 6, 2)), np.ones((1, 2, 6), bool), [0], [[1, 0]], [[1, 1]])
    pred = np.zeros((1, 2, 1, 3, 2))
    pred[0, 0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        acc.update(pred, None, np.zeros((1, 2, 3, 2)), np.ones((1, 2, 3), bool), [0], [[True, False]], [[True, True]])
    with pytest.raises(ValueError, match="ks"):
        MetricAccumulator(ks=(0,))
