"""ONNX / TorchScript export: round trips at edge sizes, parity on real scenes, backends, errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_checkpoint import write_checkpoint

from fimp.cli import main
from fimp.data.features import collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.export import (
    ExportError,
    OnnxRuntimeModel,
    TorchScriptModel,
    check_export,
    export_model,
    load_check_scenes,
    load_exported,
)
from fimp.model import FIMP, FIMPConfig
from fimp.predict import Predictor

pytest.importorskip("onnxruntime", reason="the export tests need the optional extra: pip install 'fimp[export]'")

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
AV2_SAMPLE = SHARED / "argoverse2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"

TINY = dict(hidden=16, heads=2, encoder_layers=1, history_agent_layers=1, future_agent_layers=1, temporal_layers=1, top_k=3)


def tiny_model(seed: int = 0, fast_path: bool = True, **over) -> FIMP:
    """A tiny FIMP whose head is scaled up, so predicted positions are tens of metres (an untrained
    head predicts centimetres, which would make a metre tolerance meaningless). ``fast_path`` as
    checkpoints load (``build_model``)."""
    torch.manual_seed(seed)
    model = FIMP(FIMPConfig.from_dict({**FIMPConfig().to_dict(), **TINY, **over}), fast_path=fast_path).eval()
    with torch.no_grad():
        model.head.laplace.net[-1].weight.mul_(40.0)
    return model


SIZES = [(1, 0), (1, 25), (2, 0), (4, 60), (17, 150)]


LANE_OPTIONS = {"lane_features": "scaled", "lane_distance_bias": True, "lane_context": True,
                "lane_radius": 20.0, "future_lane_radius": 30.0, "future_lane_shift": 20.0}


@pytest.mark.parametrize("fmt,fast_path,over", [("onnx", True, {}), ("torchscript", True, {}), ("onnx", False, {}),
                                                ("onnx", True, LANE_OPTIONS), ("torchscript", True, LANE_OPTIONS)])
def test_round_trip_at_edge_sizes(fmt, fast_path, over, tmp_path):
    # seed 2 for the lane options: with seeds 0 and 1 one of the 900 top-k choices of the 30-agent
    # check scene is a near-tie of the random affinities that float rounding flips (0.7-1.7 m apart,
    # between the eager training and inference paths too), which says nothing about the export
    model = tiny_model(seed=2 if over else 0, fast_path=fast_path, **over)
    out = tmp_path / f"m.{fmt}"
    scenes = [make_synthetic_scene(na, nl, seed=10 + k, scene_id=f"s{k}") for k, (na, nl) in enumerate(SIZES)]
    report = export_model(model, fmt, out, scenes)
    assert out.is_file() and report["max_abs_diff_m"] <= 1e-4
    assert report["topk_mismatch_fraction"] == 0.0
    # the check itself covered 1 agent and 0 lanes
    assert [1, 0] in report["sizes"] and [17, 150] in report["sizes"]
    # reopen the written file and compare it here, scene by scene, against PyTorch
    exported = load_exported(out, model.cfg, threads=1)
    for scene in scenes:
        batch = collate([scene_to_features(scene)])
        with torch.no_grad():
            ref = model(batch)
        got = exported(batch)
        n = int(batch.agent_mask.sum())
        assert got.loc.shape == ref.loc.shape == (1, n, 6, 30, 2)
        assert float(ref.loc.abs().max()) > 1.0  # real-sized outputs, not centimetres
        np.testing.assert_allclose(got.loc.numpy(), ref.loc.numpy(), atol=1e-4)
        np.testing.assert_allclose(got.scale.numpy(), ref.scale.numpy(), atol=1e-4)
        np.testing.assert_allclose(got.prob.numpy(), ref.prob.numpy(), atol=1e-5)
        # k = min(top_k, N - 1) follows the scene in the graph too (1 for a single agent: -1 = none)
        assert got.topk_index.shape == ref.topk_index.shape
        assert ref.topk_index.shape[-1] == max(1, min(model.cfg.top_k, n - 1))
        np.testing.assert_array_equal(got.topk_index.sort(-1).values, ref.topk_index.sort(-1).values)


@pytest.mark.parametrize("over", [{}, LANE_OPTIONS])
def test_onnx_dynamic_batch_of_scenes_of_different_sizes(over, tmp_path):
    # with lane_context, chains must not run across the padding between scenes in the graph either
    model = tiny_model(seed=2 if over else 1, **over)  # seed: see test_round_trip_at_edge_sizes
    export_model(model, "onnx", tmp_path / "m.onnx")
    ort_model = OnnxRuntimeModel(tmp_path / "m.onnx", model.cfg, threads=1)
    batch = collate([scene_to_features(make_synthetic_scene(na, nl, seed=k)) for k, (na, nl) in enumerate([(3, 0), (9, 80), (1, 10)])])
    with torch.no_grad():
        ref = model(batch)
    got = ort_model(batch)
    am = batch.agent_mask
    assert got.loc.shape == ref.loc.shape
    np.testing.assert_allclose(got.loc[am].numpy(), ref.loc[am].numpy(), atol=1e-4)
    np.testing.assert_allclose(got.prob[am].numpy(), ref.prob[am].numpy(), atol=1e-5)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_confidence_lane_distance_exports(fmt, tmp_path):
    """The confidence's lane-distance term traces over every segment at once (no data-dependent loop)
    and gives the eager candidate search's probabilities, scenes with and without lanes in one batch."""
    model = tiny_model(seed=1, confidence_lane_distance=True)
    with torch.no_grad():
        model.head.lane_weight.copy_(torch.tensor([0.2, 0.1, 0.0, 0.3, 0.1]))
    export_model(model, fmt, tmp_path / f"m.{fmt}")
    exported = load_exported(tmp_path / f"m.{fmt}", model.cfg, threads=1)
    batch = collate([scene_to_features(make_synthetic_scene(na, nl, seed=k)) for k, (na, nl) in enumerate([(3, 0), (9, 80), (5, 40)])])
    with torch.no_grad():
        ref = model(batch)
        plain = dataclasses.replace(model.cfg, confidence_lane_distance=False)
        without = FIMP(plain, fast_path=True).eval()
        without.load_state_dict(model.state_dict(), strict=False)
        base = without(batch)
    got = exported(batch)
    am = batch.agent_mask
    assert float((ref.prob[am] - base.prob[am]).abs().max()) > 1e-3  # the term is active here
    np.testing.assert_allclose(got.prob[am].numpy(), ref.prob[am].numpy(), atol=1e-5)


@pytest.mark.parametrize("over", [{"matching": "radius"}, {"matching": "none"}, {"matching": "nearest", "agent_type_embedding": True},
                                  {"history_agent_lane": False, "future_agent_lane": False},
                                  {"lane_features": "scaled", "lane_distance_bias": True, "future_lane_shift": 20.0}])
def test_ablation_variants_export(over, tmp_path):
    model = tiny_model(**over)
    report = export_model(model, "onnx", tmp_path / "m.onnx")
    assert report["max_abs_diff_m"] <= 1e-4
    names = [o["name"] for o in report["outputs"]]
    assert ("topk_index" in names) == (over.get("matching", "affinity") in ("affinity", "nearest"))
    assert ("agent_type" in [i["name"] for i in report["inputs"]]) == bool(over.get("agent_type_embedding"))


def test_parity_on_the_real_av2_scene(tmp_path):
    if not AV2_SAMPLE.is_dir():
        pytest.skip(f"real AV2 sample scenario not found at {AV2_SAMPLE}")
    model = tiny_model(num_history=50, num_future=60)
    scenes = load_check_scenes([AV2_SAMPLE], 50, 60)
    assert len(scenes) == 1 and scenes[0].source == "av2"
    report = export_model(model, "onnx", tmp_path / "av2.onnx", scenes)
    assert "av2" in report["sources"] and report["max_abs_diff_m"] <= 1e-3
    # the AV2 scene's size is among the checked ones
    n = len(scene_to_features(scenes[0]).track_id)
    assert report["sizes"][0][0] == n and report["sizes"][0][1] > 100


def test_check_detects_a_model_that_differs(tmp_path):
    model = tiny_model()
    export_model(model, "torchscript", tmp_path / "m.pt")
    exported = TorchScriptModel(tmp_path / "m.pt", model.cfg)
    other = tiny_model()
    with torch.no_grad():
        other.head.laplace.net[-1].bias[:2].add_(0.5)  # half a metre off everywhere
    res = check_export(exported, other, [make_synthetic_scene(5, 40, seed=3)])
    assert 0.4 < res.max_abs_diff_m < 0.6


def test_export_fails_with_the_reason_when_parity_fails(tmp_path, monkeypatch):
    import fimp.export as ex

    real = ex.check_export

    def off_by_a_metre(*a, **k):
        res = real(*a, **k)
        res.max_abs_diff_m = 1.0
        return res

    monkeypatch.setattr(ex, "check_export", off_by_a_metre)
    with pytest.raises(ExportError, match=r"differs from PyTorch by 1 m .*tolerance 0.001 m.*not written"):
        export_model(tiny_model(), "onnx", tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()


def test_clear_errors_for_unsupported_requests(tmp_path):
    model = tiny_model()
    with pytest.raises(ExportError, match="unknown export format 'tflite'"):
        export_model(model, "tflite", tmp_path / "m")
    with pytest.raises(ExportError, match="opset 13 is too old"):
        export_model(model, "onnx", tmp_path / "m.onnx", opset=13)
    with pytest.raises(ExportError, match="training mode"):
        from fimp.export import _trace

        _trace(model.train(), "onnx", 17)
    with pytest.raises(ExportError, match="only FIMP models"):
        export_model(torch.nn.Linear(2, 2), "onnx", tmp_path / "m.onnx")
    with pytest.raises(ExportError, match="neither a prepared fimp cache"):
        load_check_scenes([tmp_path], 20, 30)
    with pytest.raises(ExportError, match="runs on the CPU only"):
        from fimp.export import compile_backend

        compile_backend(model.eval(), "onnxruntime", "cuda")


def test_export_cli_writes_the_report_and_refuses_bad_input(tmp_path, capsys):
    ckpt = write_checkpoint(tiny_model(), tmp_path / "m.ckpt")
    js = tmp_path / "export.json"
    assert main(["export", "--ckpt", str(ckpt), "--format", "onnx", "--out", str(tmp_path / "m.onnx"), "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    assert rep["max_abs_diff_m"] <= 1e-3 and rep["format"] == "onnx" and rep["num_scenes"] >= 5
    assert {i["name"] for i in rep["inputs"]} >= {"agent_mask", "hist_disp", "lane_start", "ref_index"}
    assert "max_abs_diff_m" in capsys.readouterr().out
    # an AV2-horizon check scene for a 20/30-step model is refused with both horizons named
    if AV2_SAMPLE.is_dir():
        rc = main(["export", "--ckpt", str(ckpt), "--format", "onnx", "--out", str(tmp_path / "x.onnx"), "--check-data", str(AV2_SAMPLE)])
        assert rc == 2 and "50 history / 60 future steps, the model 20 / 30" in capsys.readouterr().err
    assert main(["export", "--ckpt", str(tmp_path / "missing.ckpt"), "--format", "onnx", "--out", str(tmp_path / "y.onnx")]) == 2
    assert main(["export", "--ckpt", str(ckpt), "--format", "onnx", "--out", str(tmp_path / "y.onnx"), "--tolerance", "-1"]) == 2
    assert not (tmp_path / "y.onnx").exists()


@pytest.mark.parametrize("backend", ["onnxruntime", "torchscript"])
def test_predictor_backends_match_torch(backend, tmp_path):
    ckpt = write_checkpoint(tiny_model(seed=2), tmp_path / "m.ckpt")
    scene = make_synthetic_scene(7, 90, seed=5, origin=(4200.0, -1300.0))
    ref = Predictor.from_checkpoint(ckpt).predict(scene)
    got = Predictor.from_checkpoint(ckpt, backend=backend).predict(scene)
    assert got.trajectories.dtype == np.float64 and got.trajectories.shape == ref.trajectories.shape
    np.testing.assert_allclose(got.trajectories, ref.trajectories, atol=1e-3)
    np.testing.assert_allclose(got.probabilities, ref.probabilities, atol=1e-5)
    with pytest.raises(ValueError, match="unknown backend 'tvm'"):
        Predictor.from_checkpoint(ckpt, backend="tvm")


def test_predict_and_bench_cli_backend_switch(tmp_path):
    import pyarrow.parquet as pq
    from test_train import make_cache

    ckpt = write_checkpoint(tiny_model(seed=3), tmp_path / "m.ckpt")
    cache = make_cache(tmp_path / "cache", shards=1, per_shard=3)
    tables = {}
    for be in ("torch", "onnxruntime"):
        out = tmp_path / f"{be}.parquet"
        assert main(["predict", "--ckpt", str(ckpt), "--data", str(cache), "--out", str(out), "--backend", be]) == 0
        tables[be] = pq.read_table(out).to_pandas()
    a, b = tables["torch"], tables["onnxruntime"]
    assert len(a) == len(b) > 0 and (a["track_id"] == b["track_id"]).all()
    assert np.abs(a["x"] - b["x"]).max() < 1e-3 and np.abs(a["probability"] - b["probability"]).max() < 1e-5
    js = tmp_path / "bench.json"
    assert main(["bench", "--preset", "small", "--agents", "5", "--lanes", "30", "--runs", "1", "--warmup", "1",
                 "--backend", "onnxruntime", "--quiet", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["backend"] == "onnxruntime" and res["latency_ms"]["median"] > 0


def test_export_by_shipped_model_name(tmp_path, monkeypatch):
    from fimp import pretrained

    monkeypatch.setenv("FIMP_PRETRAINED_DIR", str(tmp_path / "zoo"))
    pretrained.register("sim-av1", write_checkpoint(tiny_model(seed=4), tmp_path / "m.ckpt"), {"data": "test"})
    js = tmp_path / "e.json"
    out = tmp_path / "sim-av1.pt"
    assert main(["export", "--ckpt", "sim-av1", "--format", "torchscript", "--out", str(out), "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    assert out.is_file() and rep["ckpt"] == "sim-av1" and rep["max_abs_diff_m"] <= 1e-3
    assert main(["export", "--ckpt", "sim-av2", "--format", "onnx", "--out", str(tmp_path / "x.onnx")]) == 2


def test_export_cli_checks_an_av2_model_on_the_av2_sample_by_default(tmp_path):
    if not AV2_SAMPLE.is_dir():
        pytest.skip(f"real AV2 sample scenario not found at {AV2_SAMPLE}")
    ckpt = write_checkpoint(tiny_model(num_history=50, num_future=60), tmp_path / "av2.ckpt")
    js = tmp_path / "e.json"
    assert main(["export", "--ckpt", str(ckpt), "--format", "onnx", "--out", str(tmp_path / "av2.onnx"), "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    assert rep["real_scenes"] == 1 and "av2" in rep["sources"] and rep["max_abs_diff_m"] <= 1e-3
