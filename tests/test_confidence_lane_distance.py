"""The confidence's lane-distance term (``confidence_lane_distance``, not in the paper)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fimp.data.features import collate, scene_to_features
from fimp.data.geometry import centerline_distance, dense_centerline_distance
from fimp.data.synthetic import make_synthetic_scene
from fimp.model import FIMP, FIMPConfig
from fimp.model.head import LANE_DISTANCE_CAP, LANE_DISTANCE_GAIN, LANE_DISTANCE_KNOTS

CFG = FIMPConfig(hidden=16, heads=2, encoder_layers=1, temporal_layers=1, future_agent_layers=1)


def _batch():
    scenes = [make_synthetic_scene(num_agents=6, num_lanes=30, seed=s) for s in range(3)]
    return collate([scene_to_features(s) for s in scenes])


def _pair(fast: bool = False):
    torch.manual_seed(0)
    plain = FIMP(CFG, fast_path=fast).eval()
    grown = FIMP(dataclasses.replace(CFG, confidence_lane_distance=True), fast_path=fast).eval()
    result = grown.load_state_dict(plain.state_dict(), strict=False)
    assert result.missing_keys == ["head.lane_weight"] and not result.unexpected_keys
    return plain, grown


def _endpoint_distance(batch, loc):
    """Metres from every mode's endpoint to the nearest centerline of its scene, [B, N, M]."""
    end = batch.agent_to_scene(loc[:, :, :, -1]).float()
    b, n, m, _ = end.shape
    scene = torch.arange(b)[:, None, None].expand(b, n, m).reshape(-1)
    return centerline_distance(end.reshape(-1, 2), scene, batch.lane_start.float(), batch.lane_end.float(),
                               batch.lane_mask).reshape(b, n, m)


@pytest.mark.parametrize("fast", [False, True])
def test_zero_weights_are_the_paper_head_and_positive_ones_add_the_hinges(fast):
    batch = _batch()
    am = batch.agent_mask
    plain, grown = _pair(fast)
    with torch.no_grad():
        p, g = plain(batch), grown(batch)
        assert torch.equal(grown.head.lane_weight, torch.zeros(len(LANE_DISTANCE_KNOTS)))
        torch.testing.assert_close(g.pred_error[am], p.pred_error[am], rtol=0, atol=0)
        torch.testing.assert_close(g.loc, p.loc, rtol=0, atol=0)
        w = torch.tensor([0.3, 0.0, 0.1, 0.0, 0.2])
        grown.head.lane_weight.copy_(w)
        g = grown(batch)
    # the trajectories do not change, the pre-softplus confidence moves by g * sum_r w_r relu(dist - r)
    torch.testing.assert_close(g.loc, p.loc, rtol=0, atol=0)
    dist = _endpoint_distance(batch, p.loc)[am].clamp_max(LANE_DISTANCE_CAP)
    hinge = torch.relu(dist[..., None] - torch.tensor(LANE_DISTANCE_KNOTS)) @ w * LANE_DISTANCE_GAIN
    pre_p = torch.log(torch.expm1(p.pred_error[am].double()))  # softplus^-1
    pre_g = torch.log(torch.expm1(g.pred_error[am].double()))
    torch.testing.assert_close(pre_g - pre_p, hinge.double(), rtol=1e-4, atol=1e-3)
    assert bool((dist <= 1.0).any()) and bool((dist > 1.0).any())  # both cases occur
    assert float((pre_g - pre_p)[dist <= 1.0].abs().max()) < 1e-4
    # the mode ending farthest from the lanes loses probability against the one ending nearest
    far, near = hinge.argmax(-1, keepdim=True), hinge.argmin(-1, keepdim=True)
    rows = (hinge.gather(1, far) > hinge.gather(1, near) + 0.1)[:, 0]
    assert bool(rows.any())
    ratio = lambda o: (o.prob[am].gather(1, far) / o.prob[am].gather(1, near))[rows]  # noqa: E731
    assert bool((ratio(g) < ratio(p)).all())


def test_the_term_ranks_modes_without_moving_them():
    """Gradients of the confidence reach the lane weights, never the trajectory MLP through the distance."""
    batch = _batch()
    _, grown = _pair()
    grown.train()
    with torch.no_grad():
        grown.head.lane_weight.fill_(0.1)
    out = grown(batch)
    out.pred_error[batch.agent_mask].sum().backward()
    assert grown.head.lane_weight.grad is not None and bool((grown.head.lane_weight.grad.abs() > 0).any())
    laplace = [p.grad for p in grown.head.laplace.parameters()]
    assert all(gr is None or float(gr.abs().max()) == 0.0 for gr in laplace)


def test_scenes_without_lanes_leave_the_confidence_alone():
    batch = _batch()
    batch = dataclasses.replace(batch, lane_mask=torch.zeros_like(batch.lane_mask))
    plain, grown = _pair()
    with torch.no_grad():
        grown.head.lane_weight.fill_(1.0)
        torch.testing.assert_close(grown(batch).pred_error, plain(batch).pred_error, rtol=0, atol=0)


def test_dense_centerline_distance_equals_the_candidate_search():
    g = torch.Generator().manual_seed(3)
    b, p, lanes = 3, 50, 40
    start = torch.rand(b, lanes, 2, generator=g) * 100
    end = start + torch.randn(b, lanes, 2, generator=g) * 5
    mask = torch.rand(b, lanes, generator=g) > 0.3
    mask[2] = False  # a scene without lanes
    pts = torch.rand(b, p, 2, generator=g) * 100
    dense = dense_centerline_distance(pts, start, end, mask)
    listed = centerline_distance(pts.reshape(-1, 2), torch.arange(b).repeat_interleave(p), start, end, mask).reshape(b, p)
    torch.testing.assert_close(dense[:2], listed[:2], rtol=1e-5, atol=1e-4)
    assert bool(torch.isinf(dense[2]).all()) and bool(torch.isinf(listed[2]).all())
    assert dense_centerline_distance(pts, start[:, :0], end[:, :0], mask[:, :0]).isinf().all()
