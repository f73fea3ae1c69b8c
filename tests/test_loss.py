"""FIMP loss: Laplace NLL, winner-takes-all, endpoint-error classification, masking."""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F

from fimp.data.features import collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.model import FIMPOutput
from fimp.train.loss import endpoint_error, fimp_loss, laplace_nll, wta_best_mode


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
