"""The shipped checkpoints load strictly and predict what they predicted when they were shipped.

The stored outputs (tests/fixtures/pretrained_outputs.pt, written by
tests/fixtures/make_pretrained_outputs.py) guard every rewrite of the model code: parameter
names and shapes must stay, and the computed function must stay within 1e-4 m.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from fimp.predict import Predictor, load_checkpoint

FIXTURES = Path(__file__).resolve().parent / "fixtures"
_spec = importlib.util.spec_from_file_location("make_pretrained_outputs", FIXTURES / "make_pretrained_outputs.py")
maker = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(maker)
STORED = torch.load(FIXTURES / "pretrained_outputs.pt", weights_only=True)


@pytest.mark.parametrize("name", sorted(maker.CASES))
def test_shipped_weights_load_strictly(name):
    model = Predictor.from_pretrained(name).model
    state = {k[len("model."):]: v for k, v in load_checkpoint(name)["state_dict"].items() if k.startswith("model.")}
    model.load_state_dict(state, strict=True)  # raises on any renamed, missing or reshaped parameter
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == {k: tuple(v.shape) for k, v in state.items()}


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("name", sorted(maker.CASES))
def test_shipped_models_predict_the_stored_outputs(name, fast):
    model = Predictor.from_pretrained(name).model.eval().set_fast_path(fast)
    with torch.no_grad():
        for batch, want in zip(maker.batches(name), STORED[name], strict=True):
            out = model(batch)
            # the same partners except where two affinities tie to float precision (a few ulp: the
            # fast path sums in another order); a flipped partner changes that scene's mode (its
            # groups pass messages among themselves) and, through the confidences, the scene's probs
            same = out.topk_index.to(torch.int8) == want["topk_index"]  # [B, M, Z, N, k]
            assert float(same.float().mean()) >= 0.99, name
            kept = same.flatten(2).all(-1)  # [B, M]: no partner of the mode's groups changed
            assert bool(kept.any()), name
            loc_diff = (out.loc - want["loc"]).abs().amax(dim=(1, 3, 4))  # [B, M]
            assert float(loc_diff[kept].max()) <= 1e-4, name  # metres
            scenes = kept.all(1)
            if scenes.any():
                assert float((out.prob - want["prob"]).abs()[scenes].max()) <= 1e-4, name
