"""The optional auxiliary affinity loss (fimp.train.loss.affinity_aux_loss, FIMPConfig.affinity_aux_weight)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fimp.data.features import collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.model import FIMP, FIMPConfig
from fimp.train.loss import affinity_aux_loss, future_positions_scene, model_loss

TINY = FIMPConfig(
    hidden=32, heads=4, ffn_ratio=2, dropout=0.0, num_modes=3, num_zones=5, encoder_layers=1,
    history_agent_layers=1, future_agent_layers=1, temporal_layers=1, top_k=3, num_history=20, num_future=30,
)


def _batch(*seeds: int, agents: int = 7):
    return collate([scene_to_features(make_synthetic_scene(num_agents=agents, num_lanes=30, seed=s)) for s in seeds])


def _gt_logits(batch, m: int, z: int, temperature: float, sign: float = -1.0) -> torch.Tensor:
    """Affinity logits equal to sign * (true distance at each zone end) / temperature, every mode."""
    gt = future_positions_scene(batch)
    t = gt.shape[2]
    per_zone = [sign * torch.cdist(gt[:, :, (zi + 1) * (t // z) - 1], gt[:, :, (zi + 1) * (t // z) - 1]) / temperature
                for zi in range(z)]
    return torch.stack(per_zone, 1)[:, None].expand(-1, m, -1, -1, -1).clone()


def test_future_positions_scene_are_a_rigid_copy_of_world_positions():
    batch = _batch(0, 1)
    scene = future_positions_scene(batch).double()
    world = batch.agent_to_world(batch.fut)
    for t in (0, 14, 29):
        torch.testing.assert_close(torch.cdist(scene[:, :, t], scene[:, :, t]), torch.cdist(world[:, :, t], world[:, :, t]),
                                   atol=1e-3, rtol=0)
    # at the current position (fut = 0) the scene-frame position is batch.pos
    zero = dataclasses.replace(batch, fut=torch.zeros_like(batch.fut))
    torch.testing.assert_close(future_positions_scene(zero)[:, :, 0], batch.pos.float())


def test_loss_is_zero_for_the_true_ranking_and_grows_when_it_is_reversed():
    batch = _batch(0, 1)
    rows = batch.agent_mask & batch.fut_mask.any(-1)
    best = torch.zeros(rows.shape, dtype=torch.long)
    perfect = affinity_aux_loss(_gt_logits(batch, 3, 5, 5.0), batch, best, rows, temperature=5.0)
    assert float(perfect) == pytest.approx(0.0, abs=1e-5)
    flat = affinity_aux_loss(torch.zeros(2, 3, 5, *rows.shape[1:], rows.shape[1]), batch, best, rows, 5.0)
    reversed_ = affinity_aux_loss(_gt_logits(batch, 3, 5, 5.0, sign=1.0), batch, best, rows, 5.0)
    assert float(flat) > 0.05
    assert float(reversed_) > float(flat)


def test_only_the_winning_mode_of_each_agent_counts():
    batch = _batch(2)
    rows = batch.agent_mask & batch.fut_mask.any(-1)
    aff = _gt_logits(batch, 3, 5, 5.0)
    best = torch.full(rows.shape, 1, dtype=torch.long)
    base = affinity_aux_loss(aff, batch, best, rows, 5.0)
    other = aff.clone()
    other[:, [0, 2]] = torch.randn_like(other[:, [0, 2]]) * 10  # modes that are nobody's winner
    assert float(affinity_aux_loss(other, batch, best, rows, 5.0)) == pytest.approx(float(base), abs=1e-6)
    other[:, 1] = torch.randn_like(other[:, 1]) * 10
    assert float(affinity_aux_loss(other, batch, best, rows, 5.0)) > float(base) + 0.05


def test_padding_and_invalid_partners_are_ignored():
    batch = _batch(3, agents=6)
    rows = batch.agent_mask & batch.fut_mask.any(-1)
    best = torch.zeros(rows.shape, dtype=torch.long)
    aff = torch.randn(1, 3, 5, rows.shape[1], rows.shape[1])
    base = affinity_aux_loss(aff, batch, best, rows, 5.0)
    # an agent without ground truth at a zone end is neither a target nor a row there
    fm = batch.fut_mask.clone()
    fm[0, 5] = False
    masked = dataclasses.replace(batch, fut_mask=fm)
    aff2 = aff.clone()
    aff2[..., 5] = 1e3  # huge logit towards the agent without ground truth: must not matter
    aff2[..., 5, :] = torch.randn_like(aff2[..., 5, :])
    a = affinity_aux_loss(aff, masked, best, rows & fm.any(-1), 5.0)
    b = affinity_aux_loss(aff2, masked, best, rows & fm.any(-1), 5.0)
    assert float(a) == pytest.approx(float(b), abs=1e-5)
    assert float(a) != pytest.approx(float(base), abs=1e-6)


def test_aux_loss_trains_the_affinity_projection_and_ranks_partners():
    cfg = dataclasses.replace(TINY, affinity_aux_weight=1.0, reg_weight=0.0, cls_weight=0.0)
    torch.manual_seed(0)
    model = FIMP(cfg).train()
    batch = _batch(0, 1, 2, agents=8)
    losses = model_loss(model(batch), batch, model.cfg)
    assert set(losses) == {"loss", "reg", "cls", "aff"}
    losses["loss"].backward()
    for mod in (model.future.matching.feat, model.future.matching.pose):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in mod.parameters())
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = float(losses["aff"])
    for _ in range(40):
        opt.zero_grad()
        out = model_loss(model(batch), batch, model.cfg)
        out["loss"].backward()
        opt.step()
    assert float(out["aff"]) < 0.5 * first


def test_default_is_off_and_config_errors_are_clear():
    batch = _batch(0)
    torch.manual_seed(0)
    model = FIMP(TINY).eval()
    assert "aff" not in model_loss(model(batch), batch, model.cfg)
    with pytest.raises(ValueError, match="affinity_aux_weight"):
        dataclasses.replace(TINY, affinity_aux_weight=1.0, matching="nearest")
    with pytest.raises(ValueError, match="affinity_aux_weight"):
        dataclasses.replace(TINY, affinity_aux_weight=1.0, future_agent_agent=False)
    with pytest.raises(ValueError, match="affinity_aux_temperature"):
        dataclasses.replace(TINY, affinity_aux_weight=1.0, affinity_aux_temperature=0.0)
