"""benchmarks/ablations.py: the variant table, resume logic, JSON layout and the top-k hit rate.

No training here: result files are written by hand, the hit rate runs on one synthetic batch.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def abl():
    spec = importlib.util.spec_from_file_location("ablations", ROOT / "benchmarks" / "ablations.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ablations"] = mod
    spec.loader.exec_module(mod)
    return mod


MODEL = {"preset": "small", "dropout": 0.1}


def test_core_names_and_table_rows(abl):
    assert abl.variant_names("core") == ["constant_velocity", "no_future_interaction", "nearest_10", "fimp", "fimp_aux"]
    names = abl.variant_names("all")
    # every row of Tables I-III has a variant, and full FIMP is the reference row of each table
    for rows in abl.TABLES.values():
        assert {n for _, n, _ in rows} <= set(names)
        assert "fimp" in {n for _, n, _ in rows}
    assert sum(len(r) for r in abl.TABLES.values()) == 5 + 7 + 4
    with pytest.raises(abl.AblationError):
        abl.variant_names("some")


# the intended switch of every variant, relative to full FIMP (small preset)
EXPECTED_DIFF = {
    "fimp": set(),
    "fimp_aux": {"affinity_aux_weight"},
    "no_future_interaction": {"future_agent_agent", "future_agent_lane"},
    "al_only": {"history_agent_agent", "future_agent_agent", "future_agent_lane"},
    "al_future_aa": {"history_agent_agent", "future_agent_lane"},
    "no_future_lane": {"future_agent_lane"},
    "radius_50": {"matching"},  # match_radius 50 is the default
    "radius_100": {"matching", "match_radius"},
    "nearest_5": {"matching", "top_k"},
    "nearest_10": {"matching"},  # k = 10 is the default
    "affinity_5": {"top_k"},
    "affinity_20": {"top_k"},
    "zones_3": {"num_zones"},
    "zones_6": {"num_zones"},
    "zones_10": {"num_zones"},
}


def test_each_variant_differs_from_fimp_in_exactly_its_switch(abl):
    from fimp.model import FIMPConfig

    ref = abl.variant_model_config("fimp", MODEL)
    assert ref["hidden"] == 64 and ref["matching"] == "affinity" and ref["top_k"] == 10 and ref["num_zones"] == 5
    assert ref["future_agent_agent"] and ref["future_agent_lane"] and ref["history_agent_agent"]
    trained = [n for n, v in abl.VARIANTS.items() if v.trained]
    assert set(trained) == set(EXPECTED_DIFF)
    for name in trained:
        cfg = abl.variant_model_config(name, MODEL)
        FIMPConfig.from_dict(cfg)  # valid (e.g. Z divides the 30 future steps)
        assert set(abl.config_diff(cfg, ref)) == EXPECTED_DIFF[name], name
    nf = abl.variant_model_config("no_future_interaction", MODEL)
    assert not FIMPConfig.from_dict(nf).uses_future_agent_agent and not nf["future_agent_lane"]
    assert abl.variant_model_config("nearest_10", MODEL)["matching"] == "nearest"
    with pytest.raises(abl.AblationError):
        abl.variant_model_config("constant_velocity", MODEL)


def test_job_config_changes_only_model_seed_out_and_steps(abl, tmp_path):
    base = abl.base_config(abl.DEFAULT_CONFIG, tmp_path / "d")
    assert base["data"]["train"] == str(tmp_path / "d" / "train") and base["data"]["val"] is None
    cfg = abl.job_config(base, "nearest_10", 3, tmp_path / "run", 77)
    assert cfg["seed"] == 3 and cfg["trainer"]["max_steps"] == 77 and cfg["out"] == str(tmp_path / "run")
    assert cfg["model"] == {**base["model"], "matching": "nearest", "top_k": 10}
    assert cfg["optim"] == base["optim"] and cfg["data"] == base["data"]
    assert "max_steps" not in base["trainer"]  # the base is not mutated


def _args(tmp_path, **kw):
    d = dict(budget_steps=100, budget_minutes=None, config=abl_config(), data=tmp_path / "sim-bench",
             out=tmp_path / "res", test_limit=None)
    d.update(kw)
    return argparse.Namespace(**d)


def abl_config():
    return ROOT / "configs" / "fimp-sim-bench.yaml"


def _metrics(fde, overlap):
    return {"minADE_6": fde / 2, "minFDE_6": fde, "MR_6": 0.1, "overlap_rate": overlap, "num_scenes": 10}


def _write_result(abl, paths, name, seed, budget, fde, overlap):
    paths.result(name, seed).parent.mkdir(parents=True, exist_ok=True)
    paths.result(name, seed).write_text(json.dumps({
        "variant": name, "seed": seed, "metrics": _metrics(fde, overlap), "params": 1234, "budget": budget,
        "train": {"steps": 100, "epochs": 0.5, "wall_s": 60.0, "eval_s": 5.0, "threads": 1},
    }))


def test_finished_jobs_are_skipped_and_foreign_budgets_refused(abl, tmp_path):
    args = _args(tmp_path)
    paths = abl.Paths(args.out)
    budget = abl.make_budget(args, abl.base_config(args.config, args.data))
    assert budget["mode"] == "steps" and budget["steps"] == 100 and budget["batch_size"] == 16
    assert budget["accelerator"] == "cpu" and "accelerator" not in abl.budget_key(budget)
    names = abl.variant_names("core")
    jobs = abl.pending_jobs(names, [0, 1], paths, budget)
    # constant velocity is never trained; the headline variants come first, seed-major
    assert jobs == [("fimp", 0), ("no_future_interaction", 0), ("fimp_aux", 0),
                    ("fimp", 1), ("no_future_interaction", 1), ("fimp_aux", 1),
                    ("nearest_10", 0), ("nearest_10", 1)]
    _write_result(abl, paths, "fimp", 0, budget, 1.0, 0.1)
    assert ("fimp", 0) not in abl.pending_jobs(names, [0, 1], paths, budget)
    assert len(abl.pending_jobs(names, [0, 1], paths, budget)) == 7
    other = abl.make_budget(_args(tmp_path, budget_steps=200), abl.base_config(args.config, args.data))
    with pytest.raises(abl.AblationError, match="budget"):
        abl.pending_jobs(names, [0], paths, other)
    # the same folder name regenerated by another generator version: refused, not mixed in
    (args.data).mkdir(parents=True, exist_ok=True)
    (args.data / "sim-config.json").write_text(json.dumps({"generator_version": 99}))
    regenerated = abl.make_budget(args, abl.base_config(args.config, args.data))
    assert regenerated["data"] == budget["data"] and regenerated["data_sha"] != budget["data_sha"]
    with pytest.raises(abl.AblationError, match="budget"):
        abl.pending_jobs(names, [0], paths, regenerated)
    paths.result("nearest_10", 0).write_text("{truncated")
    with pytest.raises(abl.AblationError, match="not valid JSON"):
        abl.pending_jobs(names, [0], paths, budget)


def test_aggregate_layout_mean_std_and_headline(abl, tmp_path):
    args = _args(tmp_path)
    paths = abl.Paths(args.out)
    budget = abl.make_budget(args, abl.base_config(args.config, args.data))
    for seed, (f, o) in enumerate([(1.0, 0.10), (1.2, 0.12)]):
        _write_result(abl, paths, "fimp", seed, budget, f, o)
    for seed, (f, o) in enumerate([(1.5, 0.30), (1.4, 0.28)]):
        _write_result(abl, paths, "no_future_interaction", seed, budget, f, o)
    cv = _metrics(3.0, 0.5)
    s = abl.aggregate(abl.variant_names("core"), [0, 1], paths, budget, cv, {"fimp": 12.5})
    assert set(s) >= {"variants", "seeds", "per_seed", "budget", "machine"}
    assert s["seeds"] == [0, 1]
    assert set(s["variants"]) == {"constant_velocity", "fimp", "no_future_interaction"}  # nearest_10 not run
    v = s["variants"]["fimp"]
    assert v["minFDE_6"] == pytest.approx(1.1) and v["std"]["minFDE_6"] == pytest.approx(0.1414, abs=1e-3)
    assert v["params"] == 1234 and v["latency_ms_b1"] == 12.5 and v["num_seeds"] == 2
    assert s["per_seed"]["fimp"]["1"]["minFDE_6"] == 1.2
    assert s["variants"]["constant_velocity"]["minFDE_6"] == 3.0
    json.dumps(s, allow_nan=False)
    h = abl.headline(s)
    assert h["minFDE_6"]["reduction"] == pytest.approx((1.45 - 1.1) / 1.45)
    assert h["minFDE_6"]["beyond_seed_spread"]  # 1.2 < 1.4
    assert h["overlap_rate"]["met"] and h["goal_met"]
    # overlapping seed ranges: not beyond the spread, the goal is not met
    _write_result(abl, paths, "no_future_interaction", 1, budget, 1.15, 0.28)
    h = abl.headline(abl.aggregate(abl.variant_names("core"), [0, 1], paths, budget, cv, {}))
    assert not h["minFDE_6"]["beyond_seed_spread"] and not h["goal_met"]
    # the auxiliary-loss variant gets its own headline, keyed by its name, once it has results
    assert abl.headline(s, "fimp_aux") is None
    for seed, (f, o) in enumerate([(1.3, 0.2), (1.35, 0.25)]):
        _write_result(abl, paths, "fimp_aux", seed, budget, f, o)
    s = abl.aggregate(abl.variant_names("core"), [0, 1], paths, budget, cv, {})
    ha = abl.headline(s, "fimp_aux")
    assert ha["variant"] == "fimp_aux" and ha["minFDE_6"]["fimp_aux"] == pytest.approx(1.325)
    assert ha["minFDE_6"]["fimp_aux_range"] == [1.3, 1.35] and not ha["minFDE_6"]["beyond_seed_spread"]
    md = abl.render_markdown(s, None, [])
    assert "## Headline: full FIMP vs no future interaction" in md
    assert "## Headline: full FIMP + auxiliary affinity loss vs no future interaction" in md
    assert "`fimp_aux` 1.325" in md


def test_write_docs_keeps_hand_written_text(abl, tmp_path):
    p = tmp_path / "results.md"
    abl.write_docs(p, f"{abl.BEGIN}\nfirst\n{abl.END}\n")
    p.write_text("# Title\n\nmy notes before\n\n" + p.read_text().split("\n", 2)[2] + "\nmy notes after\n")
    abl.write_docs(p, f"{abl.BEGIN}\nsecond\n{abl.END}\n")
    text = p.read_text()
    assert "my notes before" in text and "my notes after" in text and "second" in text and "first" not in text


def test_topk_hit_rate_on_a_synthetic_batch(abl):
    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene

    batch = collate([scene_to_features(make_synthetic_scene(num_agents=12, num_lanes=10, seed=s, partial_fraction=0.0))
                     for s in (1, 2)])
    b, n = batch.agent_mask.shape
    m, z, k, t = 2, 3, 3, batch.fut.shape[2]
    gt = batch.agent_to_world(batch.fut)
    # an oracle selection: at every zone, the k agents nearest in the ground truth at the zone's end
    oracle = torch.full((b, m, z, n, k), -1, dtype=torch.long)
    for zi in range(z):
        tz = (zi + 1) * (t // z) - 1
        d = torch.cdist(gt[:, :, tz], gt[:, :, tz])
        d = d.masked_fill(torch.eye(n, dtype=torch.bool), float("inf"))
        d = d.masked_fill(~(batch.agent_mask & batch.fut_mask[:, :, tz])[:, None, :], float("inf"))
        oracle[:, :, zi] = d.topk(k, largest=False).indices[:, None]
    prob = torch.full((b, n, m), 1.0 / m)
    s = abl.topk_hit_stats(batch, SimpleNamespace(topk_index=oracle, prob=prob), k)
    agents = s["agents"]
    assert float(agents.sum()) > 0
    assert torch.allclose(s["affinity_best"] / agents, torch.ones(z, dtype=torch.float64))
    assert torch.allclose(s["affinity_best_recall3"] / agents, torch.ones(z, dtype=torch.float64))  # k = 3
    # the nearest-by-current-distance selection is a real baseline: at most perfect, and above chance here
    near = s["nearest_now"] / agents
    assert bool((near <= 1 + 1e-9).all())
    rnd = s["random"] / agents
    assert bool((rnd < 1).all()) and bool((rnd > 0).all())
    # a selection of nobody judges nobody: no agent counted
    empty = torch.full_like(oracle, -1)
    s2 = abl.topk_hit_stats(batch, SimpleNamespace(topk_index=empty, prob=prob), k)
    assert float(s2["agents"].sum()) == 0


def test_paired_stats_sign_and_agent_bins(abl):
    rows = [{"fimp_minFDE_6": 1.0, "before_minFDE_6": 2.0, "fimp_overlap": False, "before_overlap": True, "agents": 5},
            {"fimp_minFDE_6": 3.0, "before_minFDE_6": 2.0, "fimp_overlap": False, "before_overlap": False, "agents": 30},
            {"fimp_minFDE_6": 1.0, "before_minFDE_6": 1.5, "fimp_overlap": True, "before_overlap": True, "agents": 15}]
    p = abl.paired_stats(rows, k=10)
    assert p["all"]["scenes"] == 3 and p["all"]["diff_mean"] == pytest.approx(0.5 / 3)
    assert p["all"]["share_fimp_better"] == pytest.approx(2 / 3)
    assert p["all"]["before_overlap_rate"] == pytest.approx(2 / 3) and p["all"]["fimp_overlap_rate"] == pytest.approx(1 / 3)
    bins = p["by_agents"]
    assert [b["scenes"] for b in bins.values()] == [1, 1, 1]  # <= 11, 12-21, > 21 agents
    assert bins["<= 11 agents"]["diff_mean"] == pytest.approx(1.0) and bins["> 21 agents"]["diff_mean"] == pytest.approx(-1.0)


def test_pin_code_snapshots_src_and_refuses_after_fimp_import(abl, tmp_path):
    import fimp  # noqa: F401 - the test process has fimp imported already

    assert abl.pin_code(tmp_path, create=False) is None  # nothing pinned, nothing created
    before = list(sys.path)
    with pytest.raises(abl.AblationError, match="imported before"):
        abl.pin_code(tmp_path, create=True)
    snap = abl.Paths(tmp_path).runs / "_code"
    assert (snap / "src" / "fimp" / "model" / "fimp.py").is_file() and (snap / "COMMIT").read_text().strip()
    assert sys.path == before


def test_gpu_accelerator_without_cuda_is_a_clear_error(abl, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA; the error path is for machines without it")
    with pytest.raises(SystemExit):
        abl.parse_args(["--accelerator", "gpu"])
    assert "no CUDA device" in capsys.readouterr().err
    args = abl.parse_args(["--accelerator", "cpu", "--gpus", "2"])
    assert args.accelerator == "cpu" and args.gpus == 2
