"""Constant-velocity baseline, the evaluation loop and its JSON / markdown, the Predictor API."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_train import make_cache

from fimp.baselines import constant_velocity
from fimp.data.features import collate, scene_to_features
from fimp.data.scene import AgentTracks, LaneSegments, Scene


def _straight_scene(speed=(1.5, 0.0), gap: bool = False, sid: str = "cv") -> Scene:
    """Two agents driving straight at constant speed (agent 1 diagonally), world frame far from 0."""
    th, tf = 20, 30
    t = np.arange(th + tf)
    pos = np.zeros((2, th + tf, 2))
    pos[0] = np.stack([1000 + speed[0] * 0.1 * t * 10, 2000 + speed[1] * t], -1)
    pos[1] = np.stack([990 + 0.7 * t, 2010 + 0.7 * t], -1)
    valid = np.ones((2, th + tf), bool)
    if gap:
        valid[1, th - 4 : th - 1] = False  # missing steps just before the current one
        pos[1, th - 4 : th - 1] = 0.0
    agents = AgentTracks(
        track_id=np.array(["a", "b"]), object_type=np.zeros(2, np.int8), is_focal=np.array([True, False]),
        is_scored=np.array([True, True]), is_av=np.array([False, True]), position=pos,
        heading=np.zeros((2, th + tf), np.float32), heading_valid=np.zeros((2, th + tf), bool), valid=valid,
    )
    return Scene(sid, "test", "none", 0.1, th, tf, agents, LaneSegments.empty()).validate()


def test_constant_velocity_is_exact_on_straight_motion():
    scene = _straight_scene(gap=True)
    batch = collate([scene_to_features(scene)])
    pred, prob = constant_velocity(batch)
    assert pred.shape == (1, 2, 1, 30, 2) and torch.all(prob == 1)
    world = batch.agent_to_world(pred)[0, :, 0]  # [2, 30, 2]
    np.testing.assert_allclose(world.numpy(), scene.agents.position[:, 20:], atol=1e-4)
    # agent frame: the focal drives along +x at 1.5 m per step
    np.testing.assert_allclose(pred[0, 0, 0, :, 0].numpy(), 1.5 * np.arange(1, 31), atol=1e-4)


def test_constant_velocity_stands_still_without_motion():
    scene = _straight_scene(speed=(0.0, 0.0))
    batch = collate([scene_to_features(scene)])
    batch.hist_mask[0, 0] = False  # no valid displacement at all
    pred, _ = constant_velocity(batch)
    assert torch.all(pred[0, 0] == 0)


@pytest.fixture(scope="module")
def predictor_and_cache(tmp_path_factory):
    from fimp.model import FIMPConfig
    from fimp.predict import Predictor
    from fimp.train.module import FimpLightningModule

    root = tmp_path_factory.mktemp("ev")
    cache = make_cache(root / "c", shards=2, per_shard=3)
    cfg = FIMPConfig.preset("small", hidden=16, heads=2, encoder_layers=1, history_agent_layers=1,
                            future_agent_layers=1, temporal_layers=1, top_k=3).to_dict()
    torch.manual_seed(0)
    module = FimpLightningModule(cfg)
    path = root / "m.ckpt"
    torch.save({"fimp": module.checkpoint_meta(), "state_dict": module.state_dict()}, path)
    return Predictor.from_checkpoint(path), cache, path, module


def test_evaluate_matches_a_direct_metric_computation(predictor_and_cache, tmp_path):
    from fimp.data.cache import SceneCache
    from fimp.evaluate import evaluate, markdown_table, write_results
    from fimp.metrics import MetricAccumulator

    predictor, cache, _, module = predictor_and_cache
    result = evaluate(predictor, cache, batch_size=4, progress=False)
    assert result["num_scenes"] == 6 and set(result["models"]) == {"fimp", "constant_velocity"}
    # the same numbers by hand, one scene at a time
    acc_f, acc_c = MetricAccumulator(), MetricAccumulator()
    module.eval()
    for scene in SceneCache(cache):
        b = collate([scene_to_features(scene)])
        with torch.no_grad():
            out = module.model(b)
        acc_f.update_batch(b, out.loc, out.prob)
        cv, p = constant_velocity(b)
        acc_c.update_batch(b, cv, p)
    for name, acc in (("fimp", acc_f), ("constant_velocity", acc_c)):
        ref = acc.compute()
        for key in ("minADE_6", "minFDE_6", "MR_6", "brierFDE_6", "minFDE_1", "all_minFDE_6", "world_minFDE_6", "overlap_rate"):
            assert result["models"][name][key] == pytest.approx(ref[key], rel=1e-5, abs=1e-6), (name, key)
    write_results(result, tmp_path / "m.json", tmp_path / "m.md")
    back = json.loads((tmp_path / "m.json").read_text())
    assert back["models"]["fimp"]["minFDE_6"] == pytest.approx(result["models"]["fimp"]["minFDE_6"])
    table = markdown_table(result)
    assert table.count("\n|") >= 12 and "FIMP vs CV" in table


def test_predictor_scene_and_batch_paths_agree(predictor_and_cache):
    from fimp.data.cache import SceneCache

    predictor, cache, _, _ = predictor_and_cache
    scenes = list(SceneCache(cache))
    single = predictor.predict(scenes[1])
    _, batched = predictor.predict_batch(collate([scene_to_features(s) for s in scenes[:3]]))
    np.testing.assert_allclose(single.trajectories, batched[1].trajectories, atol=1e-3)
    assert single.trajectories.shape == (6, 6, 30, 2) and single.scene_id == scenes[1].scene_id
    np.testing.assert_allclose(single.probabilities.sum(-1), 1.0, atol=1e-5)
    assert list(single.track_id) == list(scenes[1].agents.track_id)
    # world frame: predictions start near the agents' current world positions
    cur = scenes[1].agents.position[:, 19]
    first = single.trajectories[:, :, 0]
    assert np.all(np.linalg.norm(first - cur[:, None], axis=-1)[single.predicted] < 20)


def test_checkpoint_mismatches_fail_clearly(predictor_and_cache, tmp_path):
    from fimp.predict import CheckpointError, Predictor

    _, _, path, module = predictor_and_cache
    ck = torch.load(path, weights_only=True)
    old = dict(ck, fimp=dict(ck["fimp"], format_version=99, fimp_version="9.9"))
    torch.save(old, tmp_path / "old.ckpt")
    with pytest.raises(CheckpointError, match="format 99"):
        Predictor.from_checkpoint(tmp_path / "old.ckpt")
    other = dict(ck, fimp=dict(ck["fimp"], model_config=dict(ck["fimp"]["model_config"], hidden=32, heads=2)))
    torch.save(other, tmp_path / "other.ckpt")
    with pytest.raises(CheckpointError, match="do not match the model config"):
        Predictor.from_checkpoint(tmp_path / "other.ckpt")
    unknown = dict(ck, fimp=dict(ck["fimp"], model_config=dict(ck["fimp"]["model_config"], warp_drive=True)))
    torch.save(unknown, tmp_path / "unknown.ckpt")
    with pytest.raises(CheckpointError, match="warp_drive"):
        Predictor.from_checkpoint(tmp_path / "unknown.ckpt")

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save({"fimp": ck["fimp"], "state_dict": ck["state_dict"], "x": Evil()}, tmp_path / "evil.ckpt")
    with pytest.raises(CheckpointError, match="weights_only"):
        Predictor.from_checkpoint(tmp_path / "evil.ckpt")
    # a scene with other horizons is refused by name
    from fimp.data.synthetic import make_synthetic_scene

    pred = Predictor.from_checkpoint(path)
    with pytest.raises(ValueError, match="trained for 20 / 30"):
        pred.predict(make_synthetic_scene(num_agents=3, num_lanes=10, num_history=50, num_future=60, scene_id="x"))
