"""The map prior (``apply_map_prior``, ``Predictor(map_prior=...)``, ``--map-prior``): it re-ranks modes by
whether they end on the map and leaves the trajectories alone."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from fimp.data.features import collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.metrics import distance_to_segments
from fimp.model import FIMPOutput
from fimp.predict import Predictor, apply_map_prior


def _batch():
    scenes = [make_synthetic_scene(num_agents=4, num_lanes=20, seed=s) for s in range(2)]
    return collate([scene_to_features(s) for s in scenes])


def _scene_to_agent(batch, pts):
    """Agent-frame points [B, N, M, T, 2] that land on the scene-frame ``pts``."""
    h = batch.heading.double()[:, :, None, None]
    c, s = torch.cos(h), torch.sin(h)
    q = pts.double() - batch.pos.double()[:, :, None, None]
    return torch.stack([c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1]], -1).float()


def _one_lane_case():
    """Both scenes' only lane is the scene-frame x axis; three modes per agent ending 4 m (off), 1 m (on)
    and 10 m (off) beside it with probabilities 0.6 / 0.3 / 0.1; agent 1 of scene 0 has every mode off."""
    batch = _batch()
    b, n, t = batch.fut.shape[:3]
    batch = dataclasses.replace(
        batch, lane_start=torch.tensor([[-500.0, 0.0]]).expand(b, 1, 2).clone(),
        lane_end=torch.tensor([[500.0, 0.0]]).expand(b, 1, 2).clone(),
        lane_mask=torch.ones(b, 1, dtype=torch.bool), lane_attr=torch.zeros(b, 1, 4, dtype=torch.long))
    pts = torch.zeros(b, n, 3, t, 2, dtype=torch.float64)
    pts[..., 0] = torch.linspace(0, 30, t, dtype=torch.float64)
    pts[:, :, 0, :, 1], pts[:, :, 1, :, 1], pts[:, :, 2, :, 1] = 4.0, 1.0, 10.0
    pts[0, 1, 1, :, 1] = 7.0
    loc = _scene_to_agent(batch, pts)
    prob = torch.tensor([0.6, 0.3, 0.1]).expand(b, n, 3).clone()
    out = FIMPOutput(loc=loc, scale=torch.ones_like(loc), pred_error=torch.zeros(b, n, 3), prob=prob)
    return batch, out


def test_map_prior_by_hand():
    batch, out = _one_lane_case()
    hard = apply_map_prior(batch, out, weight=0.0)
    assert hard.loc is out.loc and hard.scale is out.scale  # trajectories untouched
    expect = torch.tensor([0.0, 1.0, 0.0]).expand_as(out.prob).clone()
    expect[0, 1] = torch.tensor([0.6, 0.3, 0.1])  # no mode on the map: the model's ranking stays
    torch.testing.assert_close(hard.prob, expect)
    soft = apply_map_prior(batch, out, weight=0.5)
    torch.testing.assert_close(soft.prob[1, 0], torch.tensor([0.3, 0.3, 0.05]) / 0.65)
    torch.testing.assert_close(soft.prob.sum(-1), torch.ones(out.prob.shape[:2]))
    assert apply_map_prior(batch, out, weight=1.0) is out
    # a wider radius puts the 4 m mode on the map: it keeps its lead
    wide = apply_map_prior(batch, out, weight=0.0, radius=5.0)
    torch.testing.assert_close(wide.prob[1, 0], torch.tensor([2 / 3, 1 / 3, 0.0]))
    # the input is not modified
    torch.testing.assert_close(out.prob[1, 0], torch.tensor([0.6, 0.3, 0.1]))


def test_map_prior_leaves_scenes_without_lanes_and_refuses_bad_values():
    batch, out = _one_lane_case()
    no_lanes = dataclasses.replace(batch, lane_mask=torch.zeros_like(batch.lane_mask))
    torch.testing.assert_close(apply_map_prior(no_lanes, out, 0.0).prob, out.prob)
    for w in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="map prior weight"):
            apply_map_prior(batch, out, w)
    for r in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="map prior radius"):
            apply_map_prior(batch, out, 0.0, radius=r)


def test_predictor_with_map_prior_ranks_on_map_modes_first():
    scenes = [make_synthetic_scene(num_agents=12, num_lanes=60, seed=s) for s in range(3)]
    batch = collate([scene_to_features(s) for s in scenes])
    plain = Predictor.from_pretrained("sim-av1")
    ranked = Predictor.from_pretrained("sim-av1", map_prior=0.0)
    out0, preds0 = plain.predict_batch(batch)
    out1, preds1 = ranked.predict_batch(batch)
    torch.testing.assert_close(out1.loc, out0.loc)
    b, n, m, t, _ = out0.loc.shape
    end = batch.agent_to_scene(out0.loc[:, :, :, -1]).reshape(b, n * m, 2)
    off = distance_to_segments(end, batch.lane_start, batch.lane_end, batch.lane_mask).reshape(b, n, m) > 2.5
    valid = batch.agent_mask.numpy()
    top0, top1 = out0.prob.argmax(-1).numpy(), out1.prob.argmax(-1).numpy()
    any_on = (~off).any(-1)
    took = np.take_along_axis(off, top1[..., None], -1)[..., 0]
    assert not took[valid & any_on].any()  # wherever a mode ends on the map, the top mode does
    changed = valid & (top0 != top1)
    assert changed.any()  # the synthetic lanes leave some top modes off the map: the prior must act
    # the world-frame predictions agree with the raw output's probabilities
    np.testing.assert_allclose(preds1[0].probabilities, out1.prob[0, : len(preds1[0].track_id)].numpy(), rtol=1e-6)
    with pytest.raises(ValueError, match="map prior weight"):
        Predictor.from_pretrained("sim-av1", map_prior=2.0)


def test_cli_map_prior_option_is_checked():
    r = subprocess.run([sys.executable, "-m", "fimp", "eval", "--ckpt", "sim-av1", "--data", "nowhere",
                        "--map-prior", "1.5"], capture_output=True, text=True)
    assert r.returncode == 2 and "--map-prior" in r.stderr and "[0, 1]" in r.stderr
