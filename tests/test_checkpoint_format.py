"""Checkpoints of format 1 (the flat module layout of fimp <= 75cbeaf) still load, with the same
predictions; a state dict that cannot be mapped is refused with a message naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fimp.data.features import collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.model import FIMP, FIMPConfig, upgrade_state_dict
from fimp.predict import CheckpointError, Predictor, load_checkpoint
from fimp.train.module import CHECKPOINT_FORMAT_VERSION

FIXTURE = Path(__file__).parent / "fixtures" / "fimp_v1_tiny.ckpt"


def _scenes():
    # the scenes of tests/fixtures/make_v1_checkpoint.py
    return collate([scene_to_features(make_synthetic_scene(num_agents=n, num_lanes=30, seed=s)) for s, n in ((0, 6), (1, 4))])


def test_format_version_is_2_and_v1_keys_differ():
    assert CHECKPOINT_FORMAT_VERSION == 2
    ckpt = torch.load(FIXTURE, weights_only=True)
    model = FIMP(FIMPConfig.from_dict(ckpt["fimp"]["model_config"]))
    old = {k[len("model."):] for k in ckpt["state_dict"]}
    assert old.isdisjoint(model.state_dict())  # every key moved
    assert set(upgrade_state_dict({k: 0 for k in old}, 1)) == set(model.state_dict())


@pytest.mark.parametrize("fast", [False, True])
def test_v1_checkpoint_loads_with_the_same_predictions(fast):
    pred = Predictor.from_checkpoint(FIXTURE)
    assert pred.meta["format_version"] == CHECKPOINT_FORMAT_VERSION
    pred.model.set_fast_path(fast)
    expected = torch.load(FIXTURE, weights_only=True)["expected"]
    batch = _scenes()
    out = pred.run(batch)
    am = batch.agent_mask
    assert torch.allclose(out.loc[am], expected["loc"][am], atol=1e-5)
    assert torch.allclose(out.pred_error[am], expected["pred_error"][am], atol=1e-5)
    assert torch.equal(out.topk_index, expected["topk_index"])


def test_unmappable_v1_checkpoint_is_refused(tmp_path):
    ckpt = torch.load(FIXTURE, weights_only=True)
    ckpt["state_dict"]["model.mystery.weight"] = torch.zeros(2)
    bad = tmp_path / "bad.ckpt"
    torch.save(ckpt, bad)
    with pytest.raises(CheckpointError, match=r"bad.ckpt: checkpoint format 1 has no parameter 'model.mystery.weight'"):
        load_checkpoint(bad)
    ckpt["fimp"]["format_version"] = 7
    torch.save(ckpt, bad)
    with pytest.raises(CheckpointError, match="checkpoint format 7"):
        load_checkpoint(bad)


def test_upgrade_refuses_unknown_version():
    with pytest.raises(ValueError, match="format 3 is unknown"):
        upgrade_state_dict({}, 3)
