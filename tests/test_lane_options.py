"""The opt-in lane options of fimp.model (issue 10): scaled lane features, the agent-lane distance
bias and the lane context (where a lane leads). Defaults stay Eq. 7 (guarded by
tests/test_pretrained_outputs.py); here the options themselves."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from fimp.analysis.mapuse import LaneAttentionRecorder, cross_attention_weights, embedding_sensitivity
from fimp.data.features import Batch, collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.model import FIMP, FIMPConfig
from fimp.model.lanes import CONTEXT_FEATURES, LaneEncoder, lane_context_features
from fimp.model.layers import CrossAttentionBlock
from fimp.train.loss import model_loss

TINY = FIMPConfig(
    hidden=32, heads=4, ffn_ratio=2, dropout=0.0, num_modes=3, num_zones=5, encoder_layers=1,
    history_agent_layers=1, future_agent_layers=1, temporal_layers=1, top_k=3,
)
ALL = {"lane_features": "scaled", "lane_distance_bias": True, "lane_context": True}
OPTIONS = [
    {"lane_features": "scaled"},
    {"lane_distance_bias": True},
    {"lane_context": True},
    ALL,
    {**ALL, "future_lane_shift": 30.0, "lane_distance_scale": 5.0},
]


def _batch(*scenes) -> Batch:
    return collate([scene_to_features(s) for s in scenes])


def _scene(seed: int = 0, agents: int = 6, lanes: int = 60, **kw):
    return make_synthetic_scene(num_agents=agents, num_lanes=lanes, seed=seed, **kw)


def _model(cfg: FIMPConfig, seed: int = 0, fast: bool = False) -> FIMP:
    torch.manual_seed(seed)
    return FIMP(cfg, fast_path=fast).eval()


def _close(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-4) -> None:
    assert torch.allclose(a, b, atol=atol, rtol=1e-4), float((a - b).abs().max())


# --------------------------------------------------------------------------- parameters


def test_defaults_are_off_and_options_add_only_their_parameters():
    cfg = FIMPConfig()
    assert (cfg.lane_features, cfg.lane_distance_bias, cfg.lane_context) == ("raw", False, False)
    base = dict(_model(TINY).named_parameters())
    opt = dict(_model(dataclasses.replace(TINY, **ALL)).named_parameters())
    assert not any("distance_slope" in k for k in base)
    assert set(opt) - set(base) == {"history.lane.0.distance_slope", "future.lane.0.distance_slope"}
    assert opt["history.lane.0.distance_slope"].shape == (TINY.heads,)
    # the lane MLP reads 7 scaled geometry + 6 context inputs instead of 4 raw metres
    assert base["lanes.mlp.net.0.weight"].shape[1] + 3 + len(CONTEXT_FEATURES) == opt["lanes.mlp.net.0.weight"].shape[1]
    for k in base:
        if k != "lanes.mlp.net.0.weight":
            assert base[k].shape == opt[k].shape, k
    slopes = torch.nn.functional.softplus(opt["history.lane.0.distance_slope"].detach())
    _close(slopes, torch.tensor([2.0, 2.0 / 16 ** (1 / 3), 2.0 / 16 ** (2 / 3), 0.125]), atol=1e-5)


@pytest.mark.parametrize(
    "kw,msg",
    [
        ({"lane_features": "log"}, "lane_features='log' is not one of ('raw', 'scaled')"),
        ({"lane_distance_bias": "yes"}, "lane_distance_bias must be true or false, got 'yes'"),
        ({"lane_context": 1}, "lane_context must be true or false, got 1"),
        ({"lane_distance_scale": 0.0}, "lane_distance_scale must be a finite number of metres > 0, got 0.0"),
        ({"lane_distance_scale": -5}, "lane_distance_scale must be a finite number of metres > 0, got -5"),
        ({"lane_distance_scale": float("nan")}, "lane_distance_scale must be a finite number of metres > 0, got nan"),
        ({"lane_distance_scale": "10"}, "lane_distance_scale must be a finite number of metres > 0, got '10'"),
    ],
)
def test_bad_lane_option_values_give_one_clear_line(kw, msg):
    with pytest.raises(ValueError) as err:
        FIMPConfig.from_dict({**TINY.to_dict(), **kw})
    assert str(err.value) == msg and "\n" not in str(err.value)


# --------------------------------------------------------------------------- edge cases


def _far_lanes(batch: Batch, shift: float) -> Batch:
    """Every lane moved ``shift`` metres away (beyond both regions when shift > 150)."""
    off = torch.tensor([shift, -shift])
    return dataclasses.replace(batch, lane_start=batch.lane_start + off, lane_end=batch.lane_end + off)


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("opts", OPTIONS)
def test_options_run_without_lanes_with_one_agent_and_far_lanes(opts, fast):
    cfg = dataclasses.replace(TINY, **opts)
    model = _model(cfg, fast=fast)
    base = _batch(_scene(0), _scene(1, agents=3))
    cases = {
        "plain": base,
        "no lane slot": dataclasses.replace(base, **{f.name: getattr(base, f.name)[:, :0]
                                                      for f in dataclasses.fields(base) if f.name.startswith("lane_")}),
        "all lanes masked": dataclasses.replace(base, lane_mask=torch.zeros_like(base.lane_mask)),
        "one agent": _batch(_scene(2, agents=1)),
        "lanes beyond the radius": _far_lanes(base, 500.0),
        "some lanes beyond the radius": _far_lanes(base, 60.0),
    }
    outs = {}
    for name, batch in cases.items():
        model.eval()
        with torch.no_grad():
            out = model(batch)
        am = batch.agent_mask
        assert torch.isfinite(out.loc[am]).all() and torch.isfinite(out.pred_error[am]).all(), name
        outs[name] = out
        model.train()
        loss = model_loss(model(batch), batch, cfg)["loss"]
        loss.backward()
        assert torch.isfinite(loss), name
        model.zero_grad()
    # with no lane in reach the lane modules change nothing: all three no-lane cases agree
    am = base.agent_mask
    _close(outs["no lane slot"].loc[am], outs["all lanes masked"].loc[am], atol=1e-5)
    _close(outs["lanes beyond the radius"].loc[am], outs["all lanes masked"].loc[am], atol=1e-5)
    assert (outs["plain"].loc[am] - outs["all lanes masked"].loc[am]).abs().max() > 1e-4


@pytest.mark.parametrize("opts", OPTIONS)
def test_options_fast_path_equals_plain_maths(opts):
    cfg = dataclasses.replace(TINY, **opts)
    batch = _batch(_scene(0, agents=7), _scene(1, agents=4))
    plain, fast = _model(cfg), _model(cfg, fast=True)
    for model in (plain, fast):
        model.train()
        model_loss(model(batch), batch, cfg)["loss"].backward()
    am = batch.agent_mask
    with torch.no_grad():
        a, b = plain.eval()(batch), fast.eval()(batch)
    _close(b.loc[am], a.loc[am])
    _close(b.pred_error[am], a.pred_error[am])
    gp = {n: p.grad for n, p in plain.named_parameters()}
    gf = {n: p.grad for n, p in fast.named_parameters()}
    for name, g in gp.items():
        assert g is not None and gf[name] is not None, name
        scale = float(g.abs().max()) + 1e-6
        assert float((gf[name] - g).abs().max()) <= 1e-3 * scale + 1e-6, name
    if cfg.lane_distance_bias:  # the slopes are trained by the forecasting loss
        assert float(gp["history.lane.0.distance_slope"].abs().sum()) > 0
        assert float(gp["future.lane.0.distance_slope"].abs().sum()) > 0


# --------------------------------------------------------------------------- invariance


def _rotate_batch(batch: Batch, ang: float, t: tuple[float, float]) -> Batch:
    c, s = math.cos(ang), math.sin(ang)
    rot, tt = torch.tensor([[c, -s], [s, c]]), torch.tensor(t)

    def tf(x):
        return x @ rot.T + tt

    return dataclasses.replace(batch, pos=tf(batch.pos), heading=batch.heading + ang,
                               lane_start=tf(batch.lane_start), lane_end=tf(batch.lane_end))


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("opts", OPTIONS)
def test_options_are_invariant_to_a_global_rotation_and_translation(opts, fast):
    """The batch-level SE(2) test of tests/test_model.py (test_se2_invariance_at_batch_level) with
    the lane options on; the lane context must also come out the same (it is computed in the scene
    frame, from relative quantities only)."""
    cfg = dataclasses.replace(TINY, **opts)
    batch = _batch(_scene(4, agents=8), _scene(5, agents=6))
    moved = _rotate_batch(batch, 0.9, (730.0, -412.0))
    model = _model(cfg, fast=fast)
    with torch.no_grad():
        o0, o1 = model(batch), model(moved)
    m = batch.agent_mask
    _close(o0.loc[m], o1.loc[m], atol=2e-3)
    _close(o0.pred_error[m], o1.pred_error[m], atol=2e-3)
    c0 = lane_context_features(batch.lane_start, batch.lane_end, batch.lane_attr, batch.lane_mask, 10.0)
    c1 = lane_context_features(moved.lane_start, moved.lane_end, moved.lane_attr, moved.lane_mask, 10.0)
    _close(c0, c1, atol=1e-3)


# --------------------------------------------------------------------------- distance bias


def test_distance_bias_lowers_attention_to_far_lanes():
    """Identical keys at different distances: without the bias the attention is uniform, with it
    every head's weight falls with distance, and a far lane gets less than the uniform share."""
    torch.manual_seed(0)
    dist = torch.tensor([[1.0, 5.0, 20.0, 45.0, 90.0]])
    keys = torch.randn(1, 1, 32).expand(1, 5, 32)  # one lane embedding, five distances
    mask = torch.ones(1, 5, dtype=torch.bool)
    x = torch.randn(1, 2, 32)
    blk = CrossAttentionBlock(32, 4, 2, 0.0, distance_bias=True).eval()
    plain = CrossAttentionBlock(32, 4, 2, 0.0).eval()
    plain.load_state_dict({k: v for k, v in blk.state_dict().items() if k != "distance_slope"})
    with torch.no_grad():
        w0 = cross_attention_weights(plain, x, keys, mask)
        w = cross_attention_weights(blk, x, keys, mask, key_dist=dist)  # [1, heads, Q, K]
    _close(w0, torch.full_like(w0, 0.2), atol=1e-6)
    assert (w[..., 1:] < w[..., :-1]).all()  # strictly falling with distance, every head and query
    assert (w[..., 3:] < 0.2).all() and (w[:, 0, :, 3:] < 1e-3).all()  # the most local head ignores them
    # the block's own output uses those weights (plain and fast path): distinct keys now
    keys2 = torch.randn(1, 5, 32)
    with torch.no_grad():
        w2 = cross_attention_weights(blk, x, keys2, mask, key_dist=dist)
    for fast in (False, True):
        blk.fast = fast
        with torch.no_grad():
            y = blk(x, keys2, mask, None, dist)
            y_nobias = blk(x, keys2, mask)
            # recompute the output from the recorded weights: the bias is what the block applies
            k, v = blk.kv(keys2).chunk(2, -1)
            msg = torch.einsum("rhqk,rkhd->rqhd", w2, v.reshape(1, 5, 4, 8)).reshape(1, 2, 32)
            z = x + blk.out(msg)
            want = z + blk.ffn(blk.norm2(z))
        _close(y, want, atol=1e-5)
        assert (y - y_nobias).abs().max() > 1e-3
    # a masked near lane stays masked
    mask2 = mask.clone()
    mask2[0, 0] = False
    with torch.no_grad():
        assert float(cross_attention_weights(blk, x, keys, mask2, key_dist=dist)[..., 0].abs().max()) == 0.0


def test_distance_bias_moves_model_attention_to_near_lanes():
    """In a whole model: the same weights with the bias slopes at their initial values vs ~0 (no
    bias): the history and future attention mass on lanes beyond 20 m drops."""
    cfg = dataclasses.replace(TINY, lane_distance_bias=True)
    batch = _batch(_scene(0, agents=6, lanes=200), _scene(1, agents=4, lanes=200))
    model = _model(cfg)

    def far_mass() -> dict[str, float]:
        with LaneAttentionRecorder(model) as rec, torch.no_grad():
            lanes = model.lanes(batch)
            model(batch)
        out = {}
        for name, dist in (("history/0", lanes.history_dist), ("future/0", lanes.future_dist)):
            w = rec.records[name]  # [A, H, Q, K]
            out[name] = (w * (dist > 20.0)[:, None, None, :]).sum(-1).mean((0, 2))  # per head
        return out

    biased = far_mass()
    with torch.no_grad():
        for blk in (model.history.lane[0], model.future.lane[0]):
            blk.distance_slope.fill_(-30.0)  # softplus -> ~1e-13: no bias
    flat = far_mass()
    for name in biased:
        b, f = biased[name], flat[name]
        assert (f > 0.3).all() and (b < f).all(), (name, b, f)  # every head loses far mass
        assert b[0] < 0.1 * f[0] and b.mean() < 0.75 * f.mean(), (name, b, f)  # the local head most


# --------------------------------------------------------------------------- scaled features and context


def test_scaled_features_keep_direction_and_attributes_at_distance():
    """Untrained encoders: Eq. 7 on raw metres loses almost all of its distinction between along /
    across and plain / junction-left-turn segments from 2 m to 80 m (1 - cosine falls by > 20x,
    as benchmarks/results/map_use.md measured); the scaled inputs keep most of it."""
    sens = {}
    for feats in ("raw", "scaled"):
        torch.manual_seed(0)
        sens[feats] = embedding_sensitivity(LaneEncoder(dataclasses.replace(TINY, lane_features=feats)))
    for what in ("direction", "attributes"):
        kept = {f: (1 - s["80"][what]) / (1 - s["2"][what]) for f, s in sens.items()}
        assert kept["raw"] < 0.05 and kept["scaled"] > 0.25, (what, kept)


def _lanes_batch(scenes: list[list[tuple[tuple[float, float], tuple[float, float], int, int]]]):
    """Batch-shaped lane tensors from per-scene lists of (start, end, is_intersection, turn)."""
    n = max(len(s) for s in scenes)
    b = len(scenes)
    start, end = torch.zeros(b, n, 2), torch.zeros(b, n, 2)
    attr, mask = torch.zeros(b, n, 4, dtype=torch.long), torch.zeros(b, n, dtype=torch.bool)
    for i, segs in enumerate(scenes):
        for j, (s, e, inter, turn) in enumerate(segs):
            start[i, j], end[i, j] = torch.tensor(s), torch.tensor(e)
            attr[i, j, 0], attr[i, j, 2] = inter, turn
            mask[i, j] = True
    return start, end, attr, mask


def test_lane_context_describes_where_a_lane_leads():
    # scene 0: an approach lane of three 5 m pieces ending at (15, 0), then a left-turn junction
    # piece (2 pieces) and a straight junction piece starting there, and an unrelated lane
    scene0 = [
        ((0, 0), (5, 0), 0, 0), ((5, 0), (10, 0), 0, 0), ((10, 0), (15, 0), 0, 0),
        ((15, 0), (18, 2), 1, 1), ((18, 2), (19, 6), 1, 1),
        ((15, 0), (22, 0), 1, 0),
        ((0, 30), (0, 40), 0, 0),
    ]
    # scene 1 starts exactly where scene 0's approach lane ends: scenes never link
    scene1 = [((15, 0), (15, 8), 0, 2), ((0, 0), (0, 5), 0, 0), ((0, 5), (0, 10), 0, 0)]
    start, end, attr, mask = _lanes_batch([scene0, scene1])
    ctx = lane_context_features(start, end, attr, mask, 10.0)
    assert ctx.shape == (2, 7, len(CONTEXT_FEATURES))
    to_end = torch.expm1(ctx[..., 0]) * 10.0
    _close(to_end[0, :3], torch.tensor([15.0, 10.0, 5.0]), atol=1e-4)
    l1, l2 = math.hypot(3, 2), math.hypot(1, 4)
    _close(to_end[0, 3:5], torch.tensor([l1 + l2, l2]), atol=1e-4)
    # the approach lane leads to a straight and a left piece, not to a right one
    assert ctx[0, :3, 3:].tolist() == [[1.0, 1.0, 0.0]] * 3
    assert ctx[0, 3:, 3:].abs().sum() == 0  # nothing starts where the junction pieces end
    # the left piece's chain ends heading (1, 4): relative to its first piece (3, 2)
    ang = math.atan2(4, 1) - math.atan2(2, 3)
    _close(ctx[0, 3, 1:3], torch.tensor([math.cos(ang), math.sin(ang)]), atol=1e-5)
    _close(ctx[0, :3, 1:3], torch.tensor([[1.0, 0.0]] * 3), atol=1e-6)
    # scene 1: its lanes do not lead into scene 0's pieces, and its own two-piece lane is one chain
    assert ctx[1, :, 3:].abs().sum() == 0
    _close(to_end[1, 1:3], torch.tensor([10.0, 5.0]), atol=1e-4)
    # padded slots do not join chains: scene 1's padding after (0, 10) holds zeros
    assert torch.isfinite(ctx).all()
    # a different attribute breaks the chain even where the pieces join
    attr2 = attr.clone()
    attr2[0, 2, 1] = 1
    ctx2 = lane_context_features(start, end, attr2, mask, 10.0)
    _close(torch.expm1(ctx2[0, :3, 0]) * 10.0, torch.tensor([10.0, 5.0, 5.0]), atol=1e-4)
    # pieces 0-1 now end at (10, 0), where the chain of piece 2 (turn none) starts
    assert ctx2[0, :2, 3:].tolist() == [[1.0, 0.0, 0.0]] * 2 and ctx2[0, 2, 3:].tolist() == [1.0, 1.0, 0.0]


def _many_chain_scene(rng: torch.Generator, chains: int) -> list:
    """``chains`` lanes of 1-4 pieces at scene coordinates up to ~150 m; about half of them start
    exactly where an earlier lane ends (a successor), with random turn marks."""
    segs, ends = [], []
    for _ in range(chains):
        if ends and torch.rand(1, generator=rng) < 0.5:
            p = ends[int(torch.randint(len(ends), (1,), generator=rng))]
        else:
            p = tuple((torch.rand(2, generator=rng) * 300 - 150).tolist())
        inter, turn = int(torch.randint(2, (1,), generator=rng)), int(torch.randint(3, (1,), generator=rng))
        for _ in range(int(torch.randint(1, 5, (1,), generator=rng))):
            q = tuple((torch.tensor(p) + torch.randn(2, generator=rng) * 3).tolist())
            segs.append((p, q, inter, turn))
            p = q
        ends.append(p)
    return segs


def _context_by_loops(start, end, attr, mask) -> torch.Tensor:
    """The successor flags of :func:`lane_context_features`, straight from its definition, one
    segment at a time in float64 (a chain: consecutive pieces, joined within 1 cm, same attributes)."""
    b, nl = mask.shape
    out = torch.zeros(b, nl, 3)
    for i in range(b):
        n = int(mask[i].sum())
        s, e, a = start[i, :n].double(), end[i, :n].double(), attr[i, :n]
        chain = [0] * n
        for j in range(1, n):
            joined = float((e[j - 1] - s[j]).norm()) <= 1e-2 and bool((a[j - 1] == a[j]).all())
            chain[j] = chain[j - 1] + (0 if joined else 1)
        first = {c: chain.index(c) for c in set(chain)}
        last = {c: n - 1 - chain[::-1].index(c) for c in set(chain)}
        for j in range(n):
            for f in first.values():
                if float((e[last[chain[j]]] - s[f]).norm()) <= 1e-2:
                    out[i, j, min(int(a[f, 2]), 2)] = 1.0
    return out


def test_lane_context_finds_every_successor_among_many_chains():
    # > 25 chains per scene at ~100 m coordinates: torch.cdist's default matrix-product distance
    # rounds exact joins to several cm there and used to miss ~5% of them on SUMO scenes
    rng = torch.Generator().manual_seed(0)
    start, end, attr, mask = _lanes_batch([_many_chain_scene(rng, 60), _many_chain_scene(rng, 45)])
    ctx = lane_context_features(start, end, attr, mask, 10.0)
    want = _context_by_loops(start, end, attr, mask)
    assert want[mask].sum() > 50  # the scenes do have successors
    assert torch.equal(ctx[..., 3:][mask], want[mask])


@pytest.mark.parametrize("seed", [0, 1])
def test_lane_context_for_export_equals_the_compact_version(seed):
    # the trace path (fixed shapes, used by fimp export) computes the same features
    from fimp.model.lanes import _lane_context_static

    rng = torch.Generator().manual_seed(seed)
    scenes = [_many_chain_scene(rng, 40), _many_chain_scene(rng, 3), [((0, 0), (5, 0), 0, 0)]]
    start, end, attr, mask = _lanes_batch(scenes)
    compact = lane_context_features(start, end, attr, mask, 10.0)
    static = _lane_context_static(start, end, attr, mask, 10.0)
    assert static.shape == compact.shape
    _close(static[mask], compact[mask], atol=1e-5)
    assert torch.isfinite(static).all()
    # synthetic scenes through the real feature pipeline (polylines cut into pieces)
    batch = collate([scene_to_features(make_synthetic_scene(num_agents=4, num_lanes=k, seed=seed + k)) for k in (30, 120)])
    args = (batch.lane_start, batch.lane_end, batch.lane_attr, batch.lane_mask, 10.0)
    _close(_lane_context_static(*args)[batch.lane_mask], lane_context_features(*args)[batch.lane_mask], atol=1e-5)
