"""Submission files are read back: layout, shapes, ids, sorted probabilities that sum to 1."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from test_train import make_cache

from fimp.submit import SubmitError, av1_sequence_id, submit, write_av1_h5


def test_av1_h5_layout():
    rng = np.random.default_rng(0)
    forecasts = {17: rng.normal(size=(6, 30, 2)) * 10 + 4000, 3: rng.normal(size=(6, 30, 2))}
    probs = {17: np.array([0.1, 0.3, 0.05, 0.25, 0.2, 0.1]), 3: np.array([1, 2, 3, 4, 5, 6], float)}
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        path = write_av1_h5(forecasts, probs, Path(d) / "sub.h5")
        with h5py.File(path) as f:
            assert list(f.keys()) == ["argoverse_forecasting"]
            ds = f["argoverse_forecasting"]
            assert ds.compression == "gzip" and ds.compression_opts == 9 and ds.dtype == np.float64
            rows = ds[()]
    assert rows.shape == (2 * 6 * 30, 4)
    for s, seq in enumerate((17, 3)):  # sequences in dict order
        block = rows[s * 180 : (s + 1) * 180]
        assert np.all(block[:, 0] == seq)
        p = block[::30, 3]
        assert np.all(np.diff(p) <= 0) and p.sum() == pytest.approx(1.0)  # sorted, normalised
        for k in range(6):  # the probability is repeated on all 30 rows of its forecast
            assert np.all(block[k * 30 : (k + 1) * 30, 3] == p[k])
        order = np.argsort(-probs[seq], kind="stable")
        np.testing.assert_allclose(block[:30, 1:3], forecasts[seq][order[0]].astype(np.float32))
        np.testing.assert_allclose(block[150:180, 1:3], forecasts[seq][order[5]].astype(np.float32))


def test_av1_bad_inputs():
    with pytest.raises(SubmitError, match="30, 2"):
        write_av1_h5({1: np.zeros((6, 20, 2))}, {1: np.ones(6)}, "/tmp/never.h5")
    with pytest.raises(SubmitError, match="invalid probabilities"):
        write_av1_h5({1: np.zeros((6, 30, 2))}, {1: np.full(6, np.nan)}, "/tmp/never.h5")
    assert av1_sequence_id("2645") == 2645 and av1_sequence_id("av1-12") == 12
    with pytest.raises(SubmitError, match="not an Argoverse 1 scene id"):
        av1_sequence_id("abc")


def _predictor(tmp_path, num_history, num_future):
    from fimp.model import FIMPConfig
    from fimp.predict import Predictor
    from fimp.train.module import FimpLightningModule

    cfg = FIMPConfig.preset("small", hidden=16, heads=2, encoder_layers=1, history_agent_layers=1, future_agent_layers=1,
                            temporal_layers=1, top_k=3, num_history=num_history, num_future=num_future).to_dict()
    torch.manual_seed(0)
    module = FimpLightningModule(cfg)
    path = tmp_path / f"m{num_future}.ckpt"
    torch.save({"fimp": module.checkpoint_meta(), "state_dict": module.state_dict()}, path)
    return Predictor.from_checkpoint(path)


def test_av1_submit_end_to_end(tmp_path):
    cache = make_cache(tmp_path / "c", shards=2, per_shard=2, base_seed=40, numeric_ids=True)
    predictor = _predictor(tmp_path, 20, 30)
    summary = submit(predictor, cache, "av1-h5", tmp_path / "s.h5", batch_size=3, progress=False)
    assert summary["num_scenes"] == 4
    with h5py.File(tmp_path / "s.h5") as f:
        rows = f["argoverse_forecasting"][()]
    assert rows.shape == (4 * 180, 4)
    assert list(dict.fromkeys(rows[:, 0].astype(int))) == [1040, 1041, 1042, 1043]
    from fimp.data.cache import SceneCache

    scene = SceneCache(cache)[0]
    pred = predictor.predict(scene)
    best = int(np.argmax(pred.focal_probabilities))
    np.testing.assert_allclose(rows[:30, 1:3], pred.focal_trajectories[best], atol=1e-2)  # city frame


def test_av2_submit_reads_back_through_av2(tmp_path):
    pytest.importorskip("av2")
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    cache = make_cache(tmp_path / "c", shards=1, per_shard=3, num_history=50, num_future=60)
    predictor = _predictor(tmp_path, 50, 60)
    for tracks in ("focal", "scored"):
        out = tmp_path / f"{tracks}.parquet"
        submit(predictor, cache, "av2-parquet", out, tracks=tracks, progress=False)
        back = ChallengeSubmission.from_parquet(out).predictions
        assert set(back) == {"s-0-0", "s-0-1", "s-0-2"}
        for prob, trajs in back.values():
            assert prob.shape == (6,) and prob.sum() == pytest.approx(1.0)
            assert all(t.shape == (6, 60, 2) for t in trajs.values())
            if tracks == "focal":
                assert list(trajs) == ["0"]  # the synthetic focal agent's track id
            else:
                assert "0" in trajs and len(trajs) >= 1
    with pytest.raises(SubmitError, match="needs 30-step"):
        submit(predictor, cache, "av1-h5", tmp_path / "x.h5", progress=False)
