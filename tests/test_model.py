"""Behaviour of the FIMP network (fimp.model): masking, leakage, invariance, matching, switches."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fimp.data.features import Batch, collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.model import FIMP, FIMPConfig
from fimp.model.layers import CrossAttentionBlock, PairAttentionBlock
from fimp.model.matching import candidate_mask, pairwise_affinity, select_topk
from fimp.train.loss import model_loss

#: a tiny but complete network (every module present, every layer kind at least once)
TINY = FIMPConfig(
    hidden=32,
    heads=4,
    ffn_ratio=2,
    dropout=0.0,
    num_modes=3,
    num_zones=5,
    encoder_layers=1,
    history_agent_layers=2,
    future_agent_layers=2,
    temporal_layers=1,
    top_k=3,
    num_history=20,
    num_future=30,
)


def _scene(seed: int = 0, agents: int = 7, lanes: int = 40, **kw):
    return make_synthetic_scene(num_agents=agents, num_lanes=lanes, seed=seed, **kw)


def _batch(*scenes) -> Batch:
    return collate([scene_to_features(s) for s in scenes])


def _model(cfg: FIMPConfig = TINY, seed: int = 0) -> FIMP:
    torch.manual_seed(seed)
    return FIMP(cfg).eval()


def _run(model: FIMP, batch: Batch):
    with torch.no_grad():
        return model(batch)


def _replace(batch: Batch, **kw) -> Batch:
    return dataclasses.replace(batch, **kw)


def _pad(batch: Batch, agents: int = 2, lanes: int = 3, seed: int = 0) -> Batch:
    """Append padded agent and lane slots filled with garbage (not zeros: padding must be masked)."""
    g = torch.Generator().manual_seed(seed)
    b = batch.num_scenes
    kw = {}
    for f in dataclasses.fields(batch):
        v = getattr(batch, f.name)
        if not isinstance(v, torch.Tensor) or v.dim() < 2:
            continue
        if f.name.startswith("lane_"):
            extra, dim = lanes, 1
        elif v.shape[1] == batch.agent_mask.shape[1]:
            extra, dim = agents, 1
        else:
            continue
        shape = list(v.shape)
        shape[dim] = extra
        if v.dtype == torch.bool:
            fill = torch.rand(shape, generator=g) > 0.5
        elif v.dtype.is_floating_point:
            fill = (torch.rand(shape, generator=g) * 40 - 20).to(v.dtype)
        else:
            fill = torch.randint(0, 2, shape, generator=g).to(v.dtype)
        kw[f.name] = torch.cat([v, fill], dim)
    kw["agent_mask"] = torch.cat([batch.agent_mask, torch.zeros(b, agents, dtype=torch.bool)], 1)
    kw["lane_mask"] = torch.cat([batch.lane_mask, torch.zeros(b, lanes, dtype=torch.bool)], 1)
    return _replace(batch, **kw)


def _close(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-4) -> None:
    assert torch.allclose(a, b, atol=atol, rtol=1e-4), float((a - b).abs().max())


def _assert_same_outputs_and_grads(batch, out_a, grads_a, out_b, grads_b) -> None:
    """Two computations of one function: same loc / prob on real agents, same gradients (relative)."""
    am = batch.agent_mask
    _close(out_a.loc[am], out_b.loc[am], atol=1e-5)
    _close(out_a.prob[am], out_b.prob[am], atol=1e-5)
    assert grads_b.keys() == grads_a.keys()
    for name in grads_b:
        scale = float(grads_b[name].abs().max()) + 1e-6
        assert float((grads_a[name] - grads_b[name]).abs().max()) <= 1e-4 * scale + 1e-7, name


# --------------------------------------------------------------------------- shapes and masks


def test_output_shapes_and_values():
    cfg = TINY
    batch = _batch(_scene(0), _scene(1, agents=5))
    out = _run(_model(), batch)
    b, n = batch.agent_mask.shape
    assert out.loc.shape == (b, n, cfg.num_modes, cfg.num_future, 2)
    assert out.scale.shape == out.loc.shape
    assert out.pred_error.shape == out.prob.shape == (b, n, cfg.num_modes)
    assert out.topk_index.shape == (b, cfg.num_modes, cfg.num_zones, n, cfg.top_k)
    assert out.match_mask.shape == out.affinity.shape == (b, cfg.num_modes, cfg.num_zones, n, n)
    real = batch.agent_mask
    assert torch.isfinite(out.loc[real]).all() and torch.isfinite(out.scale[real]).all()
    assert (out.scale[real] >= cfg.min_scale - 1e-7).all() and (out.scale > 0).all()
    assert (out.pred_error >= 0).all()
    _close(out.prob.sum(-1), torch.ones(b, n))
    # softmin: the mode with the smallest predicted error is the most probable
    assert torch.equal(out.prob[real].argmax(-1), out.pred_error[real].argmin(-1))
    # the confidence and the locations depend on the input (no collapsed head)
    assert out.pred_error[real].std() > 1e-4 and out.loc[real].std(0).mean() > 1e-4
    world = out.world(batch)
    assert world.dtype == torch.float64 and world.shape == out.loc.shape


def test_padded_agents_and_lanes_do_not_change_real_outputs():
    batch = _batch(_scene(0), _scene(1, agents=5))
    model = _model()
    ref = _run(model, batch)
    padded = _pad(batch, agents=3, lanes=5)
    out = _run(model, padded)
    n = batch.agent_mask.shape[1]
    for name in ("loc", "scale", "pred_error"):
        _close(getattr(out, name)[:, :n][batch.agent_mask], getattr(ref, name)[batch.agent_mask])
    # a padded agent is never chosen as a future partner
    idx = out.topk_index
    assert ((idx < n) | (idx == -1)).all()
    assert not out.match_mask[..., n:].any()


def test_batch_of_two_scenes_equals_each_alone():
    s0, s1 = _scene(0, agents=8, lanes=50), _scene(1, agents=5, lanes=30)
    model = _model()
    both = _run(model, _batch(s0, s1))
    for k, s in enumerate((s0, s1)):
        alone_batch = _batch(s)
        alone = _run(model, alone_batch)
        n = alone_batch.agent_mask.shape[1]
        _close(both.loc[k, :n], alone.loc[0])
        _close(both.pred_error[k, :n], alone.pred_error[0])
        # the selected partners are the same agents and always of the same scene
        got = both.topk_index[k, ..., :n, :]
        want = alone.topk_index[0]
        kk = want.shape[-1]
        assert torch.equal(got[..., :kk].sort(-1).values, want.sort(-1).values)
        assert (got[..., kk:] == -1).all()


def _transform_scene(scene, angle: float, shift: tuple[float, float]):
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    a = scene.agents
    pos = a.position @ rot.T + np.asarray(shift)
    pos[~a.valid] = 0.0
    heading = np.where(a.heading_valid, a.heading + angle, a.heading).astype(np.float32)
    agents = dataclasses.replace(a, position=pos, heading=heading)
    lanes = dataclasses.replace(
        scene.lanes, start=scene.lanes.start @ rot.T + np.asarray(shift), end=scene.lanes.end @ rot.T + np.asarray(shift)
    )
    return dataclasses.replace(scene, agents=agents, lanes=lanes)


#: every opt-in lane option on (tests/test_lane_options.py tests them one by one)
LANE_OPTIONS = {"lane_features": "scaled", "lane_distance_bias": True, "lane_context": True}


@pytest.mark.parametrize("lane_options", [{}, LANE_OPTIONS], ids=["eq7", "lane-options"])
@pytest.mark.parametrize("with_heading", [False, True])
def test_se2_invariance_of_whole_scene(with_heading, lane_options):
    scene = _scene(3, agents=8, with_heading=with_heading)
    moved = _transform_scene(scene, angle=2.1, shift=(1234.5, -987.25))
    model = _model(dataclasses.replace(TINY, **lane_options))
    b0, b1 = _batch(scene), _batch(moved)
    o0, o1 = _run(model, b0), _run(model, b1)
    _close(o0.loc, o1.loc, atol=2e-3)
    _close(o0.pred_error, o1.pred_error, atol=2e-3)
    # world-frame outputs move with the scene
    c, s = math.cos(2.1), math.sin(2.1)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    w0 = o0.world(b0) @ rot.T + torch.tensor([1234.5, -987.25], dtype=torch.float64)
    assert torch.allclose(w0, o1.world(b1), atol=5e-3)


def test_se2_invariance_at_batch_level():
    """Rotating/translating the scene-frame tensors directly: outputs must not change."""
    batch = _batch(_scene(4, agents=8), _scene(5, agents=6))
    ang, t = 0.9, torch.tensor([30.0, -12.0])
    c, s = math.cos(ang), math.sin(ang)
    rot = torch.tensor([[c, -s], [s, c]])

    def tf(x):
        return x @ rot.T + t

    moved = _replace(
        batch,
        pos=tf(batch.pos),
        heading=batch.heading + ang,
        lane_start=tf(batch.lane_start),
        lane_end=tf(batch.lane_end),
    )
    for matching, lane_options in (("affinity", {}), ("nearest", {}), ("radius", {}), ("affinity", LANE_OPTIONS)):
        model = _model(dataclasses.replace(TINY, matching=matching, **lane_options))
        o0, o1 = _run(model, batch), _run(model, moved)
        m = batch.agent_mask
        _close(o0.loc[m], o1.loc[m], atol=1e-3)
        _close(o0.pred_error[m], o1.pred_error[m], atol=1e-3)


def test_isolated_agent_and_empty_lane_set_give_finite_outputs():
    batch = _batch(_scene(0, agents=4))
    pos = batch.pos.clone()
    pos[0, 3] = torch.tensor([5000.0, 5000.0])  # far from every agent and every lane
    moved = _replace(batch, pos=pos)
    out = _run(_model(), moved)
    assert torch.isfinite(out.loc).all() and torch.isfinite(out.pred_error).all()
    # no lanes at all in the scene
    nolanes = _replace(batch, lane_mask=torch.zeros_like(batch.lane_mask))
    out = _run(_model(), nolanes)
    assert torch.isfinite(out.loc).all()


@pytest.mark.parametrize("fast", [False, True])
def test_attention_blocks_leave_queries_without_keys_unchanged(fast):
    torch.manual_seed(0)
    blk = CrossAttentionBlock(16, 4, 2, 0.0).eval()
    blk.fast = fast
    x, keys = torch.randn(3, 2, 16), torch.randn(3, 5, 16)
    mask = torch.tensor([[1, 0, 1, 0, 0], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    y = blk(x, keys, mask)
    assert torch.equal(y[1], x[1]) and not torch.allclose(y[0], x[0])
    # masked keys do not matter
    keys2 = keys.clone()
    keys2[0, 1] = 100.0
    _close(blk(x, keys2, mask), y)

    pair = PairAttentionBlock(16, 4, 2, 0.0).eval()
    pair.fast = fast
    xp, rel = torch.randn(1, 2, 3, 16), torch.randn(1, 3, 3, 4)
    pm = torch.tensor([[[0, 1, 1], [0, 0, 0], [1, 0, 0]]], dtype=torch.bool)[:, None]
    yp = pair(xp, rel, pm)
    assert torch.equal(yp[:, :, 1], xp[:, :, 1]) and torch.isfinite(yp).all()


@pytest.mark.parametrize("fast", [False, True])
def test_pair_attention_equals_naive_pairwise_keys(fast):
    """Both paths (plain Eq. 13 and the decomposed keys W(MLP(x_j) + MLP(rel_ij))) equal an
    explicit per-pair computation."""
    torch.manual_seed(1)
    blk = PairAttentionBlock(16, 4, 2, 0.0).eval()
    blk.fast = fast
    x, rel = torch.randn(2, 3, 5, 16), torch.randn(2, 5, 5, 4)
    mask = torch.rand(2, 3, 5, 5) > 0.3
    bias = torch.randn(2, 3, 5, 5)
    y = blk(x, rel, mask, bias)
    # naive: keys [B, G, i, j, C]
    with torch.no_grad():
        pairs = blk.src(x)[:, :, None, :, :] + blk.rel(rel)[:, None]
        k, v = blk.kv(pairs).chunk(2, -1)
        q = blk.q(blk.norm_q(x))
        h, d = 4, 4
        qh = q.reshape(2, 3, 5, h, d)
        kh, vh = k.reshape(2, 3, 5, 5, h, d), v.reshape(2, 3, 5, 5, h, d)
        logit = torch.einsum("bgihd,bgijhd->bgihj", qh, kh) / math.sqrt(d) + bias[:, :, :, None, :]
        logit = logit.masked_fill(~mask[:, :, :, None, :], float("-inf"))
        att = torch.nan_to_num(torch.softmax(logit, -1))
        msg = torch.einsum("bgihj,bgijhd->bgihd", att, vh).reshape(2, 3, 5, 16)
        z = x + blk.out(msg)
        z = z + blk.ffn(blk.norm2(z))
        has = mask.any(-1, keepdim=True)
        want = torch.where(has, z, x)
    _close(y, want, atol=1e-5)


# --------------------------------------------------------------------------- affinity and top-k


def test_affinity_decomposition_equals_naive_distance():
    torch.manual_seed(0)
    fa = torch.randn(2, 3, 7, 16, dtype=torch.float64)
    naive = -((fa[..., :, None, :] - fa[..., None, :, :]) ** 2).sum(-1)
    assert torch.allclose(pairwise_affinity(fa), naive, atol=1e-10)


def test_in_place_affinity_is_bitwise_the_out_of_place_formula_with_the_same_gradient():
    torch.manual_seed(0)
    fa = torch.randn(2, 5, 9, 32, requires_grad=True)
    ref_in = fa.detach().clone().requires_grad_(True)
    sq = (ref_in * ref_in).sum(-1)
    ref = 2.0 * (ref_in @ ref_in.transpose(-1, -2)) - sq[..., :, None] - sq[..., None, :]
    got = pairwise_affinity(fa)
    assert torch.equal(got, ref)  # float32, not approximately: same operations in the same order
    w = torch.randn_like(ref)
    (got * w).sum().backward()
    (ref * w).sum().backward()
    assert torch.allclose(fa.grad, ref_in.grad, rtol=1e-5, atol=1e-5)


def test_select_topk_equals_brute_force():
    torch.manual_seed(0)
    mask_agents = torch.tensor([[1, 1, 1, 1, 1, 1], [1, 1, 1, 0, 0, 0]], dtype=torch.bool)
    allowed = candidate_mask(mask_agents)[:, None]  # [B, 1, N, N]
    score = torch.randn(2, 4, 6, 6)
    mask, idx = select_topk(score, allowed, 3)
    for b in range(2):
        for g in range(4):
            for i in range(6):
                cand = [j for j in range(6) if allowed[b, 0, i, j]]
                want = sorted(sorted(cand, key=lambda j: -float(score[b, g, i, j]))[:3])
                got = sorted(int(j) for j in idx[b, g, i] if j >= 0)
                assert got == want, (b, g, i)
                assert sorted(torch.nonzero(mask[b, g, i]).flatten().tolist()) == want
                assert i not in got


def test_model_topk_is_brute_force_over_its_affinity():
    batch = _batch(_scene(0, agents=8), _scene(1, agents=3))
    out = _run(_model(), batch)
    aff, idx = out.affinity, out.topk_index
    b, m, z, n, k = idx.shape
    counts = batch.agent_mask.sum(1)
    for bb in range(b):
        nb = int(counts[bb])
        for mm in range(m):
            for zz in range(z):
                for i in range(n):
                    got = sorted(int(j) for j in idx[bb, mm, zz, i] if j >= 0)
                    if i >= nb:
                        assert got == []  # padded agents select nothing
                        continue
                    cand = [j for j in range(nb) if j != i]  # same scene, real, not self
                    want = sorted(sorted(cand, key=lambda j: -float(aff[bb, mm, zz, i, j]))[: TINY.top_k])
                    assert got == want
                    assert len(got) == min(TINY.top_k, nb - 1)


def test_nearest_matching_selects_closest_agents():
    batch = _batch(_scene(2, agents=8))
    out = _run(_model(dataclasses.replace(TINY, matching="nearest")), batch)
    d = torch.cdist(batch.pos[0], batch.pos[0])
    for i in range(8):
        want = sorted(sorted((j for j in range(8) if j != i), key=lambda j: float(d[i, j]))[: TINY.top_k])
        assert sorted(out.topk_index[0, 0, 0, i].tolist()) == want
    assert out.affinity is None


def test_radius_matching_uses_neighbours_within_radius():
    batch = _batch(_scene(2, agents=8))
    cfg = dataclasses.replace(TINY, matching="radius", match_radius=20.0)
    out = _run(_model(cfg), batch)
    d = torch.cdist(batch.pos[0], batch.pos[0])
    want = (d <= 20.0) & ~torch.eye(8, dtype=torch.bool)
    assert torch.equal(out.match_mask[0, 0, 0], want) and out.topk_index is None


def test_gradients_reach_affinity_projection():
    batch = _batch(_scene(0), _scene(1, agents=5))
    model = _model()
    model.train()
    losses = model_loss(model(batch), batch, model.cfg)
    losses["loss"].backward()
    matching = model.future.matching
    for mod in (matching.feat, matching.pose):
        for name, p in mod.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert matching.log_scale.grad is not None and matching.log_scale.grad != 0


# --------------------------------------------------------------------------- training


def test_loss_decreases_when_overfitting_one_batch():
    torch.manual_seed(0)
    batch = _batch(_scene(0, agents=5, lanes=30), _scene(1, agents=4, lanes=30))
    model = FIMP(TINY).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    history = []
    for _ in range(30):
        losses = model_loss(model(batch), batch, model.cfg)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        history.append(tuple(float(losses[k].detach()) for k in ("loss", "reg", "cls")))
    assert all(math.isfinite(v) for row in history for v in row)
    (loss0, reg0, cls0), (loss1, reg1, cls1) = history[0], history[-1]
    assert reg1 < 0.6 * reg0 and cls1 < cls0 and loss1 < 0.8 * loss0, history[::5]


# --------------------------------------------------------------------------- ablation switches


def _count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


@pytest.mark.parametrize(
    "field,value,attrs",
    [
        ("history_agent_lane", False, ["history.lane"]),
        ("history_agent_agent", False, ["history.agent"]),
        ("future_agent_lane", False, ["future.lane"]),
        ("future_agent_agent", False, ["future.agent", "future.matching.feat", "future.matching.pose"]),
        ("matching", "none", ["future.agent", "future.matching"]),
        ("matching", "nearest", ["future.matching.feat", "future.matching.pose"]),
        ("matching", "radius", ["future.matching.feat", "future.matching.pose"]),
        ("agent_type_embedding", True, []),
    ],
)
def test_each_switch_changes_modules_and_output(field, value, attrs):
    batch = _batch(_scene(0), _scene(1, agents=5))
    full = _model(TINY)
    cfg = dataclasses.replace(TINY, **{field: value})
    other = _model(cfg)
    modules = dict(full.named_modules())
    others = dict(other.named_modules())
    for a in attrs:
        assert a in modules and a not in others, a
    if field == "agent_type_embedding":
        assert _count(other) > _count(full)
    else:
        assert _count(other) < _count(full)
    # same seed, so shared modules have the same weights; the output must still differ
    diff = (_run(full, batch).loc - _run(other, batch).loc)[batch.agent_mask].abs().max()
    assert diff > 1e-4


def test_lane_switches_off_removes_lane_encoder():
    cfg = dataclasses.replace(TINY, history_agent_lane=False, future_agent_lane=False)
    model = _model(cfg)
    assert not hasattr(model, "lanes")
    out = _run(model, _batch(_scene(0)))
    assert torch.isfinite(out.loc).all()


def test_num_zones_must_divide_future():
    with pytest.raises(ValueError, match="num_zones=7 must divide num_future=30"):
        FIMPConfig(num_zones=7)
    for z in (1, 3, 6, 10):
        cfg = dataclasses.replace(TINY, num_zones=z)
        out = _run(_model(cfg), _batch(_scene(0, agents=4)))
        assert out.loc.shape[3] == 30 and out.match_mask.shape[2] == z


def test_config_roundtrip_presets_and_errors():
    for name in ("paper", "small", "paper-av2", "small-av2"):
        cfg = FIMPConfig.preset(name)
        assert FIMPConfig.from_dict(cfg.to_dict()) == cfg
    paper, small, av2 = FIMPConfig.preset("paper"), FIMPConfig.preset("small"), FIMPConfig.preset("paper-av2")
    assert (paper.hidden, paper.heads, paper.top_k, paper.num_zones, paper.dropout) == (128, 8, 10, 5, 0.1)
    assert (paper.num_history, paper.num_future) == (20, 30) and small.hidden == 64
    assert (av2.num_history, av2.num_future) == (50, 60)
    with pytest.raises(ValueError, match="unknown FIMPConfig keys: hiden"):
        FIMPConfig.from_dict({"hiden": 3})
    with pytest.raises(ValueError, match="unknown FIMP preset"):
        FIMPConfig.preset("huge")
    with pytest.raises(ValueError, match="matching"):
        FIMPConfig(matching="closest")


def test_wrong_horizon_batch_is_refused():
    model = _model(dataclasses.replace(TINY, num_history=50, num_future=60))
    with pytest.raises(ValueError, match="20 history / 30 future"):
        model(_batch(_scene(0, agents=3)))


@pytest.mark.parametrize("fast", [False, True])
def test_cross_attention_equals_standard_multihead_attention(fast):
    """The query-side absorption of the K/V projections is exact standard MHA."""
    torch.manual_seed(2)
    blk = CrossAttentionBlock(16, 4, 2, 0.0).eval()
    blk.fast = fast
    proj = torch.nn.Linear(16, 16)
    x, hidden = torch.randn(3, 2, 16), torch.randn(3, 6, 16)
    mask = torch.rand(3, 6) > 0.3
    mask[:, 0] = True
    y = blk(x, hidden, mask, proj)
    with torch.no_grad():
        keys = proj(hidden)
        k, v = blk.kv(keys).chunk(2, -1)
        q = blk.q(blk.norm_q(x))
        qh, kh, vh = q.reshape(3, 2, 4, 4), k.reshape(3, 6, 4, 4), v.reshape(3, 6, 4, 4)
        logit = torch.einsum("rqhd,rkhd->rhqk", qh, kh) / 2.0
        logit = logit.masked_fill(~mask[:, None, None, :], float("-inf"))
        msg = torch.einsum("rhqk,rkhd->rqhd", torch.softmax(logit, -1), vh).reshape(3, 2, 16)
        z = x + blk.out(msg)
        want = z + blk.ffn(blk.norm2(z))
    _close(y, want, atol=1e-5)


def test_zone_gru_equals_nn_gru_on_repeated_inputs():
    from fimp.model.future import zone_gru

    torch.manual_seed(3)
    gru = torch.nn.GRU(8, 8, batch_first=True)
    x, h0 = torch.randn(4, 3, 8), torch.randn(4, 8)
    want = gru(x.repeat_interleave(2, 1), h0[None])[0]
    with torch.no_grad():
        got = zone_gru(gru, x, h0, 2, fast=True)  # the loop path
    _close(got, want, atol=1e-6)
    _close(zone_gru(gru, x, h0, 2, fast=True), want, atol=1e-6)  # the autograd path
    _close(zone_gru(gru, x, h0, 2), want, atol=1e-6)  # the plain path
    # gradients of the loop (fast, under autograd) and of nn.GRU on the repeated inputs agree
    g = torch.randn(want.shape)
    grads = []
    for fast in (False, True):
        xi, hi = x.clone().requires_grad_(), h0.clone().requires_grad_()
        gru.zero_grad(set_to_none=True)
        (zone_gru(gru, xi, hi, 2, fast=fast) * g).sum().backward()
        grads.append([xi.grad, hi.grad, *(p.grad for p in gru.parameters())])
    for a, b in zip(*grads, strict=True):
        _close(a, b, atol=1e-5)


@pytest.mark.parametrize("steps,repeat", [(5, 6), (1, 5), (3, 1)])
def test_zone_gru_kernel_equals_nn_gru_and_passes_gradcheck(steps, repeat):
    """The C kernel of the GRU gates (the default under autograd where it builds) gives nn.GRU's
    outputs and gradients on the repeated inputs, in float64 and in float32 (its polynomial exp),
    also where the gates saturate (pre-activations of +-60), passes a float64 gradcheck, and is
    the path that ran."""
    from fimp.model import kernels
    from fimp.model.future import _GRUKernel, zone_gru

    if kernels.kernel("gru") is None:
        pytest.skip("no C compiler here: the GRU loop runs its PyTorch version")
    torch.manual_seed(11)
    for dtype, atol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        gru = torch.nn.GRU(8, 8, batch_first=True).to(dtype)
        for gain in (1.0, 20.0):  # 20: gates saturate at both ends (sigmoid -> 0 / 1, tanh -> -1 / 1)
            x = (torch.randn(37, steps, 8, dtype=dtype) * gain).requires_grad_()
            h0 = torch.randn(37, 8, dtype=dtype, requires_grad=True)
            got = zone_gru(gru, x, h0, repeat, fast=True)
            assert type(got.grad_fn).__name__ == _GRUKernel.__name__ + "Backward"
            want = gru(x.repeat_interleave(repeat, 1), h0[None])[0]
            assert torch.isfinite(got).all()
            _close(got, want, atol=atol)
            g = torch.randn(want.shape, dtype=dtype)
            inputs = (x, h0, *gru.parameters())
            for a, b in zip(torch.autograd.grad((got * g).sum(), inputs), torch.autograd.grad((want * g).sum(), inputs),
                            strict=True):  # relative to the gradient's size (the weights' sum over 37 rows)
                assert float((a - b).abs().max()) <= atol * float(b.abs().max())
    gru = torch.nn.GRU(3, 3, batch_first=True).double()
    x, h0 = torch.randn(5, steps, 3, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64)
    params = tuple(gru.parameters())

    def fn(x, h0, *p):
        w_ih, w_hh, b_ih, b_hh = p
        gi = torch.nn.functional.linear(x, w_ih, b_ih)
        return _GRUKernel.apply(gi, h0, w_hh, b_hh, repeat)

    assert torch.autograd.gradcheck(fn, (x.requires_grad_(), h0.requires_grad_(), *params))


def _fimp_expf(x: torch.Tensor) -> torch.Tensor:
    """fimp_expf of kernels/vexp.h in float32 PyTorch ops, one rounding each, in the C order."""
    xc = torch.where(x < -87.0, -87.0, torch.where(x > 88.0, 88.0, x))
    n = (xc * 1.44269504088896341 + 12582912.0) - 12582912.0
    r = xc - n * 0.693359375
    r = r - n * -2.12194440e-4
    p = torch.full_like(x, 1.9875691500e-4)
    for coef in (1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1):
        p = p * r + coef
    p = p * (r * r) + r + 1.0
    two_n = ((n.to(torch.int32) + 127) << 23).view(torch.float32)
    return torch.where(x < -87.0, 0.0, p * two_n)


def _kernel_cc_contracts() -> bool:
    """Whether the kernels' compiler (as fimp.model.kernels picks it) is Clang, which fuses a * b + c
    into one rounding by default (GCC does not under -std=c99)."""
    import shutil
    import subprocess

    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    return "clang" in subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.lower()


@pytest.mark.parametrize("c", [8, 12, 24, 40, 64, 72, 3])
def test_gru_kernel_float_equals_its_scalar_formula_bit_for_bit(c):
    """The float GRU kernel (vectors of 4 or 8 columns in passes of up to 64, the rest by scalar code)
    gives, bit for bit, the scalar formula of the gates (fimp_expf's steps, 1 / (1 + e^-x),
    1 - 2 / (1 + e^2x), n + z (h - n)) in float32 PyTorch ops, on the strided rows zone_gru passes and
    at the exp's clamps (-87 / 88, also for 2x), and its backward the plain products (built by Clang,
    whose fused multiply-adds round once: to 1e-5); a NaN pre-activation stays NaN; and zone_gru on
    the kernel equals nn.GRU at these widths."""
    from fimp.model import kernels
    from fimp.model.future import _GRUKernel, zone_gru
    from fimp.model.layers import _kernel_fn

    if kernels.kernel("gru") is None:
        pytest.skip("no C compiler here: the GRU loop runs its PyTorch version")
    fused = _kernel_cc_contracts()

    def same(got: torch.Tensor, ref: torch.Tensor) -> bool:
        if fused:
            return torch.allclose(got, ref, rtol=1e-5, atol=1e-5)
        return torch.equal(got.view(torch.int32), ref.view(torch.int32))

    g = torch.Generator().manual_seed(c)
    rows, s, f32 = 21, 3, torch.float32
    for gain in (1.0, 30.0):
        gi = torch.randn(rows, s, 3 * c, generator=g) * gain
        gh = torch.randn(rows, 3 * c, generator=g) * gain
        special = torch.tensor([100.0, -100.0, 87.5, -87.0, -87.01, 88.0, 88.3, -43.5, -43.49, 44.0, 44.1, 0.0])
        gi.view(-1)[: len(special)], gh.view(-1)[: len(special)] = special, 0.0
        k = min(len(special), 3 * c)
        gi[1, 1, -k:], gh[1, -k:] = special[:k], 0.0  # the last columns (the scalar tail where c % 8)
        out = torch.randn(rows, s, c, generator=g)  # hp = out[:, 0], h' written to out[:, 1]
        save = torch.empty(rows, 4 * c)
        _kernel_fn("gru", "fimp_gru_forward", f32)(gi[:, 1].data_ptr(), s * 3 * c, gh.data_ptr(), out[:, 0].data_ptr(),
                                                     s * c, rows, c, out[:, 1].data_ptr(), s * c, save.data_ptr())
        a, b, hp = gi[:, 1], gh, out[:, 0]
        rg = 1.0 / (1.0 + _fimp_expf(-(a[:, :c] + b[:, :c])))
        zg = torch.ones(rows, c) / (1.0 + _fimp_expf(-(a[:, c:2 * c] + b[:, c:2 * c])))
        hn = b[:, 2 * c:]
        n = 1.0 - torch.full((rows, c), 2.0) / (1.0 + _fimp_expf(2.0 * (a[:, 2 * c:] + rg * hn)))
        want = n + zg * (hp - n)
        assert same(out[:, 1], want)
        assert same(save, torch.cat([rg, zg, n, hn], 1))
        # backward of the step: dh' = go + carry, the gate gradients as the plain products, dgi written / added
        go, carry0 = torch.randn(rows, s, c, generator=g), torch.randn(rows, c, generator=g)
        dgi0 = torch.randn(rows, s, 3 * c, generator=g)
        for add in (0, 1):
            carry, dgh, dgi = carry0.clone(), torch.empty(rows, 3 * c), dgi0.clone()
            _kernel_fn("gru", "fimp_gru_backward", f32)(go[:, 2].data_ptr(), s * c, carry.data_ptr(), save.data_ptr(),
                                                          hp.data_ptr(), s * c, rows, c, dgh.data_ptr(),
                                                          dgi[:, 1].data_ptr(), s * 3 * c, add)
            dh = go[:, 2] + carry0
            dan = dh * (1 - zg) * (1 - n * n)
            dar = dan * hn * rg * (1 - rg)
            daz = dh * (hp - n) * zg * (1 - zg)
            want_gi = dgi0[:, 1] + torch.cat([dar, daz, dan], 1) if add else torch.cat([dar, daz, dan], 1)
            for got, ref in ((carry, dh * zg), (dgh, torch.cat([dar, daz, dan * rg], 1)), (dgi[:, 1], want_gi),
                             (dgi[:, 0], dgi0[:, 0])):  # the other zone's slice untouched
                assert same(got, ref)
    gi = torch.zeros(2, 3 * c)
    gi[0, 0] = gi[1, c - 1] = float("nan")
    out, save = torch.empty(2, c), torch.empty(2, 4 * c)
    zh, zp = torch.zeros(2, 3 * c), torch.zeros(2, c)  # held: a temporary's memory may be reused before the call
    _kernel_fn("gru", "fimp_gru_forward", f32)(gi.data_ptr(), 3 * c, zh.data_ptr(), zp.data_ptr(), c, 2, c,
                                                 out.data_ptr(), c, save.data_ptr())
    assert out[0, 0].isnan() and out[1, c - 1].isnan() and int(out.isnan().sum()) == 2
    # the autograd path at this width: nn.GRU's outputs and gradients
    torch.manual_seed(c)
    gru = torch.nn.GRU(c, c, batch_first=True)
    x, h0 = torch.randn(37, 2, c, requires_grad=True), torch.randn(37, c, requires_grad=True)
    got = zone_gru(gru, x, h0, 3, fast=True)
    assert type(got.grad_fn).__name__ == _GRUKernel.__name__ + "Backward"
    want = gru(x.repeat_interleave(3, 1), h0[None])[0]
    _close(got, want, atol=1e-5)
    w = torch.randn(want.shape)
    inputs = (x, h0, *gru.parameters())
    for a, b in zip(torch.autograd.grad((got * w).sum(), inputs), torch.autograd.grad((want * w).sum(), inputs),
                    strict=True):
        assert float((a - b).abs().max()) <= 1e-5 * float(b.abs().max())


def test_self_attention_paths_agree():
    """The training (matmul) and inference (fused) paths of the temporal block are the same function."""
    from fimp.model.layers import SelfAttentionBlock

    torch.manual_seed(4)
    blk = SelfAttentionBlock(16, 4, 2, 0.0).eval()
    x, pos = torch.randn(6, 5, 16), torch.randn(5, 16)
    with torch.no_grad():
        plain = blk(x, None, pos)
    blk.fast = True
    with torch.no_grad():
        fused = blk(x, None, pos)
    _close(fused, plain, atol=1e-5)
    _close(blk(x, None, pos), plain, atol=1e-5)  # matmul path under autograd


def test_masked_self_attention_matmul_path_equals_fused_kernel():
    """Masked self-attention (the motion encoder's): the fast path's batched-matmul attention under
    autograd gives the plain (fused kernel) outputs and gradients, ``forward`` and ``forward_last``."""
    from fimp.model.layers import SelfAttentionBlock

    torch.manual_seed(6)
    blk = SelfAttentionBlock(16, 4, 2, 0.0).eval()
    x, pos = torch.randn(7, 6, 16), torch.randn(6, 16)
    mask = torch.rand(7, 6) > 0.5
    mask[:, -1] = True  # every sequence keeps an attendable key (the token)
    for last in (False, True):
        results = []
        for fast in (False, True):
            blk.fast = fast
            blk.zero_grad(set_to_none=True)
            xi = x.clone().requires_grad_()
            y = blk.forward_last(xi, mask, pos) if last else blk(xi, mask, pos)
            (y * torch.linspace(-1, 1, y.numel()).view(y.shape)).sum().backward()
            results.append((y.detach(), [xi.grad, *(p.grad for p in blk.parameters())]))
        (y0, g0), (y1, g1) = results
        _close(y1, y0, atol=1e-5)
        for a, b in zip(g0, g1, strict=True):
            _close(b, a, atol=1e-5)


@pytest.mark.parametrize("kernel", [False, True])
def test_fast_dropout_uses_exact_probability(kernel, monkeypatch):
    """The fast CPU dropout drops with probability p itself (it used p rounded to 1/256: 0.1016),
    by its PyTorch version and by the C kernel ``dropout.c`` (checked to be the path that ran)."""
    from fimp.model import kernels, layers
    from fimp.model.layers import Dropout

    if kernel and kernels.kernel("dropout") is None:
        pytest.skip("no C compiler here: dropout runs its PyTorch version")
    if not kernel:
        monkeypatch.setattr(layers, "_use_kernel", lambda *args: False)
    torch.manual_seed(5)
    d = Dropout(0.1)
    d.fast = True
    x = torch.ones(4_000_000)
    assert torch.equal(d.eval()(x), x)
    y = d.train()(x)
    dropped = float((y == 0).float().mean())
    assert abs(dropped - 0.1) < 5e-4  # 3.3 sigma; 0.1016 is 10 sigma away
    assert abs(float(y.mean()) - 1.0) < 2e-3  # unbiased
    assert torch.equal(y[y != 0], torch.full_like(y[y != 0], 1 / 0.9))
    for p in (0.3, 0.05):
        dp = Dropout(p)
        dp.fast = True
        assert abs(float((dp.train()(x) == 0).float().mean()) - p) < 1e-3
    z = Dropout(0.0).train()
    z.fast = True
    assert torch.equal(z(x), x)


def test_dropout_kernel_masks_are_seeded_independent_and_differentiated():
    """The C dropout kernel: torch.manual_seed reproduces its masks, successive calls differ, the
    two elements drawn from one random word are independent, NaN stays NaN (x * mask, as
    F.dropout), an odd length is covered, float64 works, and the backward is the same mask."""
    from fimp.model import kernels
    from fimp.model.layers import Dropout

    if kernels.kernel("dropout") is None:
        pytest.skip("no C compiler here: dropout runs its PyTorch version")
    d = Dropout(0.2).train()
    d.fast = True
    x = torch.randn(1_000_001, requires_grad=True)  # odd: the last element has half a word
    torch.manual_seed(1)
    y = d(x)
    assert type(y.grad_fn).__name__ == "_DropoutKernelBackward"
    torch.manual_seed(1)
    assert torch.equal(d(x), y)
    assert not torch.equal(d(x), y)
    dropped = (y == 0).float()
    assert abs(float(dropped.mean()) - 0.2) < 2e-3
    both = float((dropped[0:-1:2] * dropped[1::2]).mean())  # one word's two halves
    assert abs(both - 0.04) < 1.5e-3  # independent: 0.2 * 0.2 (5 sigma)
    g = torch.randn_like(y)
    (gx,) = torch.autograd.grad(y, x, g)
    assert torch.equal(gx, g * (y != 0) * (2.0**32 / (2**32 - round(0.2 * 2**32))))
    nan = torch.full((9,), float("nan"))
    assert bool(torch.isnan(d(nan)).all())
    y64 = d(torch.ones(1001, dtype=torch.float64))
    assert y64.dtype == torch.float64 and 0 < int((y64 == 0).sum()) < 1001


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dropout_residual_equals_add_of_dropout(dtype):
    """Dropout.residual(x, z) = x + Dropout(z): under the same seed the fused kernel gives the same
    mask and values bit for bit (odd length, NaN kept), the gradient g for x and the masked, scaled
    g for z; in eval mode, without the fast flag and for broadcasting shapes it is the plain add."""
    from fimp.model import kernels
    from fimp.model.layers import Dropout

    if kernels.kernel("dropout") is None:
        pytest.skip("no C compiler here: dropout runs its PyTorch version")
    d = Dropout(0.25).train()
    d.fast = True
    x = torch.randn(3, 50_001, dtype=dtype, requires_grad=True)
    z = torch.randn(3, 50_001, dtype=dtype, requires_grad=True)
    with torch.no_grad():
        z[0, 7] = float("nan")
    torch.manual_seed(3)
    y = d.residual(x, z)
    assert type(y.grad_fn).__name__ == "_DropoutResidualBackward"
    torch.manual_seed(3)
    want = x + d(z)
    assert torch.equal(torch.nan_to_num(y, nan=123.0), torch.nan_to_num(want, nan=123.0))
    assert bool(torch.isnan(y[0, 7]))
    g = torch.randn_like(y)
    gx, gz = torch.autograd.grad(y, (x, z), g)
    wx, wz = torch.autograd.grad(want, (x, z), g)
    assert torch.equal(gx, wx) and torch.equal(gz, wz)
    assert 0.2 < float((gz == 0).to(dtype).mean()) < 0.3
    d.eval()
    assert torch.equal(torch.nan_to_num(d.residual(x, z), nan=1.0), torch.nan_to_num(x + z, nan=1.0))
    d.train()
    d.fast = False
    torch.manual_seed(0)
    y_plain = d.residual(x, z)
    assert type(y_plain.grad_fn).__name__ == "AddBackward0"
    d.fast = True
    b = torch.randn(1, 50_001, dtype=dtype)
    assert type(d.residual(b, z).grad_fn).__name__ == "AddBackward0"  # broadcast: the plain add


def _all_grads(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize(
    "overrides",
    [{}, {"matching": "nearest"}, {"matching": "radius", "match_radius": 20.0}, {"history_agent_lane": False},
     LANE_OPTIONS, {**LANE_OPTIONS, "future_lane_shift": 30.0}],
)
def test_fast_path_equals_plain_paper_maths(overrides):
    """One switch, same function: outputs and every parameter gradient of the plain path and the
    fast path agree (training mode with dropout 0, and eval mode under no_grad).

    In float64: the two paths sum in different orders, and in float32 that rounding alone reaches
    ~1% of a gradient's largest entry on some CPUs (the same test measured 0.1% on one machine and
    1% on another), so a float32 tolerance either fails on a correct fast path or hides a wrong one.
    In float64 the paths agree to ~1e-11 (relative), so the bound below can be tight."""
    cfg = dataclasses.replace(TINY, **overrides)
    batch = _pad(_batch(_scene(0, agents=7), _scene(1, agents=4)))
    batch = dataclasses.replace(batch, **{f.name: getattr(batch, f.name).double() for f in dataclasses.fields(batch)
                                          if torch.is_tensor(getattr(batch, f.name)) and getattr(batch, f.name).is_floating_point()})
    plain, fast = _model(cfg).double(), _model(cfg).double()
    fast.set_fast_path(True)
    assert not plain.fast_path and fast.fast_path
    assert all(getattr(mod, "fast", True) for mod in fast.modules())
    for model in (plain, fast):
        model.train()
        model_loss(model(batch), batch, model.cfg)["loss"].backward()
    outs = [m(batch) for m in (plain, fast)]
    am = batch.agent_mask
    _close(outs[1].loc[am], outs[0].loc[am], atol=1e-8)
    _close(outs[1].scale[am], outs[0].scale[am], atol=1e-8)
    _close(outs[1].pred_error[am], outs[0].pred_error[am], atol=1e-8)
    g_plain, g_fast = _all_grads(plain), _all_grads(fast)
    assert g_plain.keys() == g_fast.keys() and len(g_plain) == len(list(plain.parameters()))
    for name in g_plain:
        scale = float(g_plain[name].abs().max()) + 1e-6
        assert float((g_fast[name] - g_plain[name]).abs().max()) <= 1e-8 * scale + 1e-12, name
    for model in (plain, fast):
        model.eval()
    with torch.no_grad():
        a, b = plain(batch), fast(batch)
    _close(b.loc[am], a.loc[am], atol=1e-8)
    _close(b.prob[am], a.prob[am], atol=1e-8)


def test_delta_location_parametrization_is_a_cumulative_sum():
    batch = _batch(_scene(0, agents=4))
    pos = _run(_model(TINY), batch)
    delta = _run(_model(dataclasses.replace(TINY, loc_parametrization="delta")), batch)
    m = batch.agent_mask
    _close(delta.loc[m], pos.loc[m].cumsum(dim=2), atol=1e-4)  # same weights, summed steps
    with pytest.raises(ValueError, match="loc_parametrization"):
        FIMPConfig(loc_parametrization="velocity")


# --------------------------------------------------------------------------- maps-free, 20-mode data


@pytest.mark.parametrize("zones", [1, 2, 3, 4, 6, 12])
@pytest.mark.parametrize("lanes_on", [True, False])
def test_twenty_modes_twelve_steps_without_lanes(zones, lanes_on):
    """ETH/UCY shape: M = 20, T = 12, Z any divisor of 12, scenes with zero lane segments, lane
    modules on (nothing to attend to) or switched off; finite outputs and a finite loss."""
    cfg = dataclasses.replace(
        TINY, num_modes=20, num_history=8, num_future=12, num_zones=zones,
        history_agent_lane=lanes_on, future_agent_lane=lanes_on,
    )
    scenes = [_scene(s, agents=n, lanes=0, num_history=8, num_future=12) for s, n in ((0, 5), (1, 3))]
    padded = _batch(*scenes)  # collate keeps one (masked) lane slot
    assert not padded.lane_mask.any()
    empty = {f.name: getattr(padded, f.name)[:, :0] for f in dataclasses.fields(padded) if f.name.startswith("lane_")}
    batch = _replace(padded, **empty)  # and a batch with no lane slot at all
    assert batch.lane_mask.shape[1] == 0
    _close(_run(_model(cfg), batch).loc, _run(_model(cfg), padded).loc, atol=1e-6)
    for fast in (False, True):
        model = _model(cfg).set_fast_path(fast)
        out = _run(model, batch)
        am = batch.agent_mask
        assert out.loc.shape == (2, batch.agent_mask.shape[1], 20, 12, 2)
        assert torch.isfinite(out.loc[am]).all() and torch.isfinite(out.scale[am]).all()
        assert torch.allclose(out.prob[am].sum(-1), torch.ones(int(am.sum())))
        assert out.topk_index.shape[:3] == (2, 20, zones)
        model.train()
        loss = model_loss(model(batch), batch, cfg)["loss"]
        loss.backward()
        assert torch.isfinite(loss)
    if lanes_on:  # lanes present or not: with no lane at all the lane modules change nothing
        model = _model(cfg)
        off = _model(dataclasses.replace(cfg, history_agent_lane=False, future_agent_lane=False))
        off.load_state_dict({k: v for k, v in model.state_dict().items() if k in off.state_dict()})
        _close(_run(off, batch).loc[batch.agent_mask], _run(model, batch).loc[batch.agent_mask], atol=1e-5)


@pytest.mark.parametrize("agents", [(1,), (2, 1), (3,), (4, 2), (9, 5)])
@pytest.mark.parametrize("grad", [False, True])
def test_listed_future_interaction_equals_dense(agents, grad, monkeypatch):
    """Future agent-agent over the gathered top-k partner lists computes what the dense [N, N]
    block computes, outputs and gradients, at N <= k (k = 3 here), N > k and one agent."""
    from fimp.model.future import FutureDecoder

    batch = _pad(_batch(*(_scene(s, agents=n) for s, n in enumerate(agents))))
    results = []
    for listed in (False, True):
        monkeypatch.setattr(FutureDecoder, "_listed", lambda self, *a, listed=listed: listed)
        model = _model().set_fast_path(True)
        model.train(grad)
        with torch.set_grad_enabled(grad):
            out = model(batch)
            grads = {}
            if grad:
                model_loss(out, batch, model.cfg)["loss"].backward()
                grads = _all_grads(model)
        results.append((out, grads))
    (dense, g_dense), (lists, g_lists) = results
    _assert_same_outputs_and_grads(batch, lists, g_lists, dense, g_dense)


def test_future_interaction_lists_only_where_cheaper():
    """Without autograd the dense block runs for small scenes and the lists for large ones (the
    crossover N = k * C / heads); under autograd always the lists."""
    model = _model().set_fast_path(True)
    fut = model.future
    k, c, h = model.cfg.top_k, model.cfg.hidden, model.cfg.heads
    n_cross = k * c // h
    with torch.no_grad():
        assert not fut._listed(n_cross - 1, k, torch.Size([1, n_cross - 1]))
        assert fut._listed(n_cross + 1, k, torch.Size([1, n_cross + 1]))
    assert fut._listed(3, k, torch.Size([1, 3]))


def _grad_run(model: FIMP, batch: Batch, grad: bool):
    model.train(grad)
    with torch.set_grad_enabled(grad):
        out = model(batch)
        grads = {}
        if grad:
            model_loss(out, batch, model.cfg)["loss"].backward()
            grads = _all_grads(model)
    return out, grads


#: a history radius that leaves some agents of the synthetic scenes out of each other's reach
NEAR = dataclasses.replace(TINY, agent_radius=12.0)


@pytest.mark.parametrize("agents", [(1,), (2, 1), (3,), (4, 2), (9, 5), (24,)])
@pytest.mark.parametrize("grad", [False, True])
@pytest.mark.parametrize("absorb", [False, True])
def test_listed_history_interaction_equals_dense(agents, grad, absorb, monkeypatch):
    """History agent-agent over each agent's neighbour list (radius-limited, padded to the largest
    count) computes what the dense masked [N, N] block computes, outputs and gradients, with the
    per-pair K/V or the absorbed projections, at one agent, few and many, including agents
    beyond the radius and padded slots."""
    from fimp.data.geometry import agent_neighbours
    from fimp.model.history import HistoryEncoder

    batch = _pad(_batch(*(_scene(s, agents=n) for s, n in enumerate(agents))))
    am = batch.agent_mask
    near = agent_neighbours(batch.pos, am, NEAR.agent_radius)
    if max(agents) >= 9:  # the radius must matter: some real pairs in reach and some beyond it
        far = agent_neighbours(batch.pos, am, None) & ~near
        assert near.any() and far.any()
    monkeypatch.setattr(PairAttentionBlock, "_absorb_listed", lambda self, *a: absorb)
    results = []
    for listed in (False, True):
        monkeypatch.setattr(HistoryEncoder, "_listed", lambda self, *a, listed=listed: listed)
        results.append(_grad_run(_model(NEAR).set_fast_path(True), batch, grad))
    (dense, g_dense), (lists, g_lists) = results
    _close(lists.loc[am], dense.loc[am], atol=1e-5)
    _close(lists.prob[am], dense.prob[am], atol=1e-5)
    assert g_dense.keys() == g_lists.keys()
    for name in g_dense:
        scale = float(g_dense[name].abs().max()) + 1e-6
        assert float((g_lists[name] - g_dense[name]).abs().max()) <= 1e-4 * scale + 1e-7, name


def test_neighbour_list_holds_exactly_the_neighbours():
    """Every real agent's list holds its neighbours within the radius (in slot order) and nothing
    else; empty slots point at the agent itself; an agent without neighbours has none."""
    from fimp.data.geometry import agent_neighbours
    from fimp.model.history import neighbour_list

    batch = _pad(_batch(_scene(0, agents=9), _scene(1, agents=1)))
    am = batch.agent_mask
    nb = agent_neighbours(batch.pos, am, NEAR.agent_radius)
    lst = neighbour_list(nb, am)
    n = am.shape[1]
    scene, slot = am.nonzero(as_tuple=True)
    k = lst.valid.shape[1]
    assert k == int(nb.sum(-1).max())
    rel = lst.rel_rows.view(-1, k)
    for a in range(int(am.sum())):
        i_b, i_n = int(scene[a]), int(slot[a])
        want = nb[i_b, i_n].nonzero().flatten().tolist()
        got = rel[a][lst.valid[a]]
        assert (got // (n * n)).eq(i_b).all() and (got // n % n).eq(i_n).all()
        assert (got % n).tolist() == want
        assert (rel[a][~lst.valid[a]] == (i_b * n + i_n) * n + i_n).all()
        assert bool(lst.has[a]) == bool(want)
    assert not lst.has[-1]  # the lone agent of scene 1


def test_history_interaction_lists_only_where_sparse():
    """The neighbour lists run where they hold at most half the dense pairs, with and without
    autograd; in crowded scenes the dense block runs."""
    from fimp.data.geometry import agent_neighbours

    hist = _model(NEAR).set_fast_path(True).history
    batch = _batch(_scene(0, agents=24))
    am = batch.agent_mask
    sparse = agent_neighbours(batch.pos, am, 6.0)
    crowded = agent_neighbours(batch.pos, am, None)
    assert 2 * int(sparse.sum(-1).max()) <= am.shape[1]
    with torch.no_grad():
        assert hist._listed(sparse, am)
        assert not hist._listed(crowded, am)
    assert hist._listed(sparse, am)
    assert not hist._listed(crowded, am)


@pytest.mark.parametrize("agents", [(1,), (4, 2), (9, 5)])
@pytest.mark.parametrize("grad", [False, True])
def test_absorbed_listed_future_interaction_equals_per_pair_keys(agents, grad, monkeypatch):
    """Future agent-agent over partner lists with the pair projections absorbed into queries and
    outputs equals the per-pair K/V form, outputs and gradients."""
    from fimp.model.future import FutureDecoder

    batch = _pad(_batch(*(_scene(s, agents=n) for s, n in enumerate(agents))))
    monkeypatch.setattr(FutureDecoder, "_listed", lambda self, *a: True)
    results = []
    for absorb in (False, True):
        monkeypatch.setattr(PairAttentionBlock, "_absorb_listed", lambda self, *a, absorb=absorb: absorb)
        results.append(_grad_run(_model().set_fast_path(True), batch, grad))
    (full, g_full), (absorbed, g_abs) = results
    _assert_same_outputs_and_grads(batch, absorbed, g_abs, full, g_full)


@pytest.mark.parametrize("agents", [(4, 2), (9, 5), (24,)])
def test_embedding_bag_listed_future_interaction_equals_per_pair_keys(agents, monkeypatch):
    """Without autograd the listed future block sums keys and weighted values with embedding_bag;
    its output equals the per-pair K/V gather (the autograd branch) on the same partner lists."""
    from fimp.model.future import FutureDecoder

    batch = _pad(_batch(*(_scene(s, agents=n) for s, n in enumerate(agents))))
    model = _model().set_fast_path(True).eval()
    monkeypatch.setattr(FutureDecoder, "_listed", lambda self, *a: True)
    seen = []
    block = model.future.agent[1]
    block.register_forward_pre_hook(lambda m, a, kw: seen.append((a, kw)), with_kwargs=True)
    with torch.no_grad():
        model(batch)
    (x, rel), kw = seen[0]
    assert kw["partners"].pair_of is not None  # pairs shared by the M * Z groups: no absorption
    with torch.no_grad():
        bags = block(x, rel, **kw)
    for p in model.parameters():
        p.requires_grad_(False)
    with torch.enable_grad():  # the per-pair K/V branch, which autograd runs
        per_pair = block(x, rel, **kw)
    _close(bags, per_pair, atol=1e-5)
    assert not torch.allclose(bags, x)  # the block did change the rows
    block.bag_rows = 7  # several blocks of rows and a remainder: the same rows
    with torch.no_grad():
        blocked = block(x, rel, **kw)
    assert x.shape[0] > 2 * block.bag_rows
    _close(blocked, bags, atol=1e-6)


def _listed_tables(rows: int, k: int, c: int, shared: bool, bias: bool, seed: int = 0):
    """Random float64 inputs of fimp.model.layers.listed_attention: q, per-row and per-pair K/V
    tables, the logit bias, and partner lists (some slots empty, every row keeps slot 0)."""
    from fimp.model.layers import PartnerList

    g = torch.Generator().manual_seed(seed)
    q, kv_src = (torch.randn(rows, n, generator=g, dtype=torch.float64, requires_grad=True) for n in (c, 2 * c))
    src_rows = torch.randint(0, rows, (rows * k,), generator=g)
    keep = torch.rand(rows, k, generator=g) > 0.3
    keep[:, 0] = True
    pairs = max(rows * k // 4, 1) if shared else rows * k
    pair_of = torch.randint(0, pairs, (rows * k,), generator=g) if shared else None
    kv_rel = torch.randn(pairs, 2 * c, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(rows, k, generator=g, dtype=torch.float64, requires_grad=True) if bias else None
    lists = PartnerList(src_rows=src_rows, rel_rows=src_rows, pairs=torch.arange(pairs), pair_of=pair_of,
                        valid=keep, keep=keep, has=keep.any(1), bias=b)
    return q, kv_src, kv_rel, b, lists


def _gathered_attention(q, kv_src, kv_rel, lists, heads):
    """The listed attention written out with the [R, k, C] gathered keys and values."""
    r, c = q.shape
    k, h = lists.keep.shape[1], heads.shape[1]
    keys, vals = (
        (s.index_select(0, lists.src_rows) + (t if lists.pair_of is None else t.index_select(0, lists.pair_of))).view(r, k, c)
        for s, t in zip(kv_src.split(c, -1), kv_rel.split(c, -1), strict=True)
    )
    logits = torch.einsum("rkhd,rhd->rkh", keys.view(r, k, h, -1), q.view(r, h, -1)) / math.sqrt(c // h)
    if lists.bias is not None:
        logits = logits + lists.bias[..., None]
    att = torch.softmax(logits.masked_fill(~lists.keep[..., None], float("-inf")), dim=1)
    return torch.einsum("rkh,rkhd->rhd", att, vals.view(r, k, h, -1)).reshape(r, c)


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("path", ["blocked", "kernel"])
def test_listed_attention_equals_gathered_and_passes_gradcheck(shared, bias, path):
    """Both implementations of the listed attention, the blocked PyTorch function (hand-written
    backward, keys and values rebuilt per block; blocks of 7 rows and a remainder) and the C
    kernel ``listed.c`` (the default where it builds), equal the gathered-tensor maths in float64
    and float32 and pass a float64 gradcheck, with per-pair terms listed once or shared by several
    rows, with and without the logit bias; each is checked to be the path that ran."""
    from fimp.model import kernels
    from fimp.model.layers import _head_indicator, listed_attention

    if path == "kernel" and kernels.kernel("listed") is None:
        pytest.skip("no C compiler here: the listed attention runs its PyTorch version")
    block = 7 if path == "blocked" else None
    q, kv_src, kv_rel, b, lists = _listed_tables(37, 4, 16, shared, bias)
    heads = _head_indicator(16, 4, q)
    out = listed_attention(q, kv_src, kv_rel, lists, heads, block)
    ran = "_ListedAttentionBackward" if path == "blocked" else "_ListedKernelBackward"
    assert type(out.grad_fn).__name__ == ran
    ref = _gathered_attention(q, kv_src, kv_rel, lists, heads)
    assert float((out - ref).detach().abs().max()) < 1e-12
    weight = torch.randn_like(out)
    inputs = (q, kv_src, kv_rel) + ((b,) if bias else ())
    grads = torch.autograd.grad((out * weight).sum(), inputs)
    grads_ref = torch.autograd.grad((ref * weight).sum(), inputs)
    for ga, gb in zip(grads, grads_ref, strict=True):
        assert float((ga - gb).abs().max()) < 1e-10
    assert float(grads[0].abs().max()) > 0 and float(grads[1].abs().max()) > 0 and float(grads[2].abs().max()) > 0

    def fn(*xs):
        lst = dataclasses.replace(lists, bias=xs[3] if bias else None)
        return listed_attention(xs[0], xs[1], xs[2], lst, heads, block)

    assert torch.autograd.gradcheck(fn, inputs)
    f32 = [t.detach().float().requires_grad_() for t in inputs]  # training runs in float32
    lst32 = dataclasses.replace(lists, bias=f32[3] if bias else None)
    out32 = listed_attention(f32[0], f32[1], f32[2], lst32, heads.float(), block)
    ref32 = _gathered_attention(f32[0], f32[1], f32[2], lst32, heads.float())
    assert float((out32 - ref32).detach().abs().max()) < 1e-5
    g32 = torch.autograd.grad((out32 * weight.float()).sum(), f32)
    r32 = torch.autograd.grad((ref32 * weight.float()).sum(), f32)
    for ga, gb in zip(g32, r32, strict=True):
        assert float((ga - gb).abs().max()) < 1e-4


def test_kernels_split_rows_between_threads_with_the_same_results(monkeypatch):
    """With two torch threads the kernels split their rows between two threads (per-thread
    gradient tables for the listed attention's shared rows): the same values and gradients as one
    thread (listed and zone attention, GRU gates), and dropout draws the same mask (a
    counter-based stream)."""
    from fimp.model import kernels, layers
    from fimp.model.future import zone_gru
    from fimp.model.layers import Dropout, _head_indicator, listed_attention

    if any(kernels.kernel(n) is None for n in ("listed", "short", "dropout", "gru")):
        pytest.skip("no C compiler here: the PyTorch versions run")
    monkeypatch.setattr(layers, "KERNEL_MIN_ROWS", 8)  # several chunks even for small tables
    gru = torch.nn.GRU(8, 8, batch_first=True).double()
    xg, hg = torch.randn(29, 3, 8, dtype=torch.float64, requires_grad=True), torch.randn(29, 8, dtype=torch.float64)
    q, kv_src, kv_rel, b, lists = _listed_tables(37, 4, 16, True, True)
    heads = _head_indicator(16, 4, q)
    qkv = torch.randn(29, 5, 48, dtype=torch.float64, requires_grad=True)
    x = torch.randn(10_001)
    threads = torch.get_num_threads()
    runs = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            assert len(layers._kernel_chunks(37)) == n
            out = listed_attention(q, kv_src, kv_rel, lists, heads)
            grads = torch.autograd.grad(out.sum(), (q, kv_src, kv_rel, b))
            zone = layers.short_attention(qkv, 4)
            (d_qkv,) = torch.autograd.grad((zone * zone).sum(), qkv)
            d = Dropout(0.3).train()
            d.fast = True
            torch.manual_seed(7)
            hs = zone_gru(gru, xg, hg, 2, fast=True)
            (d_xg,) = torch.autograd.grad((hs * hs).sum(), xg)
            runs.append((out, grads, zone, d_qkv, d(x), hs, d_xg))
    finally:
        torch.set_num_threads(threads)
    (o1, g1, z1, dz1, m1, h1, dh1), (o2, g2, z2, dz2, m2, h2, dh2) = (
        [t.detach() if torch.is_tensor(t) else t for t in r] for r in runs)
    assert float((h1 - h2).abs().max()) < 1e-12 and float((dh1 - dh2).abs().max()) < 1e-12
    assert float((o1 - o2).abs().max()) < 1e-12 and float((z1 - z2).abs().max()) < 1e-12
    assert all(float((u - v).abs().max()) < 1e-12 for u, v in zip(g1, g2, strict=True))
    assert float((dz1 - dz2).abs().max()) < 1e-12
    assert torch.equal(m1, m2)
    ref = _gathered_attention(q, kv_src, kv_rel, lists, heads)
    assert float((o2 - ref).detach().abs().max()) < 1e-12


def test_listed_attention_kernel_switch_and_build_failure_fall_back(monkeypatch, tmp_path, caplog):
    """FIMP_KERNELS=0, or a compiler that fails, leaves the PyTorch version in place (same values),
    with the reason logged; a build goes to FIMP_KERNEL_CACHE under a name keyed by source,
    flags, compiler and CPU, and a second build reuses it."""
    import logging

    from fimp.model import kernels
    from fimp.model.layers import _head_indicator, _ListedAttention, listed_attention

    q, kv_src, kv_rel, _, lists = _listed_tables(11, 3, 8, True, False)
    heads = _head_indicator(8, 2, q)
    ref = _gathered_attention(q, kv_src, kv_rel, lists, heads)
    try:
        monkeypatch.setenv("FIMP_KERNELS", "0")
        kernels.kernel.cache_clear()
        assert kernels.kernel("listed") is None
        out = listed_attention(q, kv_src, kv_rel, lists, heads)
        assert type(out.grad_fn).__name__ == _ListedAttention.__name__ + "Backward"
        assert float((out - ref).detach().abs().max()) < 1e-12

        monkeypatch.setenv("FIMP_KERNELS", "1")
        monkeypatch.setenv("FIMP_KERNEL_CACHE", str(tmp_path / "cache"))
        monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
        kernels.kernel.cache_clear()
        with caplog.at_level(logging.INFO, logger="fimp.model.kernels"):
            assert kernels.kernel("listed") is None
        assert "unavailable" in caplog.text and "listed attention" in caplog.text
        out = listed_attention(q, kv_src, kv_rel, lists, heads)
        assert type(out.grad_fn).__name__ == _ListedAttention.__name__ + "Backward"

        monkeypatch.delenv("CC")
        kernels.kernel.cache_clear()
        if kernels.kernel("listed") is None:
            pytest.skip("no C compiler here")
        built = list((tmp_path / "cache").glob("listed-*.so"))
        assert len(built) == 1
        stamp = built[0].stat().st_mtime_ns
        assert kernels._build("listed") == built[0] and built[0].stat().st_mtime_ns == stamp  # reused
    finally:
        monkeypatch.undo()
        kernels.kernel.cache_clear()


@pytest.mark.parametrize("steps", [1, 5])
@pytest.mark.parametrize("kernel", [False, True])
def test_blocked_short_attention_equals_sdpa_and_passes_gradcheck(steps, kernel, monkeypatch):
    """The zone attention equals PyTorch's scaled dot-product attention over the split heads,
    outputs and gradients, and passes a float64 gradcheck: both its blocked PyTorch version
    (hand-written backward, products rebuilt per block; blocks of 3 rows and a remainder) and
    the C kernel ``short.c`` (checked to be the path that ran)."""
    from fimp.model import kernels, layers

    if kernel and kernels.kernel("short") is None:
        pytest.skip("no C compiler here: the zone attention runs its PyTorch version")
    if not kernel:
        monkeypatch.setattr(layers, "_use_kernel", lambda *args: False)
    rows, c, heads = 11, 16, 4
    monkeypatch.setattr(layers, "SHORT_BLOCK_FLOATS", 3 * steps * steps * c)  # blocks of 3 rows
    g = torch.Generator().manual_seed(3)
    qkv = torch.randn(rows, steps, 3 * c, generator=g, dtype=torch.float64, requires_grad=True)

    def reference(x):
        q, k, v = (t.reshape(rows, steps, heads, -1).transpose(1, 2) for t in x.split(c, -1))
        return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(rows, steps, c)

    out, ref = layers.short_attention(qkv, heads), reference(qkv)
    assert type(out.grad_fn).__name__ == ("_ShortKernel" if kernel else "_ShortAttention") + "Backward"
    assert out.shape == (rows, steps, c)
    assert float((out - ref).detach().abs().max()) < 1e-12
    weight = torch.randn(out.shape, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad((out * weight).sum(), qkv)
    (grad_ref,) = torch.autograd.grad((ref * weight).sum(), qkv)
    assert float((grad - grad_ref).abs().max()) < 1e-10
    assert float(grad[..., :c].abs().max()) > 0 or steps == 1  # one step: the query gets no gradient
    assert float(grad[..., 2 * c:].abs().max()) > 0
    assert torch.autograd.gradcheck(lambda x: layers.short_attention(x, heads), (qkv,))
    x32 = qkv.detach().float().requires_grad_()  # the float variant (training runs in float32)
    out32, ref32 = layers.short_attention(x32, heads), reference(x32)
    assert float((out32 - ref32).detach().abs().max()) < 1e-5
    (g32,), (r32,) = (torch.autograd.grad((o * weight.float()).sum(), x32) for o in (out32, ref32))
    assert float((g32 - r32).abs().max()) < 1e-4


@pytest.mark.parametrize("threads", [1, 2])
def test_layer_norm_kernel_equals_torch_and_passes_gradcheck(threads, monkeypatch):
    """The fast LayerNorm (C kernel ``norm.c``, rows split between torch's threads and the weight /
    bias gradients summed over them) equals nn.LayerNorm, outputs and gradients, in float64 and
    float32, on a 3-D input; its output may be changed in place (the MLP's ReLU); without ``fast``
    it is nn.LayerNorm itself."""
    from fimp.model import kernels, layers
    from fimp.model.layers import LayerNorm

    if kernels.kernel("norm") is None:
        pytest.skip("no C compiler here: LayerNorm runs PyTorch's")
    monkeypatch.setattr(layers, "NORM_MIN_ROWS", 256)  # 900 rows: two chunks on two threads
    g = torch.Generator().manual_seed(threads)
    ln = LayerNorm(24).double()
    with torch.no_grad():
        ln.weight.uniform_(0.5, 1.5, generator=g)
        ln.bias.normal_(generator=g)
    ref = torch.nn.LayerNorm(24).double()
    ref.load_state_dict(ln.state_dict())
    x = (torch.randn(300, 3, 24, generator=g, dtype=torch.float64) * 3 + 1).requires_grad_()
    weight = torch.randn(300, 3, 24, generator=g, dtype=torch.float64)
    saved = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        ln.fast = True
        assert len(layers._kernel_chunks(900, layers.NORM_MIN_ROWS)) == threads
        out = ln(x)
        assert type(out.grad_fn).__name__ == "_NormKernelBackward" and out.shape == x.shape
        want = ref(x)
        assert float((out - want).detach().abs().max()) < 1e-12
        grads = torch.autograd.grad((out * weight).sum(), (x, ln.weight, ln.bias))
        refs = torch.autograd.grad((want * weight).sum(), (x, ref.weight, ref.bias))
        for got, exp in zip(grads, refs, strict=True):
            assert float((got - exp).abs().max()) < 1e-10
        assert torch.autograd.gradcheck(ln, (x[:7].detach().clone().requires_grad_(),))
        torch.relu_(ln(x))  # in place after it, as the MLP does: allowed (its output is not a view)
        ln32, ref32, x32 = ln.float(), ref.float(), x.detach().float()
        assert float((ln32(x32) - ref32(x32)).detach().abs().max()) < 1e-5
        ln32.fast = False
        with torch.no_grad():
            assert torch.equal(ln32(x32), ref32(x32))
    finally:
        torch.set_num_threads(saved)


def _zero_channel_norm(c: int, dtype: torch.dtype, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """LayerNorm weight and bias for the fused ReLU's tests: channels 0-2 have weight 0 and bias 0
    (pre-activation exactly 0 in every row: the ReLU's output is 0 there and passes no gradient),
    channel 3 bias -0.5 and channel 4 bias 0.5 (always cut, always passed); the rest random."""
    w = torch.empty(c, dtype=dtype).uniform_(0.5, 1.5, generator=g)
    b = torch.randn(c, generator=g, dtype=dtype)
    w[:5] = 0.0
    b[:3], b[3], b[4] = 0.0, -0.5, 0.5
    return w, b


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_layer_norm_relu_kernel_equals_torch_and_passes_gradcheck(dtype, threads, monkeypatch):
    """The LayerNorm kernel with its ReLU fused (``_NormKernel`` with relu, :meth:`MLP.hidden`) equals
    ``F.relu(F.layer_norm(.))``, outputs and the gradients of input, weight and bias, on one and two
    threads; where the pre-activation is exactly 0 the gradient is cut (PyTorch's ReLU: it passes
    only where the output is > 0), so a backward without the mask, or one passing it at 0, fails."""
    from fimp.model import kernels, layers

    if kernels.kernel("norm") is None:
        pytest.skip("no C compiler here: LayerNorm runs PyTorch's")
    monkeypatch.setattr(layers, "NORM_MIN_ROWS", 256)  # 900 rows: two chunks on two threads
    g = torch.Generator().manual_seed(10 + threads)
    c = 24
    w, b = _zero_channel_norm(c, torch.float64, g)
    x = torch.randn(300, 3, c, generator=g, dtype=torch.float64) * 3 + 1
    weight = torch.randn(300, 3, c, generator=g, dtype=torch.float64)
    w, b, x, weight = (t.to(dtype) for t in (w, b, x, weight))
    w, b, x = (t.requires_grad_() for t in (w, b, x))
    tol_y, tol_g = (1e-12, 1e-10) if dtype == torch.float64 else (1e-5, 1e-4)
    saved = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        assert len(layers._kernel_chunks(900, layers.NORM_MIN_ROWS)) == threads
        out = layers._NormKernel.apply(x, w, b, 1e-5, True)
        assert type(out.grad_fn).__name__ == "_NormKernelBackward" and out.shape == x.shape
        want = F.relu(F.layer_norm(x, (c,), w, b, 1e-5))
        assert float((out - want).detach().abs().max()) < tol_y
        assert bool((out[..., :4] == 0).all()) and bool((out[..., 4] > 0).all())
        assert 0.2 < float((out[..., 5:] == 0).double().mean()) < 0.8  # both sides of the ReLU elsewhere
        grads = torch.autograd.grad((out * weight).sum(), (x, w, b))
        refs = torch.autograd.grad((want * weight).sum(), (x, w, b))
        for got, exp in zip(grads, refs, strict=True):
            assert float((got - exp).abs().max()) < tol_g * max(1.0, float(exp.abs().max()))
        d_w, d_b = grads[1:]
        assert bool((d_b[:4] == 0).all()) and bool((d_w[:4] == 0).all())  # cut at exactly 0 and below
        assert float(d_b[4].abs()) > 1.0  # passed above 0
        # the unmasked LayerNorm's gradient differs: the mask is what the test pins
        plain = torch.autograd.grad((F.layer_norm(x, (c,), w, b, 1e-5) * weight).sum(), (x, w, b))
        assert all(float((p - r).abs().max()) > 1.0 for p, r in zip(plain, refs, strict=True))
        if dtype == torch.float64:
            wg, bg = (t.detach().clone().uniform_(0.5, 1.5, generator=g) for t in (w, b))  # no kinks at 0
            args = (x[:7].detach().clone().requires_grad_(), wg.requires_grad_(), bg.requires_grad_())
            assert torch.autograd.gradcheck(lambda *a: layers._NormKernel.apply(*a, 1e-5, True), args)
    finally:
        torch.set_num_threads(saved)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_mlp_fast_fuses_relu_into_layer_norm_same_function(dtype, monkeypatch):
    """MLP with ``fast`` (Linear -> LayerNorm kernel with the ReLU fused -> Linear) equals MLP without
    it, outputs and every gradient, also where pre-activations are exactly 0; :meth:`MLP.hidden`
    equals ``net[:-1]``; the modules themselves run where the kernel does not (not fast, autocast)."""
    from fimp.model import kernels, layers
    from fimp.model.layers import MLP

    if kernels.kernel("norm") is None:
        pytest.skip("no C compiler here: LayerNorm runs PyTorch's")
    monkeypatch.setattr(layers, "NORM_MIN_ROWS", 256)
    g = torch.Generator().manual_seed(7)
    mlp = MLP(6, 24).to(dtype)
    w, b = _zero_channel_norm(24, dtype, g)
    with torch.no_grad():
        mlp.net[1].weight.copy_(w)
        mlp.net[1].bias.copy_(b)
    x = torch.randn(300, 3, 6, generator=g, dtype=dtype).requires_grad_()
    weight = torch.randn(300, 3, 24, generator=g, dtype=dtype)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    saved = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        results = {}
        for fast in (False, True):
            for mod in mlp.modules():
                if hasattr(mod, "fast"):
                    mod.fast = fast
            hid = mlp.hidden(x)
            assert type(hid.grad_fn).__name__ == ("_NormKernelBackward" if fast else "ReluBackward0")
            assert float((hid - mlp.net[:-1](x)).detach().abs().max()) < tol
            out = mlp(x)
            assert out.shape == (300, 3, 24)
            results[fast] = (out, torch.autograd.grad((out * weight).sum(), (x, *mlp.parameters())))
        (out0, grads0), (out1, grads1) = results[False], results[True]
        assert float((out1 - out0).detach().abs().max()) < tol
        for got, exp in zip(grads1, grads0, strict=True):
            assert float((got - exp).abs().max()) < 10 * tol * max(1.0, float(exp.abs().max()))
        assert bool((grads1[3][:3] == 0).all()) and bool((grads1[4][:3] == 0).all())  # LayerNorm weight, bias
        if dtype == torch.float32:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                assert type(mlp.hidden(x).grad_fn).__name__ != "_NormKernelBackward"
    finally:
        torch.set_num_threads(saved)


def _step_reference(q, kv, mask, heads):
    """Masked attention of ``step_attention``'s layouts by PyTorch's SDPA over split heads."""
    if kv is None:
        c = q.shape[-1] // 3
        q, kv = q[..., :c], q[..., c:]
    r, c = q.shape[0], q.shape[-1]
    qh, kh, vh = (t.reshape(r, t.shape[1], heads, -1).transpose(1, 2) for t in (q, *kv.split(c, -1)))
    out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=mask[:, None, None, :])
    return out.transpose(1, 2).reshape(r, -1, c)


@pytest.mark.parametrize("head_dim", [2, 4, 6, 8, 12, 16, 32])
@pytest.mark.parametrize("fused", [True, False])
def test_step_attention_equals_sdpa_and_passes_gradcheck(fused, head_dim):
    """The motion encoder's masked step attention (C kernel ``steps.c`` on the projections as they
    are, 16 rows per vector group: 37 rows leave a partial group) equals SDPA over split heads,
    outputs and gradients, with masked keys (a row with one key only, a masked key of every row)
    and passes a float64 gradcheck; with other than 4, 8 or 16 channels per head (the kernel's compiled
    cases) it runs the matmul fallback instead of failing."""
    from fimp.model import kernels, layers

    rows, steps, heads = 37, 7, 2
    c = heads * head_dim
    g = torch.Generator().manual_seed(head_dim)
    mask = torch.rand(rows, steps, generator=g) > 0.4
    mask[:, -1] = True  # the token: always a key
    mask[:, 2] = False
    mask[5] = False
    mask[5, -1] = True
    if fused:
        inputs = (torch.randn(rows, steps, 3 * c, generator=g, dtype=torch.float64, requires_grad=True),)
    else:  # one query (the last motion-encoder layer)
        inputs = (torch.randn(rows, 1, c, generator=g, dtype=torch.float64, requires_grad=True),
                  torch.randn(rows, steps, 2 * c, generator=g, dtype=torch.float64, requires_grad=True))
    kv = None if fused else inputs[1]
    out, ref = layers.step_attention(inputs[0], kv, mask, heads), _step_reference(inputs[0], kv, mask, heads)
    kernel = kernels.kernel("steps") is not None and head_dim in layers.STEP_HEAD_DIMS
    assert (type(out.grad_fn).__name__ == "_StepKernelBackward") == kernel
    assert out.shape == (rows, steps if fused else 1, c)
    assert float((out - ref).detach().abs().max()) < 1e-12
    weight = torch.randn(out.shape, generator=g, dtype=torch.float64)
    grads = torch.autograd.grad((out * weight).sum(), inputs)
    refs = torch.autograd.grad((ref * weight).sum(), inputs)
    for got, want in zip(grads, refs, strict=True):
        assert float((got - want).abs().max()) < 1e-10
    key_grad = grads[0][..., c:2 * c] if fused else grads[1][..., :c]
    assert float(key_grad[:, 2].abs().max()) == 0.0  # a masked key gets no gradient
    assert float(key_grad.abs().max()) > 0
    small = tuple(t[:18, -5:].detach().clone().requires_grad_() for t in inputs)  # steps 2 .. 6
    assert torch.autograd.gradcheck(
        lambda *x: layers.step_attention(x[0], None if fused else x[1], mask[:18, -5:], heads), small)
    as32 = tuple(t.detach().float().requires_grad_() for t in inputs)
    kv32 = None if fused else as32[1]
    out32, ref32 = layers.step_attention(as32[0], kv32, mask, heads), _step_reference(as32[0], kv32, mask, heads)
    assert float((out32 - ref32).detach().abs().max()) < 1e-5
    for got, want in zip(torch.autograd.grad((out32 * weight.float()).sum(), as32),
                         torch.autograd.grad((ref32 * weight.float()).sum(), as32), strict=True):
        assert float((got - want).abs().max()) < 1e-4


def test_step_attention_kernel_gives_the_same_bits_on_two_threads():
    """The kernel's rows split between torch's threads at multiples of its 16-row groups, so two
    threads give exactly the one-thread outputs and gradients."""
    from fimp.model import kernels, layers

    if kernels.kernel("steps") is None:
        pytest.skip("no C compiler here: the step attention runs its matmul version")
    g = torch.Generator().manual_seed(1)
    qkv = torch.randn(601, 9, 3 * 32, generator=g, requires_grad=True)
    mask = torch.rand(601, 9, generator=g) > 0.3
    mask[:, -1] = True
    weight = torch.randn(601, 9, 32, generator=g)
    assert layers._lane_chunks(601) == [(0, 601)] or all(a % layers.STEP_LANES == 0 for a, _ in layers._lane_chunks(601))
    results = []
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            out = layers.step_attention(qkv, None, mask, 8)
            results.append((out.detach(), torch.autograd.grad((out * weight).sum(), qkv)[0]))
            if n == 2:
                assert len(layers._lane_chunks(601)) == 2
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])


@pytest.mark.parametrize("history", [False, True])
def test_blocked_listed_attention_in_the_model_equals_gathered_tensors(history, monkeypatch):
    """Training over partner lists with the blocked attention (the default) gives the outputs and
    every parameter gradient of the gathered-tensor branch, in future interaction (pairs shared
    by the M * Z groups, affinity logit bias) and history interaction (pairs listed once)."""
    from fimp.model.future import FutureDecoder
    from fimp.model.history import HistoryEncoder

    batch = _pad(_batch(*(_scene(s, agents=n) for s, n in enumerate((9, 5)))))
    cfg = dataclasses.replace(NEAR, affinity_bias=True)
    target = HistoryEncoder if history else FutureDecoder
    monkeypatch.setattr(target, "_listed", lambda self, *a: True)
    results = []
    for blocked in (True, False):
        model = _model(cfg).set_fast_path(True)
        blocks = [m for m in model.modules() if isinstance(m, PairAttentionBlock)]
        for m in blocks:
            m.blocked = blocked
            m.listed_rows = 16  # several blocks
        results.append(_grad_run(model, batch, True))
    (blk, g_blk), (plain, g_plain) = results
    _assert_same_outputs_and_grads(batch, blk, g_blk, plain, g_plain)
    assert any(n.startswith("future.matching") for n in g_blk)


def test_absorbed_lists_only_without_autograd_and_where_pairs_are_shared_by_few_rows():
    block = PairAttentionBlock(32, 4, 2, 0.0)
    with torch.no_grad():
        assert block._absorb_listed(100, 10, 1000)  # every pair listed once (history)
        assert not block._absorb_listed(100, 10, 100)  # pairs shared by ten rows each
    assert not block._absorb_listed(100, 10, 1000)


@pytest.mark.parametrize("masked_steps", [1, 6, 20])
def test_motion_encoder_skipping_steps_masked_for_every_agent_is_exact(masked_steps):
    """Without autograd the fast motion encoder drops the history steps masked for every agent
    (never keys, so they cannot reach the token); H equals the plain encoder's on all steps,
    also with gaps of single agents and with no observed step at all."""
    model = _model()
    enc = model.history.motion
    g = torch.Generator().manual_seed(0)
    disp = torch.randn(5, TINY.num_history, 2, generator=g)
    mask = torch.rand(5, TINY.num_history, generator=g) > 0.3
    mask[:, :masked_steps] = False
    agent_type = torch.zeros(5, dtype=torch.long)
    with torch.no_grad():
        plain = enc(disp, mask, agent_type)
        model.set_fast_path(True)
        fast = enc(disp, mask, agent_type)
    _close(fast, plain, atol=1e-5)


def _fresh_output(model: FIMP, batch: Batch) -> torch.Tensor:
    """``loc`` of a new fast-path model given ``model``'s weights (nothing cached yet)."""
    fresh = _model().set_fast_path(True)
    fresh.load_state_dict(model.state_dict())
    return _run(fresh, batch).loc


def test_inference_weight_folds_are_refolded_when_weights_change():
    """Without autograd the fast path keeps its folded projection weights between calls; an
    in-place change (an optimizer step) or ``load_state_dict`` refolds, so the outputs always
    equal those of a fresh model with the same weights."""
    batch = _batch(_scene(0, agents=6))
    model = _model().set_fast_path(True).set_fold_cache(True)
    first = _run(model, batch).loc
    saved = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(("kv.weight", "rel.net.3.bias", "src.net.3.weight", "lanes.mlp.net.3.weight")):
                p.add_(0.05)
    changed = _run(model, batch).loc
    _close(changed, _fresh_output(model, batch), atol=1e-6)
    assert float((changed - first).abs().max()) > 1e-3
    model.load_state_dict(saved)
    _close(_run(model, batch).loc, first, atol=1e-6)
    assert model.history.agent[0].__dict__.get("_folds")  # the fold cache was in use


def test_updates_the_fold_cache_cannot_see_never_give_stale_outputs():
    """A fused AdamW step and writes through ``param.data`` (Lightning's EMA swap) leave the
    version counter unchanged. The fold cache is therefore off by default, so evaluating during
    training sees the current weights; switched on (inference), a train / eval switch drops it.
    Before this, every validation of a ``fimp train`` run after the first reused the first
    validation's folded weights."""
    batch = _batch(_scene(0, agents=6), _scene(1, agents=4))
    for cache in (False, True):
        torch.manual_seed(0)
        model = _model().set_fast_path(True).set_fold_cache(cache)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-2, fused=True)
        model.eval()
        before = _run(model, batch).loc  # a validation pass (fills the cache when it is on)
        for step in range(2):
            model.train()
            out = model(batch)
            opt.zero_grad()
            (out.loc.square().mean() + out.prob.square().mean()).backward()
            opt.step()
            if step == 1:  # an EMA-style swap: copy_ through .data
                for p in model.parameters():
                    p.data.copy_(p.data * 0.99)
        model.eval()
        after = _run(model, batch).loc
        _close(after, _fresh_output(model, batch), atol=1e-5)
        assert float((after - before).abs().max()) > 1e-3
    # switched on, the cache fills on a no-grad call and a switch to train mode empties it
    model.set_fold_cache(True)
    _run(model, batch)
    assert model.history.agent[0].__dict__.get("_folds")
    model.train()
    assert not model.history.agent[0].__dict__.get("_folds")
    assert not _model().set_fast_path(True).history.agent[0].__dict__.get("_fold_cache", False)


@pytest.mark.parametrize("distance_bias", [False, True])
@pytest.mark.parametrize("chunk_cost", [0, 10**9])
def test_chunked_lane_attention_equals_padded(distance_bias, chunk_cost, monkeypatch):
    """The fast path's agent-lane attention over a region's key chunks (agents of similar lane
    counts, each chunk padded to its own largest count) computes what the padded [A, K] key sets
    give, outputs and gradients (keys included), with one chunk per agent count and with one chunk;
    agents without lanes in a region stay unchanged."""
    import fimp.model.lanes as lanes_mod

    monkeypatch.setattr(lanes_mod, "CHUNK_COST_SLOTS", chunk_cost)
    cfg = dataclasses.replace(TINY, lane_distance_bias=distance_bias, lane_radius=15.0)
    batch = _pad(_batch(_scene(0, agents=6, lanes=60), _scene(1, agents=3, lanes=5), _scene(2, agents=1, lanes=0)))
    model = _model(cfg).set_fast_path(True)
    for region, block, q in (("history", model.history.lane[0], 1), ("future", model.future.lane[0], cfg.num_modes)):
        results = []
        for chunked in (False, True):
            torch.manual_seed(0)
            lanes = model.lanes(batch)
            x = torch.randn(lanes.index.agents, q, cfg.hidden, requires_grad=True)
            keys = lanes.packed["keys"]
            keys.retain_grad()
            y = block(x, lanes=lanes, region=region) if chunked else block(x, *lanes.region(region))
            (y * torch.linspace(-1, 1, y.numel()).view(y.shape)).sum().backward()
            grads = {"x": x.grad, "keys": keys.grad, **{n: p.grad for n, p in block.named_parameters()}}
            results.append((y.detach(), grads))
            block.zero_grad(set_to_none=True)
            model.lanes.zero_grad(set_to_none=True)
        (y_pad, g_pad), (y_chk, g_chk) = results
        _close(y_chk, y_pad, atol=1e-5)
        for name, g in g_pad.items():
            scale = float(g.abs().max()) + 1e-6
            assert float((g_chk[name] - g).abs().max()) <= 1e-4 * scale + 1e-7, (region, name)
        ch = lanes.chunks(region)
        if chunk_cost == 0:  # one chunk per distinct count
            assert len(ch.parts) == len(set(torch.bincount(lanes.index.agent[lanes.packed[region]]).tolist()) - {0})
        no_keys = ~ch.has
        assert no_keys.any()
        assert torch.equal(y_chk[no_keys], x[no_keys].detach())


def test_chunk_bounds_are_optimal_runs():
    """chunk_bounds: contiguous runs covering the counts, minimal padded slots + per-run cost
    (brute force over all splits of short lists)."""
    import itertools

    from fimp.model.lanes import chunk_bounds

    rng = np.random.default_rng(0)
    for _ in range(20):
        counts = sorted(rng.integers(1, 50, size=int(rng.integers(1, 9))).tolist(), reverse=True)
        n, cost = len(counts), int(rng.integers(0, 60))
        runs = chunk_bounds(counts, cost)
        assert runs[0][0] == 0 and runs[-1][1] == n and all(a[1] == b[0] for a, b in zip(runs, runs[1:], strict=False))

        def total(rs, counts=counts, cost=cost):
            return sum((e - s) * counts[s] + cost for s, e in rs)

        best = min(
            total(list(zip((0, *cut), (*cut, n), strict=True)))
            for r in range(n) for cut in itertools.combinations(range(1, n), r)
        )
        assert total(runs) == best
    assert chunk_bounds([], 5) == []


# --------------------------------------------------------------------------- no-autograd fast paths


@pytest.mark.parametrize("steps", [1, 5, 6])
@pytest.mark.parametrize("rows", [0, 1, 7, 3000])
def test_short_self_attention_without_autograd_equals_fused_kernel(steps, rows, monkeypatch):
    """Unmasked self-attention over <= SHORT_ATTENTION_MAX steps without autograd (the temporal
    attention's Z zones) runs the broadcast-product path, in row blocks (3000 rows: several), and
    gives the plain block's outputs."""
    import fimp.model.layers as layers

    torch.manual_seed(7)
    blk = layers.SelfAttentionBlock(16, 4, 2, 0.0).eval()
    x, pos = torch.randn(rows, steps, 16) * 3, torch.randn(steps, 16)
    with torch.no_grad():
        plain = blk(x, None, pos)
        calls = []
        real = layers._short_attention_nograd
        monkeypatch.setattr(layers, "_short_attention_nograd", lambda *a: calls.append(1) or real(*a))
        blk.fast = True
        fast = blk(x, None, pos)
    assert calls, "the short no-grad path did not run"
    assert fast.shape == plain.shape
    _close(fast, plain, atol=1e-5)
    # longer sequences keep the fused kernel
    calls.clear()
    with torch.no_grad():
        blk(torch.randn(3, layers.SHORT_ATTENTION_MAX + 1, 16))
    assert not calls


@pytest.mark.parametrize("with_bias", [False, True])
@pytest.mark.parametrize("groups_in_mask", [1, 6])
def test_pair_attention_without_autograd_equals_plain(with_bias, groups_in_mask):
    """The dense pair block's no-autograd fast path (per-pair keys, G * heads > C: mask folded into
    the bias, in-place logits) equals the plain path: with and without bias, a mask shared by all
    groups or per group, and rows without any partner (returned unchanged)."""
    torch.manual_seed(8)
    blk = PairAttentionBlock(16, 4, 2, 0.0).eval()
    g = 6  # G * heads = 24 > 16: the per-pair K/V branch of _decomposed, not _absorbed_pairs
    x, rel = torch.randn(2, g, 5, 16), torch.randn(2, 5, 5, 4)
    mask = torch.rand(2, groups_in_mask, 5, 5) > 0.4
    mask[0, 0, 2] = False  # an agent without partners
    bias = torch.randn(2, g, 5, 5) if with_bias else None
    with torch.no_grad():
        plain = blk(x, rel, mask, bias)
        blk.fast = True
        fast = blk(x, rel, mask, bias)
    _close(fast, plain, atol=1e-5)
    assert torch.equal(fast[0, 0, 2], x[0, 0, 2])


@pytest.mark.parametrize("scale", [0.1, 1.0, 30.0])
@pytest.mark.parametrize("rows", [1, 5])
def test_zone_gru_loop_without_autograd_equals_nn_gru(scale, rows):
    """The no-autograd GRU loop (new gate as 2 sigmoid(2a) - 1) equals nn.GRU, also where the
    gates saturate (scale 30) and for one row."""
    from fimp.model.future import _zone_gru_loop_nograd, zone_gru

    torch.manual_seed(9)
    gru = torch.nn.GRU(16, 16, batch_first=True)
    x, h0 = torch.randn(rows, 4, 16) * scale, torch.randn(rows, 16)
    with torch.no_grad():
        want = gru(x.repeat_interleave(3, 1), h0[None])[0]
        _close(_zone_gru_loop_nograd(gru, x, h0, 3), want, atol=1e-6)
        _close(zone_gru(gru, x, h0, 3, fast=True), want, atol=1e-6)


@pytest.mark.parametrize("case", ["one_agent", "no_lanes", "two_scenes"])
def test_fast_path_without_autograd_equals_plain_float32(case):
    """Inference (eval, no autograd, float32) of the fast path equals the plain path, including one
    agent alone and a scene without lanes (the edge cases of the other exactness tests)."""
    if case == "one_agent":
        batch = _batch(_scene(0, agents=1))
    elif case == "no_lanes":
        batch = _batch(_scene(1, agents=6, lanes=0))
    else:
        batch = _pad(_batch(_scene(2, agents=7), _scene(3, agents=4)))
    plain = _model()
    fast = _model().set_fast_path(True)
    a, b = _run(plain, batch), _run(fast, batch)
    am = batch.agent_mask
    for name in ("loc", "scale", "pred_error", "prob"):
        _close(getattr(b, name)[am], getattr(a, name)[am], atol=1e-5)


@pytest.mark.parametrize("mode", ["padded_attention", "chunks_from_padded"])
@pytest.mark.parametrize("distance_bias", [False, True])
def test_lanes_embedded_padded_without_autograd_equal_plain(mode, distance_bias, monkeypatch):
    """Inference with the lane keys embedded straight into the padded layout equals the plain
    path: attending over the padded keys themselves, or over chunks gathered from them; agents
    without lanes in a region (a scene without lanes, an agent far away) stay unchanged."""
    import fimp.model.lanes as lanes_mod

    cfg = dataclasses.replace(TINY, lane_distance_bias=distance_bias, lane_radius=15.0)
    batch = _pad(_batch(_scene(0, agents=6, lanes=60), _scene(1, agents=3, lanes=5), _scene(2, agents=1, lanes=0)))
    plain = _run(_model(cfg), batch)
    monkeypatch.setattr(lanes_mod.LaneEncoder, "_embed_padded", lambda self, g, entries: True)
    monkeypatch.setattr(lanes_mod, "PADDED_SLACK", 1e9 if mode == "padded_attention" else 0.0)
    model = _model(cfg).set_fast_path(True)
    with torch.no_grad():
        lanes = model.lanes(batch)
        assert lanes.packed["keys"] is None
        for region in ("history", "future"):
            ch = lanes.chunks(region)
            assert not ch.has.all()
            assert (len(ch.parts) == 1 and ch.parts[0].keys is lanes.keys) == (mode == "padded_attention")
        fast = model(batch)
        # the packed keys gathered from the padded ones are the per-entry embedding
        per_entry = _model(cfg).set_fast_path(True)
        monkeypatch.setattr(lanes_mod.LaneEncoder, "_embed_padded", lambda self, g, entries: False)
        _close(lanes.packed_keys(), per_entry.lanes(batch).packed["keys"], atol=1e-6)
    am = batch.agent_mask
    for name in ("loc", "scale", "pred_error", "prob"):
        _close(getattr(fast, name)[am], getattr(plain, name)[am], atol=1e-5)


def test_lanes_embedded_padded_only_without_autograd_where_padding_is_small():
    """The padded embedding runs only on the fast path without autograd, where A * K is at most
    PADDED_SLACK times the entries (30 agents / 400 lanes: yes; 200 / 2000: no)."""
    from fimp.model.lanes import PADDED_SLACK

    model = _model().set_fast_path(True)
    for agents, lanes in ((30, 400), (200, 2000)):
        batch = _batch(make_synthetic_scene(num_agents=agents, num_lanes=lanes, seed=0))
        g = model.lanes.gather(batch)
        small = g.agents * g.k <= PADDED_SLACK * g.agent.numel()
        assert small == (agents == 30)
        with torch.no_grad():
            assert (model.lanes(batch).packed["keys"] is None) == small
        assert model.lanes(batch).packed["keys"] is not None  # under autograd: per entry
    model.set_fast_path(False)
    with torch.no_grad():
        assert model.lanes(_batch(make_synthetic_scene(num_agents=30, num_lanes=400, seed=0))).packed["keys"] is not None


@pytest.mark.parametrize("block_floats", [1 << 18, 200])
@pytest.mark.parametrize("bias_kind", ["mask", "shared", "per_row"])
def test_key_attention_equals_sdpa_with_gradients(block_floats, bias_kind, monkeypatch):
    """key_attention (keys = values) under autograd (the blocked matmul Function) equals SDPA in
    values and in the gradients of queries, keys and a float bias; 200 floats per block cut the
    7 rows into blocks of 1 (13 keys x 9 queries = 117 floats per row): many blocks, an uneven end."""
    from fimp.model import layers

    monkeypatch.setattr(layers, "KEY_BLOCK_FLOATS", block_floats)
    torch.manual_seed(3)
    r, nq, nk, d = 7, 9, 13, 16
    q = torch.randn(r, nq, d, dtype=torch.float64, requires_grad=True)
    keys = torch.randn(r, nk, d, dtype=torch.float64, requires_grad=True)
    keep = torch.rand(r, nk) > 0.4
    keep[:, 3] = True  # every row keeps a key
    if bias_kind == "mask":
        mask = keep[:, None, :]
    else:
        rows = 1 if bias_kind == "shared" else nq
        mask = torch.randn(r, rows, nk, dtype=torch.float64).masked_fill(~keep[:, None, :], float("-inf"))
        mask.requires_grad_()
    g = torch.randn(r, nq, d, dtype=torch.float64)
    y = layers.key_attention(q, keys, mask, 0.3)
    grads = torch.autograd.grad(y, [q, keys] + ([mask] if mask.requires_grad else []), g)
    with torch.no_grad():  # the reference: SDPA on the same inputs (the Function runs only under autograd)
        ref = layers.key_attention(q, keys, mask, 0.3)
    _close(y, ref, atol=1e-12)
    qr, kr = q.detach().requires_grad_(), keys.detach().requires_grad_()
    mr = mask.detach().requires_grad_() if mask.requires_grad else mask
    kk = kr[:, None]
    want = F.scaled_dot_product_attention(qr[:, None], kk, kk, attn_mask=mr[:, None], scale=0.3)[:, 0]
    wgrads = torch.autograd.grad(want, [qr, kr] + ([mr] if mask.requires_grad else []), g)
    for a, b in zip(grads, wgrads, strict=True):
        _close(a, b, atol=1e-10)
    if bias_kind == "per_row":  # masked keys get no bias gradient
        assert torch.all(grads[2][~keep[:, None, :].expand(r, nq, nk)] == 0)
    if block_floats == 200:
        assert torch.autograd.gradcheck(lambda a, b: layers.key_attention(a, b, keep[:, None, :], 0.3), (q, keys))


@pytest.mark.parametrize("block_floats", [1 << 18, 100])
def test_chunked_key_attention_equals_per_chunk_sdpa(block_floats, monkeypatch):
    """_ChunkedKeyAttention (all chunks of a lane region in one node, the key gradient written into
    the joined keys) equals SDPA per chunk: outputs and the gradients of the queries and the joined
    keys; rows in no chunk get 0 and no gradient; masked slots get no key gradient."""
    from fimp.model import layers

    monkeypatch.setattr(layers, "KEY_BLOCK_FLOATS", block_floats)
    torch.manual_seed(4)
    a, nq, d = 9, 5, 8
    q = torch.randn(a, nq, d, dtype=torch.float64, requires_grad=True)
    rows = [torch.tensor([4, 0, 7]), torch.tensor([2, 5]), torch.tensor([8])]  # rows 1, 3, 6 in no chunk
    widths = [6, 4, 3]
    masks = []
    for r, k in zip(rows, widths, strict=True):
        m = torch.rand(len(r), k) > 0.3
        m[:, 0] = True
        masks.append(m)
    joined = torch.randn(sum(len(r) * k for r, k in zip(rows, widths, strict=True)), d, dtype=torch.float64,
                         requires_grad=True)
    plan = list(zip(rows, masks, strict=True))
    y = layers._ChunkedKeyAttention.apply(q, joined, plan, 0.4)
    g = torch.randn(a, nq, d, dtype=torch.float64)
    dq, dj = torch.autograd.grad(y, (q, joined), g)
    want, off = torch.zeros(a, nq, d, dtype=torch.float64), 0
    for r, m in plan:
        n, k = m.shape
        keys = joined[off:off + n * k].view(n, k, d)
        off += n * k
        kk = keys[:, None]
        want = want.index_copy(0, r, F.scaled_dot_product_attention(q[r][:, None], kk, kk, attn_mask=m[:, None, None, :],
                                                                     scale=0.4)[:, 0])
    wq, wj = torch.autograd.grad(want, (q, joined), g)
    _close(y, want, atol=1e-12)
    _close(dq, wq, atol=1e-10)
    _close(dj, wj, atol=1e-10)
    assert torch.all(y[[1, 3, 6]] == 0) and torch.all(dq[[1, 3, 6]] == 0)
    slot_kept = torch.cat([m.reshape(-1) for m in masks])
    assert torch.all(dj[~slot_kept] == 0)


@pytest.mark.parametrize("nq,d", [(48, 64), (5, 8), (8, 24)])
def test_chunked_key_attention_kernel_equals_the_pytorch_version(nq, d, monkeypatch):
    """The C kernel keys.c (float32: probabilities kept transposed, every product on gemm.c's tile)
    gives _ChunkedKeyAttention's output and query / joined-key gradients of the PyTorch version, on
    one thread and split over two; chunks wider than one block of the sum (531 keys > 256), query
    and channel counts off the 6 x 16 tile, rows in no chunk (0, no gradient), masked slots (no gradient)."""
    from fimp.model import kernels, layers
    from fimp.model import linear as lin

    if kernels.kernel("keys") is None:
        pytest.skip(f"the lane attention kernel is unavailable here: {kernels.kernel_failure('keys')}")
    monkeypatch.setattr(lin, "gemm_enabled", lambda: True)
    g = torch.Generator().manual_seed(nq + d)
    a = 31
    q = torch.randn(a, nq, d, generator=g, requires_grad=True)
    perm = torch.randperm(a, generator=g)
    plan, slots = [], 0
    for s, e, nk in ((0, 7, 531), (7, 20, 97), (20, 27, 5)):  # rows perm[27:] in no chunk
        cnt = torch.randint(1, nk + 1, (e - s,), generator=g)
        cnt[0] = nk
        plan.append((perm[s:e], torch.arange(nk)[None, :] < cnt[:, None]))
        slots += (e - s) * nk
    joined = torch.randn(slots, d, generator=g, requires_grad=True)
    go = torch.randn(a, nq, d, generator=g)
    runs = {}
    threads = torch.get_num_threads()
    try:
        for name, use, n_threads in (("torch", False, 1), ("kernel", True, 1), ("kernel2", True, 2)):
            monkeypatch.setattr(layers, "_keys_kernel", lambda q_, j_, u=use: u)
            torch.set_num_threads(n_threads)
            y = layers._ChunkedKeyAttention.apply(q, joined, plan, 0.3)
            runs[name] = (y.detach(), *torch.autograd.grad(y, (q, joined), go))
    finally:
        torch.set_num_threads(threads)
    for name in ("kernel", "kernel2"):
        for got, want in zip(runs[name], runs["torch"], strict=True):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))
    y, dq, dj = runs["kernel"]
    assert torch.equal(runs["kernel2"][0], y)  # the agents split between threads: the same sums
    none = perm[27:]
    assert torch.all(y[none] == 0) and torch.all(dq[none] == 0)
    assert torch.all(dj[~torch.cat([m.reshape(-1) for _, m in plan])] == 0)
    monkeypatch.undo()  # the real gate (the kernel on where gemm_enabled, float32 only)
    monkeypatch.setattr(lin, "gemm_enabled", lambda: True)
    assert layers._keys_kernel(q, joined) and not layers._keys_kernel(q.double(), joined.double())


def test_chunked_lane_attention_runs_as_one_node_under_autograd():
    """The fast path's future agent-lane attention under autograd goes through _ChunkedKeyAttention
    (one node for all chunks) and gives the same output and gradients as the per-chunk path."""

    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY, hidden=16, heads=4)
    model = _model(cfg)
    model.set_fast_path(True)
    batch = _batch(_scene(1, agents=6), _scene(2, agents=4))
    lanes = model.lanes(batch)
    block = model.future.lane[0]
    x = torch.randn(lanes.index.agents, cfg.num_modes, cfg.hidden, requires_grad=True)
    y = block(x, lanes=lanes, region="future")
    names, seen, todo = set(), set(), [y.grad_fn]
    while todo:  # every node of the block's graph (the lane MLP's nodes included)
        fn = todo.pop()
        if fn is None or id(fn) in seen:
            continue
        seen.add(id(fn))
        names.add(type(fn).__name__)
        todo.extend(nxt for nxt, _ in fn.next_functions)
    assert any("ChunkedKeyAttention" in n for n in names)
    gx, gk = torch.autograd.grad(y.sum(), (x, lanes.packed["keys"]), retain_graph=True)
    chunks = lanes.chunks("future")
    joined, chunks.joined = chunks.joined, None  # the per-chunk path
    try:
        y2 = block(x, lanes=lanes, region="future")
        gx2, gk2 = torch.autograd.grad(y2.sum(), (x, lanes.packed["keys"]))
    finally:
        chunks.joined = joined
    _close(y, y2, atol=1e-5)
    _close(gx, gx2, atol=1e-5)
    _close(gk, gk2, atol=1e-5)
