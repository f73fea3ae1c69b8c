"""FIMP loss: Laplace NLL, winner-takes-all, endpoint-error classification, masking."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fimp.data.features import collate, scene_to_features
from fimp.data.geometry import centerline_distance
from fimp.data.synthetic import make_synthetic_scene
from fimp.metrics import distance_to_segments
from fimp.model import FIMPConfig, FIMPOutput
from fimp.train.loss import (
    collision_loss,
    endpoint_error,
    fimp_loss,
    laplace_nll,
    model_loss,
    offroad_loss,
    scene_best_mode,
    wta_best_mode,
)


def test_laplace_nll_equals_torch_distribution():
    torch.manual_seed(0)
    loc, target = torch.randn(4, 6, 30, 2), torch.randn(4, 6, 30, 2)
    scale = torch.rand(4, 6, 30, 2) + 0.05
    want = -torch.distributions.Laplace(loc, scale).log_prob(target).sum(-1)
    assert torch.allclose(laplace_nll(loc, scale, target), want, atol=1e-5)


def test_wta_picks_lowest_ade_over_valid_steps():
    gt = torch.zeros(1, 5, 2)
    mask = torch.tensor([[True, True, True, False, False]])
    loc = torch.zeros(1, 3, 5, 2)
    loc[0, 0] = 1.0  # ADE sqrt(2) everywhere
    loc[0, 1, :3] = 0.1  # best on the valid steps ...
    loc[0, 1, 3:] = 100.0  # ... terrible where the ground truth is missing (ignored)
    loc[0, 2, :3] = 0.5
    assert int(wta_best_mode(loc, gt, mask)[0]) == 1
    assert int(wta_best_mode(loc, gt, torch.ones(1, 5, dtype=torch.bool))[0]) == 2
    fde = endpoint_error(loc, gt, mask)  # last valid step is index 2
    assert torch.allclose(fde[0], torch.tensor([2**0.5, 0.1 * 2**0.5, 0.5 * 2**0.5]))


def _batch():
    scenes = [make_synthetic_scene(num_agents=5, num_lanes=20, seed=s) for s in range(2)]
    return collate([scene_to_features(s) for s in scenes])


def _outputs(batch, m=3, seed=0, requires_grad=False):
    g = torch.Generator().manual_seed(seed)
    b, n, t = batch.fut.shape[:3]
    loc = batch.fut[:, :, None] + torch.randn(b, n, m, t, 2, generator=g)
    scale = torch.rand(b, n, m, t, 2, generator=g) + 0.2
    d = torch.rand(b, n, m, generator=g) * 3
    out = FIMPOutput(loc=loc, scale=scale, pred_error=d, prob=torch.softmax(-d, -1))
    if requires_grad:
        for x in (out.loc, out.scale, out.pred_error):
            x.requires_grad_(True)
    return out


def test_loss_matches_hand_computation():
    batch = _batch()
    out = _outputs(batch)
    losses = fimp_loss(out, batch)
    mask = batch.fut_mask & batch.predict_mask[..., None]
    nll_sum, nll_cnt, cls_terms = 0.0, 0, []
    for b in range(batch.num_scenes):
        for i in range(batch.agent_mask.shape[1]):
            v = mask[b, i]
            if not v.any():
                continue
            err = (out.loc[b, i] - batch.fut[b, i]).norm(dim=-1)  # [M, T]
            ade = err[:, v].mean(-1)
            best = int(ade.argmin())
            nll = -torch.distributions.Laplace(out.loc[b, i, best], out.scale[b, i, best]).log_prob(batch.fut[b, i]).sum(-1)
            nll_sum += float(nll[v].sum())
            nll_cnt += int(v.sum())
            last = int(torch.nonzero(v).max())
            fde = err[:, last]
            cls_terms.append(F.smooth_l1_loss(out.pred_error[b, i], fde, reduction="none"))
    reg = nll_sum / nll_cnt
    cls = float(torch.cat(cls_terms).mean())
    assert abs(float(losses["reg"]) - reg) < 1e-4
    assert abs(float(losses["cls"]) - cls) < 1e-5
    assert abs(float(losses["loss"]) - (reg + cls)) < 1e-4


def test_agents_without_future_or_not_predicted_carry_no_loss():
    batch = _batch()
    fut_mask = batch.fut_mask.clone()
    fut_mask[0, 2] = False  # agent with no valid future
    predict = batch.predict_mask.clone()
    predict[1, 3] = False  # context agent
    batch = dataclasses.replace(batch, fut_mask=fut_mask, predict_mask=predict)
    out = _outputs(batch, requires_grad=True)
    fimp_loss(out, batch)["loss"].backward()
    for x in (out.loc, out.scale, out.pred_error):
        assert x.grad[0, 2].abs().sum() == 0 and x.grad[1, 3].abs().sum() == 0
        assert x.grad[~batch.agent_mask].abs().sum() == 0
    assert out.loc.grad[0, 0].abs().sum() > 0
    # predictions at missing future steps do not matter either
    fut_mask = batch.fut_mask.clone()
    fut_mask[0, 0, 20:] = False
    batch2 = dataclasses.replace(batch, fut_mask=fut_mask)
    out2 = _outputs(batch2)
    base = fimp_loss(out2, batch2)["loss"]
    out2.loc[0, 0, :, 20:] += 50.0
    assert torch.allclose(fimp_loss(out2, batch2)["loss"], base)


def test_no_valid_agent_gives_zero_loss_with_graph():
    batch = _batch()
    batch = dataclasses.replace(batch, fut_mask=torch.zeros_like(batch.fut_mask))
    out = _outputs(batch, requires_grad=True)
    losses = fimp_loss(out, batch)
    assert float(losses["loss"].detach()) == 0.0
    losses["loss"].backward()  # must not raise


def test_joint_loss_uses_one_mode_per_scene():
    """joint_weight = 1: every agent of a scene is scored under the scene's best world (lowest
    summed ADE), which can differ from the agent's own best mode."""
    batch = _batch()
    out = _outputs(batch)
    mask = batch.fut_mask & batch.predict_mask[..., None]
    losses = fimp_loss(out, batch, joint_weight=1.0)
    nll_sum, nll_cnt, differs = 0.0, 0, 0
    for b in range(batch.num_scenes):
        rows = [i for i in range(batch.agent_mask.shape[1]) if mask[b, i].any()]
        ades = []
        for i in rows:
            v = mask[b, i]
            ades.append((out.loc[b, i] - batch.fut[b, i]).norm(dim=-1)[:, v].mean(-1))
        world = int(torch.stack(ades).sum(0).argmin())
        for i, ade in zip(rows, ades, strict=True):
            v = mask[b, i]
            differs += int(ade.argmin()) != world
            nll = -torch.distributions.Laplace(out.loc[b, i, world], out.scale[b, i, world]).log_prob(batch.fut[b, i]).sum(-1)
            nll_sum += float(nll[v].sum())
            nll_cnt += int(v.sum())
    assert differs > 0  # the test would not tell the two losses apart otherwise
    assert abs(float(losses["reg_joint"]) - nll_sum / nll_cnt) < 1e-4
    assert abs(float(losses["reg"]) - nll_sum / nll_cnt) < 1e-4
    agent = fimp_loss(out, batch)
    assert abs(float(losses["reg_agent"]) - float(agent["reg"])) < 1e-6
    assert float(losses["reg_joint"]) > float(agent["reg"])  # per-agent winners fit at least as well
    half = fimp_loss(out, batch, joint_weight=0.5)
    assert abs(float(half["reg"]) - 0.5 * (float(agent["reg"]) + nll_sum / nll_cnt)) < 1e-4
    assert abs(float(half["cls"]) - float(agent["cls"])) < 1e-7  # the confidence term is unchanged


def test_scene_best_mode_sums_over_the_scene_only():
    ade = torch.tensor([[0.0, 5.0], [9.0, 1.0], [1.0, 0.0], [3.0, 2.0]])
    scene = torch.tensor([0, 0, 1, 1])
    # scene 0: mode costs 9 vs 6 -> mode 1 for both; scene 1: 4 vs 2 -> mode 1
    assert scene_best_mode(ade, scene, 2).tolist() == [1, 1, 1, 1]
    ade[1, 0] = 4.0  # scene 0 now costs 4 vs 6 -> mode 0
    assert scene_best_mode(ade, scene, 2).tolist() == [0, 0, 1, 1]


def test_joint_weight_is_validated():
    from fimp.model import FIMPConfig

    batch = _batch()
    with pytest.raises(ValueError, match="joint_weight"):
        fimp_loss(_outputs(batch), batch, joint_weight=1.5)
    with pytest.raises(ValueError, match="joint_weight"):
        FIMPConfig(joint_weight=-0.1)
    with pytest.raises(ValueError, match="collision_radius"):
        FIMPConfig(collision_weight=1.0, collision_radius=0.0)
    with pytest.raises(ValueError, match="collision_weight"):
        FIMPConfig(collision_weight=-1.0)


def _collision_by_hand(out, batch, radius):
    pos = batch.agent_to_scene(out.loc.detach())  # [B, N, M, T, 2]
    gt = batch.agent_to_scene(batch.fut)
    pm = batch.predict_mask & batch.agent_mask
    b, n, m, t, _ = out.loc.shape
    total, rows = 0.0, int(pm.sum()) * m * t
    for s in range(b):
        for i in range(n):
            for j in range(n):
                if i == j or not (pm[s, i] and pm[s, j]):
                    continue
                for k in range(t):
                    if batch.fut_mask[s, i, k] and batch.fut_mask[s, j, k] and float((gt[s, i, k] - gt[s, j, k]).norm()) < radius:
                        continue  # the data itself is that close
                    for mode in range(m):
                        d = float((pos[s, i, mode, k] - pos[s, j, mode, k]).norm())
                        total += max(0.0, 1.0 - d / radius)
    return total / rows


def test_collision_loss_matches_hand_computation_and_exempts_the_data():
    batch = _batch()
    out = _outputs(batch, m=2)
    gt = batch.agent_to_scene(batch.fut)
    gd = (gt[:, :, None] - gt[:, None]).norm(dim=-1)  # [B, N, N, T]
    off = ~torch.eye(gd.shape[1], dtype=torch.bool)[None, :, :, None]
    radius = float(gd[off & (gd > 0)].quantile(0.2))  # a radius at which some true pairs are that close
    assert float(collision_loss(out, batch, radius)) == pytest.approx(_collision_by_hand(out, batch, radius), rel=1e-4)
    assert float(collision_loss(out, batch, radius)) > 0
    # every agent of every scene at one point in every mode: the full penalty wherever the data is apart
    pm = batch.predict_mask & batch.agent_mask
    b, n = pm.shape
    same_loc = torch.zeros_like(out.loc)
    h = batch.heading.double()
    for s in range(b):
        for i in range(n):
            # the agent frame point that lands on the scene origin: R(-h) (0 - p)
            c, si = torch.cos(h[s, i]), torch.sin(h[s, i])
            px, py = batch.pos[s, i].double()
            same_loc[s, i, ..., 0] = float(-(c * px + si * py))
            same_loc[s, i, ..., 1] = float(-(-si * px + c * py))
    same = dataclasses.replace(out, loc=same_loc)
    want = _collision_by_hand(same, batch, radius)
    assert float(collision_loss(same, batch, radius)) == pytest.approx(want, rel=1e-4)
    pairs = int((pm.sum(1) * (pm.sum(1) - 1)).sum())
    assert want < pairs * same_loc.shape[3] / int(pm.sum())  # some (pair, step) were exempt ...
    assert want > 0  # ... not all


def test_collision_loss_pushes_agents_apart_and_only_within_a_mode():
    batch = _batch()
    out = _outputs(batch, m=2)
    radius = 3.0
    loc = out.loc.clone().requires_grad_(True)
    collision_loss(dataclasses.replace(out, loc=loc), batch, radius).backward()
    assert float(collision_loss(out, batch, radius)) > 0 and loc.grad.abs().max() > 0
    # one gradient step lowers the penalty
    moved = dataclasses.replace(out, loc=(loc - 0.05 * loc.grad / loc.grad.abs().max()).detach())
    assert float(collision_loss(moved, batch, radius)) < float(collision_loss(out, batch, radius))
    # swapping the modes of one agent changes which worlds it shares: the penalty is per mode, not pooled
    swapped = out.loc.clone()
    swapped[0, 0] = out.loc[0, 0].flip(0)
    assert float(collision_loss(dataclasses.replace(out, loc=swapped), batch, radius)) != pytest.approx(
        float(collision_loss(out, batch, radius)), rel=1e-6)
    # the loss wires in through the config weight
    base = fimp_loss(out, batch)["loss"]
    with_col = fimp_loss(out, batch, collision_weight=2.0, collision_radius=radius)
    assert float(with_col["loss"]) == pytest.approx(float(base) + 2.0 * float(with_col["col"]), rel=1e-5)


# --- off-road loss --------------------------------------------------------------------------------

@pytest.mark.parametrize("candidates", [1, 8])
def test_lane_distance_is_exact(candidates):
    # short and long segments, crowded scenes (the candidate search must fall back), a lane-less scene
    g = torch.Generator().manual_seed(3)
    b, lanes = 3, 300
    start = torch.rand(b, lanes, 2, generator=g, dtype=torch.float64) * 200 - 100
    length = torch.where(torch.rand(b, lanes, generator=g) < 0.2, 40.0, 3.0).double()
    ang = torch.rand(b, lanes, generator=g, dtype=torch.float64) * 6.3
    end = start + length[..., None] * torch.stack([ang.cos(), ang.sin()], -1)
    end[0, :5] = start[0, :5]  # zero-length segments count as points
    mask = torch.rand(b, lanes, generator=g) < 0.7
    mask[2] = False
    pts = torch.rand(b, 400, 2, generator=g, dtype=torch.float64) * 260 - 130
    d = centerline_distance(pts.reshape(-1, 2), torch.arange(b).repeat_interleave(400), start, end, mask,
                      candidates=candidates).reshape(b, 400)
    want = distance_to_segments(pts.numpy(), start.numpy(), end.numpy(), mask.numpy())
    assert torch.isinf(d[2]).all() and np.isinf(want[2]).all()
    empty = torch.zeros(b, 0, 2, dtype=torch.float64)
    none = centerline_distance(pts[0], torch.zeros(400, dtype=torch.long), empty, empty, torch.zeros(b, 0, dtype=torch.bool))
    assert none.shape == (400,) and torch.isinf(none).all()
    assert np.allclose(d[:2].numpy(), want[:2], atol=1e-6)


def test_lane_distance_gradient_points_away_from_the_lane():
    start, end = torch.tensor([[[0.0, 0.0]]]), torch.tensor([[[10.0, 0.0]]])
    pts = torch.tensor([[4.0, 3.0], [13.0, 4.0]], requires_grad=True)  # above the middle, past the end
    d = centerline_distance(pts, torch.zeros(2, dtype=torch.long), start, end, torch.ones(1, 1, dtype=torch.bool))
    assert torch.allclose(d, torch.tensor([3.0, 5.0]))
    d.sum().backward()
    assert torch.allclose(pts.grad, torch.tensor([[0.0, 1.0], [0.6, 0.8]]), atol=1e-6)


def _scene_to_agent(batch, pts):
    """Agent-frame points [B, N, ..., 2] that land on the scene-frame ``pts`` (same shape)."""
    h = batch.heading.double()
    extra = pts.dim() - 3
    c = torch.cos(h).view(*h.shape, *([1] * extra))
    s = torch.sin(h).view(*h.shape, *([1] * extra))
    q = pts.double() - batch.pos.double().view(*h.shape, *([1] * extra), 2)
    return torch.stack([c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1]], -1).float()


def _lane_batch():
    """Two synthetic scenes whose only lane is the scene-frame x axis; every true future on it,
    except agent 2 of scene 0, which stays 10 m beside it."""
    batch = _batch()
    b, n, t = batch.fut.shape[:3]
    lane_start = torch.tensor([[-500.0, 0.0]]).expand(b, 1, 2).clone()
    lane_end = torch.tensor([[500.0, 0.0]]).expand(b, 1, 2).clone()
    gt = torch.zeros(b, n, t, 2, dtype=torch.float64)
    gt[..., 0] = torch.linspace(-20, 20, t, dtype=torch.float64)
    gt[0, 2, :, 1] = 10.0
    return dataclasses.replace(batch, lane_start=lane_start, lane_end=lane_end,
                               lane_mask=torch.ones(b, 1, dtype=torch.bool), lane_attr=torch.zeros(b, 1, 4, dtype=torch.long),
                               fut=_scene_to_agent(batch, gt))


def test_offroad_loss_by_hand_and_exemptions():
    batch = _lane_batch()
    b, n, t = batch.fut.shape[:3]
    pts = torch.zeros(b, n, 3, t, 2, dtype=torch.float64)
    pts[:, :, 1, :, 1] = 4.0  # 4 m beside the lane: 2.5 m beyond the 1.5 m margin
    pts[:, :, 2, :, 1] = -1.0  # within the margin: no penalty
    out = _outputs(batch)
    out = dataclasses.replace(out, loc=_scene_to_agent(batch, pts))
    pm = batch.predict_mask & batch.agent_mask & batch.fut_mask[:, :, -1]
    carried = pm.clone()
    carried[0, 2] = False  # its ground truth is off the lane itself
    assert carried.sum() < pm.sum()
    # per carried row the modes' excess is 0, 2.5, 0: the mean over (agent, mode) is 2.5 / 3
    assert float(offroad_loss(out, batch, margin=1.5)) == pytest.approx(2.5 / 3, rel=1e-5)
    # the exempt agent's modes do not count, however far they are
    far = pts.clone()
    far[0, 2] = 50.0
    far_out = dataclasses.replace(out, loc=_scene_to_agent(batch, far))
    assert float(offroad_loss(far_out, batch, margin=1.5)) == pytest.approx(2.5 / 3, rel=1e-5)
    # a non-predicted agent does not count either
    not_pred = dataclasses.replace(batch, predict_mask=batch.predict_mask & ~carried.new_zeros(b, n).index_fill_(1, torch.tensor([0]), True))
    far2 = pts.clone()
    far2[:, 0] = 80.0
    assert float(offroad_loss(dataclasses.replace(out, loc=_scene_to_agent(batch, far2)), not_pred, margin=1.5)) == pytest.approx(2.5 / 3, rel=1e-5)
    # a wider margin forgives the 4 m mode
    assert float(offroad_loss(out, batch, margin=4.5)) == 0.0
    # several steps: the same excess at every step gives the same mean
    assert float(offroad_loss(out, batch, margin=1.5, steps=[4, 9, t - 1])) == pytest.approx(2.5 / 3, rel=1e-5)
    with pytest.raises(ValueError, match="offroad steps"):
        offroad_loss(out, batch, steps=[t])
    # probability weighting: the expected excess, 2.5 m times mode 1's probability, averaged over the rows
    prob = torch.tensor([0.2, 0.5, 0.3]).expand(b, n, 3)
    weighted = dataclasses.replace(out, prob=prob)
    assert float(offroad_loss(weighted, batch, margin=1.5, modes="probability")) == pytest.approx(2.5 * 0.5, rel=1e-5)
    uneven = prob.clone()
    uneven[1, :] = torch.tensor([0.9, 0.05, 0.05])  # scene 1's rows put little weight on the far mode
    rows = [int(carried[k].sum()) for k in range(b)]
    want = 2.5 * (0.5 * rows[0] + 0.05 * rows[1]) / sum(rows)
    assert float(offroad_loss(dataclasses.replace(out, prob=uneven), batch, margin=1.5, modes="probability")) == pytest.approx(want, rel=1e-5)
    with pytest.raises(ValueError, match="offroad modes"):
        offroad_loss(out, batch, modes="top")


def test_offroad_loss_pulls_modes_back_and_wires_into_the_loss():
    batch = _lane_batch()
    out = _outputs(batch, m=3)
    b, n, t = batch.fut.shape[:3]
    pts = batch.agent_to_scene(out.loc) + torch.tensor([0.0, 6.0], dtype=torch.float64)  # everyone 6 m beside
    loc = _scene_to_agent(batch, pts).requires_grad_(True)
    moved_out = dataclasses.replace(out, loc=loc)
    off = offroad_loss(moved_out, batch)
    off.backward()
    assert off.item() > 0 and loc.grad.abs().max() > 0
    stepped = dataclasses.replace(out, loc=(loc - 0.5 * loc.grad / loc.grad.abs().max()).detach())
    assert float(offroad_loss(stepped, batch)) < off.item()
    # the config weight and margin reach fimp_loss through model_loss
    cfg = FIMPConfig(num_history=batch.num_history, num_future=t, num_modes=3, num_zones=1,
                     offroad_weight=2.0, offroad_margin=1.0)
    base = fimp_loss(moved_out, batch)["loss"]
    res = model_loss(moved_out, batch, cfg)
    assert float(res["off"]) == pytest.approx(float(offroad_loss(moved_out, batch, margin=1.0, steps=[t - 1])), rel=1e-6)
    assert float(res["loss"]) == pytest.approx(float(base) + 2.0 * float(res["off"]), rel=1e-5)
    with pytest.raises(ValueError, match="offroad_weight"):
        FIMPConfig(offroad_weight=-1.0)
    with pytest.raises(ValueError, match="offroad_modes"):
        FIMPConfig(offroad_modes="top")
    # the probability weights are detached: the ranking gets no gradient from the term
    prob = torch.softmax(torch.randn(b, n, 3), -1).requires_grad_(True)
    loc2 = loc.detach().clone().requires_grad_(True)
    offroad_loss(dataclasses.replace(out, loc=loc2, prob=prob), batch, modes="probability").backward()
    assert prob.grad is None and loc2.grad.abs().max() > 0
    # "ranking": the same value with the probabilities attached; with only mode 1 off the lane, the
    # gradient moves probability from mode 1 to the others
    on_lane = batch.agent_to_scene(out.loc).clone()
    on_lane[..., 1, :, :] += torch.tensor([0.0, 6.0], dtype=torch.float64)  # only mode 1 leaves the lane
    logits = torch.zeros(b, n, 3, requires_grad=True)
    ranked = dataclasses.replace(out, loc=_scene_to_agent(batch, on_lane), prob=torch.softmax(logits, -1))
    detached_value = offroad_loss(ranked, batch, modes="probability")
    value = offroad_loss(ranked, batch, modes="ranking")
    assert float(value) == pytest.approx(float(detached_value), rel=1e-6) and float(value) > 0
    value.backward()
    pm = batch.predict_mask & batch.agent_mask & batch.fut_mask[:, :, -1]
    carried = pm.clone()
    carried[0, 2] = False  # exempt: its ground truth is off the lane itself
    g = logits.grad[carried]
    assert bool((g[:, 1] > 0).all()) and bool((g[:, 1] > g[:, [0, 2]].max(-1).values + 0.01).all())  # descent moves mass off mode 1
    assert float(logits.grad[~carried].abs().max()) == 0.0
    cfg_rank = FIMPConfig(num_history=batch.num_history, num_future=t, num_modes=3, num_zones=1,
                          offroad_weight=1.0, offroad_modes="ranking")
    assert float(model_loss(ranked, batch, cfg_rank)["off"]) == pytest.approx(float(value), rel=1e-6)
    # "ranking_only": the same value and the same probability gradient, none on the locations
    loc3 = _scene_to_agent(batch, on_lane).requires_grad_(True)
    logits3 = torch.zeros(b, n, 3, requires_grad=True)
    only = offroad_loss(dataclasses.replace(out, loc=loc3, prob=torch.softmax(logits3, -1)), batch, modes="ranking_only")
    assert float(only) == pytest.approx(float(value), rel=1e-6)
    only.backward()
    assert loc3.grad is None or float(loc3.grad.abs().max()) == 0.0
    assert torch.allclose(logits3.grad, logits.grad, rtol=1e-5, atol=1e-7)


def test_offroad_loss_without_lanes_is_zero_and_attached():
    batch = _lane_batch()
    batch = dataclasses.replace(batch, lane_mask=torch.zeros_like(batch.lane_mask))
    out = _outputs(batch, requires_grad=True)
    off = offroad_loss(out, batch)
    assert float(off) == 0.0
    off.backward()
    assert out.loc.grad is not None and float(out.loc.grad.abs().max()) == 0.0
