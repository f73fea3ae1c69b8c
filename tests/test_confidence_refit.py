"""benchmarks/confidence_refit.py: the hooked features reproduce the model's confidence, the shipped row
equals fimp eval, re-ranking leaves minFDE_6 alone, the min-FDE oracle's top mode is the best endpoint,
lambda 0 with 0 epochs reproduces the checkpoint, the fit lowers its objective, and bad input fails in one line."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch
from tiny_checkpoint import tiny_model, write_checkpoint

from fimp.data.scene import Scene
from fimp.data.synthetic import make_synthetic_scene

TH, TF = 20, 30
REPO = Path(__file__).resolve().parents[1]


def _scene(seed: int, scene_id: str, **kw) -> Scene:
    """A synthetic scene with every predictable agent scored (the generator scores only the focal agent)."""
    sc = make_synthetic_scene(seed=seed, scene_id=scene_id, **kw)
    v = sc.agents.valid
    scored = sc.agents.is_focal | (v[:, TH - 1] & v[:, TH - 2])
    return dataclasses.replace(sc, agents=dataclasses.replace(sc.agents, is_scored=scored)).validate()


def _bench():
    spec = importlib.util.spec_from_file_location("confidence_refit_bench", REPO / "benchmarks" / "confidence_refit.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def bench():
    return _bench()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny untrained 3-mode checkpoint and synthetic train (8 scenes) / val (5 scenes) caches."""
    from fimp.data.cache import CacheWriter

    root = tmp_path_factory.mktemp("crefit")
    for split, n, base in (("train", 8, 100), ("val", 5, 0)):
        w = CacheWriter(root / split, "synthetic", TH, TF)
        w.write("000", [_scene(base + k, f"{split}{k}", num_agents=6, num_lanes=20) for k in range(n)])
        w.finalize()
    ckpt = write_checkpoint(tiny_model(TH, TF), root / "m.ckpt")
    return root, ckpt


def _argv(root: Path, ckpt: Path, *extra: str) -> list[str]:
    return ["--ckpt", str(ckpt), "--train", str(root / "train"), "--val", str(root / "val"), "--stride", "2",
            "--val-limit", "4", "--batch-size", "3", "--no-progress", *extra]


@pytest.fixture(scope="module")
def result(tiny, bench):
    root, ckpt = tiny
    out = root / "out"
    assert bench.main(_argv(root, ckpt, "--lambdas", "0,1", "--epochs", "2", "--name", "t", "--out", str(out))) == 0
    return json.loads((out / "t.json").read_text()), out


def test_end_to_end_writes_json_and_markdown(result, tiny, bench, capsys):
    res, out = result
    root, ckpt = tiny
    assert list(res["rows"]) == ["shipped", "lambda=0", "lambda=1", "oracle_minFDE", "oracle_minADE"]
    assert res["checkpoint"] == str(ckpt) and res["machine"] and res["num_modes"] == 3
    assert res["num_train_scenes"] == 4 and res["num_val_scenes"] == 4 and res["num_train_agents"] >= 4
    assert res["collect_cpu_s"] >= 0 and set(res["fits"]) == {"lambda=0", "lambda=1"}
    assert all(f["cpu_s"] >= 0 and len(f["epoch_loss"]) == 2 for f in res["fits"].values())
    assert res["args"]["lambdas"] == "0,1" and res["args"]["stride"] == 2
    for r in res["rows"].values():
        assert set(bench.KEYS) <= set(r) and r["num_scenes"] == 4
    assert 0.0 <= res["offroad_floor"] <= 1.0 and res["offroad_floor_agents"] > 0
    md = (out / "t.md").read_text()
    assert "| row | minFDE_6 | minFDE_1 | brier-minFDE_6 |" in md and "| oracle_minFDE |" in md
    assert "no re-ranking" in md
    # the default name
    assert bench.main(_argv(root, ckpt, "--lambdas", "0", "--epochs", "0", "--out", str(out))) == 0
    assert (out / "confidence_refit.json").is_file() and (out / "confidence_refit.md").is_file()
    assert "oracle_minADE" in capsys.readouterr().out


def test_shipped_row_equals_fimp_eval(result, tiny, bench):
    from fimp.evaluate import evaluate
    from fimp.predict import Predictor

    res, _ = result
    root, ckpt = tiny
    ref = evaluate(Predictor.from_checkpoint(ckpt), root / "val", limit=4, batch_size=3, progress=False)
    ref = ref["models"]["fimp"]
    shipped = res["rows"]["shipped"]
    for k in bench.KEYS:
        assert shipped[k] == ref[k], k
    assert shipped["num_focal"] == ref["num_focal"]


def test_reranking_keeps_min_fde_6_and_the_oracle_top_mode_is_the_best(result):
    res, _ = result
    rows = res["rows"]
    # M = 3 <= 6: the top-6 set is every mode whatever the ranking
    assert len({r["minFDE_6"] for r in rows.values()}) == 1
    assert len({r["world_minFDE_6"] for r in rows.values()}) == 1
    assert len({r["turning_minFDE_6"] for r in rows.values()}) == 1
    o = rows["oracle_minFDE"]
    assert o["minFDE_1"] == o["minFDE_6"]  # exact: the top mode's FDE is the metric's own minimum
    for name, r in rows.items():
        assert o["minFDE_1"] <= r["minFDE_1"] + 1e-12, name
        assert o["all_minFDE_1"] <= r["all_minFDE_1"] + 1e-12, name
        assert r["offroad_rate"] >= res["offroad_floor"] - 1e-12, name  # no ranking beats the floor
    assert rows["shipped"]["all_minFDE_1"] > o["all_minFDE_1"]  # the test means something


def test_oracle_probabilities_by_construction(tiny, bench):
    """Random locations: the oracle's top mode is the min-FDE / min-ADE mode of every agent, rows sum to 1."""
    from fimp.data.cache import SceneCache
    from fimp.data.features import collate, scene_to_features
    from fimp.metrics import MetricAccumulator, agent_metrics
    from fimp.train.loss import mode_ade

    root, _ = tiny
    cache = SceneCache(root / "val")
    batch = collate([scene_to_features(cache[i]) for i in range(len(cache))])
    b, n = batch.agent_mask.shape
    loc = torch.cumsum(torch.randn(b, n, 6, TF, 2, generator=torch.Generator().manual_seed(1)), dim=3)
    fde = agent_metrics(batch.agent_to_world(loc), None, batch.agent_to_world(batch.fut), batch.fut_mask, k=6)
    has = batch.fut_mask.any(-1)
    for kind in ("fde", "ade"):
        p = bench.oracle_probabilities(batch, loc, kind)
        torch.testing.assert_close(p.sum(-1), torch.ones(b, n, dtype=p.dtype))
        assert torch.allclose(p.max(-1).values, torch.tensor(0.9 + 0.1 / 6, dtype=p.dtype))
        top = p.argmax(-1)
        want = (torch.from_numpy(fde.best_mode) if kind == "fde"
                else mode_ade(loc, batch.fut.float(), batch.fut_mask).argmin(-1))
        assert torch.equal(top[has], want[has]), kind
    acc = MetricAccumulator(ks=(1, 6))
    acc.update_batch(batch, loc, bench.oracle_probabilities(batch, loc, "fde"))
    m = acc.compute()
    assert m["minFDE_1"] == m["minFDE_6"] and m["all_minFDE_1"] == m["all_minFDE_6"]


def test_lambda0_with_0_epochs_reproduces_shipped(tiny, bench, tmp_path):
    root, ckpt = tiny
    assert bench.main(_argv(root, ckpt, "--lambdas", "0", "--epochs", "0", "--name", "z", "--out", str(tmp_path))) == 0
    res = json.loads((tmp_path / "z.json").read_text())
    a, b = res["rows"]["shipped"], res["rows"]["lambda=0"]
    for k in bench.KEYS:
        if a[k] is None:
            assert b[k] is None, k
        else:
            assert b[k] == pytest.approx(a[k], rel=1e-6, abs=1e-9), k
    assert res["fits"]["lambda=0"]["epoch_loss"] == []


def test_hooked_features_reproduce_the_confidence_and_the_fit_lowers_its_loss(tiny, bench):
    import torch.nn.functional as F

    from fimp.data.cache import SceneCache
    from fimp.data.features import collate, scene_to_features
    from fimp.predict import Predictor

    root, ckpt = tiny
    p = Predictor.from_checkpoint(ckpt)
    cache = SceneCache(root / "train")
    batch = collate([scene_to_features(cache[i]) for i in range(4)])
    grab = bench._Grab(p.model.head.confidence)
    out = p.run(batch)
    feats = grab.take()
    grab.remove()
    head = p.model.head.confidence
    with torch.no_grad():
        torch.testing.assert_close(bench.head_probabilities(head, batch, feats, 3), out.prob)
        f, e, w = bench.training_rows(batch, out, feats)
        agents = (batch.predict_mask & batch.agent_mask & batch.fut_mask.any(-1))
        assert len(f) == int(agents.sum()) > 0 and e.shape == (len(f), 3) and w.shape == (len(f),)
        torch.testing.assert_close(F.softplus(head(f.reshape(-1, 16)))[:, 0].reshape(-1, 3), out.pred_error[agents])
    # fitting on these rows: deterministic for a seed, and it lowers the objective
    def objective(h, lam):
        with torch.no_grad():
            d = F.softplus(h(f.reshape(-1, 16)))[:, 0].reshape(-1, 3)
            return float(F.smooth_l1_loss(d, e) + lam * F.cross_entropy(-d, w))

    h1, losses = bench.fit(head, f, e, w, 1.0, epochs=30, lr=1e-2, seed=0)
    h2, _ = bench.fit(head, f, e, w, 1.0, epochs=30, lr=1e-2, seed=0)
    assert len(losses) == 30 and objective(h1, 1.0) < objective(head, 1.0)
    assert all(torch.equal(a, b) for a, b in zip(h1.state_dict().values(), h2.state_dict().values(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(head.state_dict().values(),
                                                 p.model.head.confidence.state_dict().values(), strict=True))
    assert not math.isclose(objective(h1, 1.0), objective(head, 1.0))


def _fails(bench, argv: list[str], match: str) -> None:
    with pytest.raises(SystemExit, match=match) as e:
        bench.main(argv)
    msg = str(e.value)
    assert msg.startswith("confidence_refit: ") and "\n" not in msg, msg


def test_errors_are_one_line(tiny, bench, tmp_path):
    from fimp.data.cache import CacheWriter

    root, ckpt = tiny
    base = ["--ckpt", str(ckpt), "--out", str(tmp_path), "--no-progress", "--name", "x"]
    _fails(bench, base + ["--train", str(tmp_path / "missing"), "--val", str(root / "val")], "no train scene cache")
    _fails(bench, base + ["--train", str(root / "train"), "--val", str(tmp_path / "missing")], "no val scene cache")
    w = CacheWriter(tmp_path / "short", "synthetic", TH, 12)
    w.write("000", [make_synthetic_scene(num_agents=3, num_lanes=5, num_history=TH, num_future=12, seed=1)])
    w.finalize()
    _fails(bench, base + ["--train", str(root / "train"), "--val", str(tmp_path / "short")], "12 future steps")
    _fails(bench, base + ["--train", str(tmp_path / "short"), "--val", str(root / "val")], "12 future steps")
    bad = tmp_path / "junk.ckpt"
    bad.write_bytes(b"not a checkpoint")
    for c in (tmp_path / "nope.ckpt", bad):
        _fails(bench, ["--ckpt", str(c), "--train", str(root / "train"), "--val", str(root / "val"),
                       "--out", str(tmp_path)], str(c.name))
    for lams, why in (("a,b", "comma-separated numbers"), ("-1", ">= 0"), ("", "comma-separated"),
                      ("1,nan", ">= 0"), ("1,1.0", "twice")):
        _fails(bench, _argv(root, ckpt, "--lambdas", lams, "--out", str(tmp_path)), why)
    _fails(bench, _argv(root, ckpt, "--epochs", "-1", "--out", str(tmp_path)), "--epochs must be >= 0")
    _fails(bench, _argv(root, ckpt, "--stride", "0", "--out", str(tmp_path)), "--stride must be >= 1")
    assert not (tmp_path / "x.json").exists()
