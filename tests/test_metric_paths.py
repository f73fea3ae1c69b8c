"""One path from model outputs to metrics, one renormalisation, and exact multi-process validation.

Protects issue 12 items 10-11 and issue 14 items 2-3 (metric parts): validation, ``fimp eval``
and the benchmarks feed metrics through ``MetricAccumulator.update_batch`` with one mask
definition; ranks reduce sums and counts (never per-rank means) and every scene counts once
despite the distributed sampler's padding; evaluation does not import Lightning.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train import make_cache

from fimp.data.features import collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene
from fimp.metrics import MetricAccumulator, renormalise

SRC = Path(__file__).resolve().parents[1] / "src"
TINY = dict(hidden=16, heads=2, encoder_layers=1, history_agent_layers=1, future_agent_layers=1, temporal_layers=1,
            top_k=3)


def _module(seed: int = 0):
    from fimp.model import FIMPConfig
    from fimp.train.module import FimpLightningModule

    torch.manual_seed(seed)
    return FimpLightningModule(FIMPConfig.preset("small", **TINY).to_dict()).eval()


def _batch(n: int = 3, seed: int = 0):
    return collate([scene_to_features(make_synthetic_scene(num_agents=5, num_lanes=20, seed=seed + s)) for s in range(n)])


def _logs(module) -> dict:
    logged: dict = {}
    module.log = lambda name, value, **kw: logged.__setitem__(name, float(value))  # no trainer needed
    return logged


def test_validation_and_evaluation_use_the_same_masks():
    """A scored agent that is not predicted is ignored by both paths (the old validation path counted it)."""
    module = _module()
    batch = _batch()
    sm = batch.scored_mask.clone()
    unpredicted = (~batch.predict_mask) & batch.agent_mask
    if not unpredicted.any():  # make one agent scored but not predictable
        pm = batch.predict_mask.clone()
        pm[0, 1] = False
        batch = dataclasses.replace(batch, predict_mask=pm)
        unpredicted = (~batch.predict_mask) & batch.agent_mask
    sm |= unpredicted
    fm = batch.fut_mask | unpredicted[..., None]  # with ground truth, so a path that ignores predict_mask scores it
    batch = dataclasses.replace(batch, scored_mask=sm, fut_mask=fm)
    logged = _logs(module)
    module.on_validation_epoch_start()
    with torch.no_grad():
        module.validation_step(batch, 0)
        out = module.model(batch)
    module.on_validation_epoch_end()
    ref = MetricAccumulator()
    ref.update_batch(batch, out.loc, out.prob)
    want = ref.compute()
    for key in ("all_minFDE_6", "all_MR_6", "world_minFDE_6", "minFDE_6", "overlap_rate_scored"):
        assert logged[f"val/{key}"] == pytest.approx(want[key], rel=1e-6, abs=1e-9), key


def test_update_batch_accepts_half_precision_outputs():
    module = _module()
    batch = _batch(2)
    with torch.no_grad():
        out = module.model(batch)
    full, half = MetricAccumulator(), MetricAccumulator()
    full.update_batch(batch, out.loc, out.prob)
    half.update_batch(batch, out.loc.bfloat16(), out.prob.bfloat16())  # bf16 autocast outputs
    assert half.compute()["minFDE_6"] == pytest.approx(full.compute()["minFDE_6"], rel=2e-2)


def test_renormalise_is_the_one_definition_for_modes_and_worlds():
    p = np.array([[0.5, 0.3, 0.0], [0.0, 0.0, 0.0], [-1.0, 1.0, 1.0]])
    np.testing.assert_allclose(renormalise(p), [[0.625, 0.375, 0.0], [1 / 3] * 3, [0.0, 0.5, 0.5]])
    from fimp.metrics import topk_by_probability, world_metrics

    pred = np.zeros((1, 2, 3, 4, 2))
    pred[0, :, 1] = 5.0  # mode 1 is far from the ground truth; modes 0 and 2 are exact
    prob = np.array([[[0.2, 0.5, 0.3], [0.2, 0.5, 0.3]]])
    _, pk, _ = topk_by_probability(pred, prob, 2)
    np.testing.assert_allclose(pk, [[[0.5 / 0.8, 0.3 / 0.8]] * 2])
    wm = world_metrics(pred, prob, np.zeros((1, 2, 4, 2)), None, np.ones((1, 2), bool), k=2)
    assert int(wm.best_world[0]) == 2 and wm.p_world[0] == pytest.approx(0.3 / 0.8)


def test_accumulator_states_of_disjoint_scenes_add_up():
    module = _module()
    b1, b2 = _batch(2, 0), _batch(3, 10)
    with torch.no_grad():
        o1, o2 = module.model(b1), module.model(b2)
    both, a, b = MetricAccumulator(), MetricAccumulator(), MetricAccumulator()
    for acc, bb, oo in ((both, b1, o1), (both, b2, o2), (a, b1, o1), (b, b2, o2)):
        acc.update_batch(bb, oo.loc, oo.prob)
    a.merge(b)
    got, want = a.compute(), both.compute()
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-12, nan_ok=True), k
    with pytest.raises(ValueError, match="metric state"):
        MetricAccumulator(ks=(1,)).load_state(a.state())


def test_zero_agent_loss_has_the_same_keys_as_the_normal_loss():
    from fimp.model import FIMPOutput
    from fimp.train.loss import fimp_loss

    batch = _batch(2)
    b, n, t = batch.fut.shape[:3]
    m, z = 3, 3
    out = FIMPOutput(loc=torch.zeros(b, n, m, t, 2, requires_grad=True), scale=torch.ones(b, n, m, t, 2),
                     pred_error=torch.zeros(b, n, m), prob=torch.full((b, n, m), 1 / m),
                     affinity=torch.zeros(b, m, z, n, n, requires_grad=True))
    normal = fimp_loss(out, batch, aux_weight=1.0)
    empty = dataclasses.replace(batch, fut_mask=torch.zeros_like(batch.fut_mask))
    zero = fimp_loss(out, empty, aux_weight=1.0)
    assert set(zero) == set(normal) == {"loss", "reg", "cls", "aff"}
    assert float(zero["loss"].detach()) == 0.0
    zero["loss"].backward()
    assert out.affinity.grad is not None and float(out.affinity.grad.abs().sum()) == 0.0


def test_evaluation_and_prediction_do_not_import_lightning(tmp_path):
    cache = make_cache(tmp_path / "c", shards=1, per_shard=2)
    code = f"""
import sys, torch
from fimp.checkpoint import build_model
from fimp.model import FIMPConfig
from fimp.predict import Predictor
from fimp.evaluate import evaluate
cfg = FIMPConfig.preset("small", **{TINY!r}).to_dict()
p = Predictor(build_model(cfg), {{"model_config": cfg}})
r = evaluate(p, {str(cache)!r}, batch_size=2, progress=False)
assert r["num_scenes"] == 2, r
bad = sorted(m for m in sys.modules if m == "lightning" or m.startswith(("lightning.", "pytorch_lightning")))
print("LOADED", bad)
"""
    env = {"PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "LOADED []" in res.stdout, res.stdout


# ----------------------------------------------------------------------------- two ranks
def _five_scene_reference(cache):
    """One process, every scene once; the two ranks' batches are [0, 2, 4] and [1, 3, (0 again)]."""
    from fimp.data.cache import SceneCache

    scenes = list(SceneCache(cache))
    return [collate([scene_to_features(scenes[i]) for i in idx]) for idx in ([0, 2, 4], [1, 3])]


def test_two_process_gloo_metrics_count_every_scene_once_and_reduce_sums(tmp_path):
    import socket

    import _ddp_metrics_worker
    import torch.multiprocessing as mp

    from fimp.baselines import constant_velocity

    cache = make_cache(tmp_path / "c", shards=1, per_shard=5)  # 5 scenes on 2 ranks: one is padding
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_metrics_worker.run, args=(2, str(cache), port, str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2))
    assert sorted(r0["seen"] + r1["seen"]) == [f"s-0-{i}" for i in range(5)]  # each scene once, padding dropped
    assert r0["metrics"] == r1["metrics"]
    acc = MetricAccumulator()
    for b in _five_scene_reference(cache):
        acc.update_batch(b, *constant_velocity(b))
    want = acc.compute()
    assert r0["metrics"]["num_scenes"] == want["num_scenes"] == 5
    for key, v in want.items():
        assert r0["metrics"][key] == pytest.approx(v, rel=1e-9, nan_ok=True), key


def test_lightning_module_validation_reduces_across_ranks_without_double_counting(tmp_path):
    """The module's own hooks with two ranks (threads standing in for processes, a summing reduce)."""
    import threading
    from types import SimpleNamespace

    from fimp.data.loader import SceneDataset, make_loader
    from fimp.train.loss import model_loss

    cache = make_cache(tmp_path / "c", shards=1, per_shard=5)
    barrier, slots, logs, errors = threading.Barrier(2), [None, None], [None, None], []
    modules = [_module(), _module()]  # built here: the seeding RNG is global, not per thread

    def rank_main(rank: int) -> None:
        try:
            module = modules[rank]
            loader = make_loader(SceneDataset(cache), 3, shuffle=False, num_replicas=2, rank=rank)

            def reduce(t, reduce_op="sum"):
                assert reduce_op == "sum"
                slots[rank] = t.clone()
                barrier.wait()
                total = slots[0] + slots[1]
                barrier.wait()
                return total

            module._trainer = SimpleNamespace(world_size=2, val_dataloaders=loader, strategy=SimpleNamespace(reduce=reduce))
            logs[rank] = _logs(module)
            module.on_validation_epoch_start()
            with torch.no_grad():
                for i, batch in enumerate(loader):
                    module.validation_step(batch, i)
            module.on_validation_epoch_end()
        except BaseException as e:  # noqa: BLE001 - re-raised in the test thread
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=rank_main, args=(r,)) for r in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    if errors:
        raise errors[0]
    assert logs[0] == logs[1]
    module = _module()
    acc, loss_sum = MetricAccumulator(), 0.0
    with torch.no_grad():
        for b in _five_scene_reference(cache):
            out = module.model(b)
            acc.update_batch(b, out.loc, out.prob)
            loss_sum += float(model_loss(out, b, module.model.cfg)["loss"]) * b.num_scenes
    want = acc.compute()
    for key in ("minADE_6", "minFDE_6", "MR_6", "brierFDE_1", "all_minFDE_6", "world_minFDE_6", "overlap_rate"):
        assert logs[0][f"val/{key}"] == pytest.approx(want[key], rel=1e-6, abs=1e-9), key
    assert logs[0]["val/loss"] == pytest.approx(loss_sum / 5, rel=1e-6)
