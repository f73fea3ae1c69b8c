"""benchmarks/ablation (the package behind benchmarks/ablations.py): the variant table, resume logic,
JSON layout, the report rebuilt from result files, one training job through fimp.train.runner.fit.

Result files are written by hand; the one training test runs a tiny FIMP for a few steps.
The analysis functions themselves are tested in test_analysis.py.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from ablation import cli, common, evaluation, jobs, report, variants  # noqa: E402


@pytest.fixture(scope="module")
def abl():
    """The entry script loads (it only sets up the path and imports the package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("ablations_entry", ROOT / "benchmarks" / "ablations.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main is cli.main
    return mod


MODEL = {"preset": "small", "dropout": 0.1}


def test_core_names_and_table_rows(abl):
    assert variants.variant_names("core") == ["constant_velocity", "no_future_interaction", "nearest_10", "fimp", "fimp_aux"]
    names = variants.variant_names("all")
    # every row of Tables I-III has a variant, and full FIMP is the reference row of each table
    for rows in variants.TABLES.values():
        assert {n for _, n, _ in rows} <= set(names)
        assert "fimp" in {n for _, n, _ in rows}
    assert sum(len(r) for r in variants.TABLES.values()) == 5 + 7 + 4
    with pytest.raises(common.AblationError):
        variants.variant_names("some")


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

    ref = variants.variant_model_config("fimp", MODEL)
    assert ref["hidden"] == 64 and ref["matching"] == "affinity" and ref["top_k"] == 10 and ref["num_zones"] == 5
    assert ref["future_agent_agent"] and ref["future_agent_lane"] and ref["history_agent_agent"]
    trained = [n for n, v in variants.VARIANTS.items() if v.trained]
    assert set(trained) == set(EXPECTED_DIFF)
    for name in trained:
        cfg = variants.variant_model_config(name, MODEL)
        FIMPConfig.from_dict(cfg)  # valid (e.g. Z divides the 30 future steps)
        assert set(variants.config_diff(cfg, ref)) == EXPECTED_DIFF[name], name
    nf = variants.variant_model_config("no_future_interaction", MODEL)
    assert not FIMPConfig.from_dict(nf).uses_future_agent_agent and not nf["future_agent_lane"]
    assert variants.variant_model_config("nearest_10", MODEL)["matching"] == "nearest"
    with pytest.raises(common.AblationError):
        variants.variant_model_config("constant_velocity", MODEL)


def test_job_config_changes_only_model_seed_out_and_steps(abl, tmp_path):
    base = jobs.base_config(common.DEFAULT_CONFIG, tmp_path / "d")
    assert base["data"]["train"] == str(tmp_path / "d" / "train") and base["data"]["val"] is None
    cfg = jobs.job_config(base, "nearest_10", 3, tmp_path / "run", 77)
    assert cfg["seed"] == 3 and cfg["trainer"]["max_steps"] == 77 and cfg["out"] == str(tmp_path / "run")
    assert cfg["model"] == {**base["model"], "matching": "nearest", "top_k": 10}
    assert cfg["optim"] == base["optim"] and cfg["data"] == base["data"]
    assert cfg["trainer"]["max_epochs"] == -1  # the step budget alone ends a job
    assert base["trainer"]["max_steps"] is None and base["trainer"]["max_epochs"] == 64  # the base is not mutated


def test_recipe_overrides_reach_the_config_and_the_budget(abl, tmp_path):
    base = jobs.base_config(common.DEFAULT_CONFIG, tmp_path / "d", ["optim.lr=1e-3", "trainer.log_every_n_steps=5"])
    assert base["optim"]["lr"] == pytest.approx(1e-3) and base["trainer"]["log_every_n_steps"] == 5
    ema = jobs.base_config(common.DEFAULT_CONFIG, tmp_path / "d", ["trainer.ema_decay=0.999"])  # EMA weights
    assert ema["trainer"]["ema_decay"] == pytest.approx(0.999)
    assert jobs.job_config(ema, "fimp", 0, tmp_path / "r", 10)["trainer"]["ema_decay"] == pytest.approx(0.999)
    with pytest.raises(common.AblationError, match="optim.ema_decay"):  # an option the trainer lacks: one clear line
        jobs.base_config(common.DEFAULT_CONFIG, tmp_path / "d", ["optim.ema_decay=0.999"])
    plain = jobs.make_budget(_args(tmp_path), jobs.base_config(common.DEFAULT_CONFIG, tmp_path / "d"))
    tuned = jobs.make_budget(_args(tmp_path, set=["optim.lr=1e-3"]), base)
    assert plain["overrides"] is None and tuned["overrides"] == ["optim.lr=1e-3"] and tuned["lr"] == pytest.approx(1e-3)
    assert jobs.budget_key(plain) != jobs.budget_key(tuned)  # results of another recipe are never mixed in
    # results written before --set existed (no "overrides" key) still match a plain run
    old = {k: v for k, v in plain.items() if k != "overrides"}
    assert jobs.budget_key(old) == jobs.budget_key(plain)
    args = cli.parse_args(["--set", "optim.lr=1e-3", "--set", "optim.warmup_steps=5"])
    assert args.set == ["optim.lr=1e-3", "optim.warmup_steps=5"]
    cmd = jobs.job_command(args, "fimp", 2)
    assert cmd[-3:] == ["--job", "fimp", "2"] and cmd.count("--set") == 2 and "optim.warmup_steps=5" in cmd
    with pytest.raises(SystemExit):
        cli.parse_args(["--set", "optim.lr"])


def test_first_seed_selects_the_seed_range():
    assert cli.seed_list(cli.parse_args([])) == [0, 1]
    assert cli.seed_list(cli.parse_args(["--seeds", "1", "--first-seed", "1"])) == [1]
    assert cli.seed_list(cli.parse_args(["--seeds", "3", "--first-seed", "2"])) == [2, 3, 4]
    with pytest.raises(SystemExit):
        cli.parse_args(["--first-seed", "-1"])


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
    paths = common.Paths(args.out)
    budget = jobs.make_budget(args, jobs.base_config(args.config, args.data))
    assert budget["mode"] == "steps" and budget["steps"] == 100 and budget["batch_size"] == 16
    assert budget["accelerator"] == "cpu" and "accelerator" not in jobs.budget_key(budget)
    names = variants.variant_names("core")
    pending = jobs.pending_jobs(names, [0, 1], paths, budget)
    # constant velocity is never trained; the headline variants come first, seed-major
    assert pending == [("fimp", 0), ("no_future_interaction", 0), ("fimp_aux", 0),
                    ("fimp", 1), ("no_future_interaction", 1), ("fimp_aux", 1),
                    ("nearest_10", 0), ("nearest_10", 1)]
    _write_result(abl, paths, "fimp", 0, budget, 1.0, 0.1)
    assert ("fimp", 0) not in jobs.pending_jobs(names, [0, 1], paths, budget)
    assert len(jobs.pending_jobs(names, [0, 1], paths, budget)) == 7
    other = jobs.make_budget(_args(tmp_path, budget_steps=200), jobs.base_config(args.config, args.data))
    with pytest.raises(common.AblationError, match="budget"):
        jobs.pending_jobs(names, [0], paths, other)
    # the same folder name regenerated by another generator version: refused, not mixed in
    (args.data).mkdir(parents=True, exist_ok=True)
    (args.data / "sim-config.json").write_text(json.dumps({"generator_version": 99}))
    regenerated = jobs.make_budget(args, jobs.base_config(args.config, args.data))
    assert regenerated["data"] == budget["data"] and regenerated["data_sha"] != budget["data_sha"]
    with pytest.raises(common.AblationError, match="budget"):
        jobs.pending_jobs(names, [0], paths, regenerated)
    paths.result("nearest_10", 0).write_text("{truncated")
    with pytest.raises(common.AblationError, match="not valid JSON"):
        jobs.pending_jobs(names, [0], paths, budget)


def test_aggregate_layout_mean_std_and_headline(abl, tmp_path):
    args = _args(tmp_path)
    paths = common.Paths(args.out)
    budget = jobs.make_budget(args, jobs.base_config(args.config, args.data))
    for seed, (f, o) in enumerate([(1.0, 0.10), (1.2, 0.12)]):
        _write_result(abl, paths, "fimp", seed, budget, f, o)
    for seed, (f, o) in enumerate([(1.5, 0.30), (1.4, 0.28)]):
        _write_result(abl, paths, "no_future_interaction", seed, budget, f, o)
    cv = _metrics(3.0, 0.5)
    s = report.aggregate(variants.variant_names("core"), [0, 1], paths, budget, cv, {"fimp": 12.5})
    assert set(s) >= {"variants", "seeds", "per_seed", "budget", "machine"}
    assert s["seeds"] == [0, 1]
    assert set(s["variants"]) == {"constant_velocity", "fimp", "no_future_interaction"}  # nearest_10 not run
    v = s["variants"]["fimp"]
    assert v["minFDE_6"] == pytest.approx(1.1) and v["std"]["minFDE_6"] == pytest.approx(0.1414, abs=1e-3)
    assert v["params"] == 1234 and v["latency_ms_b1"] == 12.5 and v["num_seeds"] == 2
    assert s["per_seed"]["fimp"]["1"]["minFDE_6"] == 1.2
    assert s["variants"]["constant_velocity"]["minFDE_6"] == 3.0
    json.dumps(s, allow_nan=False)
    h = report.headline(s)
    assert h["minFDE_6"]["reduction"] == pytest.approx((1.45 - 1.1) / 1.45)
    assert h["minFDE_6"]["beyond_seed_spread"]  # 1.2 < 1.4
    assert h["overlap_rate"]["met"] and h["goal_met"]
    # overlapping seed ranges: not beyond the spread, the goal is not met
    _write_result(abl, paths, "no_future_interaction", 1, budget, 1.15, 0.28)
    h = report.headline(report.aggregate(variants.variant_names("core"), [0, 1], paths, budget, cv, {}))
    assert not h["minFDE_6"]["beyond_seed_spread"] and not h["goal_met"]
    # the auxiliary-loss variant gets its own headline, keyed by its name, once it has results
    assert report.headline(s, "fimp_aux") is None
    for seed, (f, o) in enumerate([(1.3, 0.2), (1.35, 0.25)]):
        _write_result(abl, paths, "fimp_aux", seed, budget, f, o)
    s = report.aggregate(variants.variant_names("core"), [0, 1], paths, budget, cv, {})
    ha = report.headline(s, "fimp_aux")
    assert ha["variant"] == "fimp_aux" and ha["minFDE_6"]["fimp_aux"] == pytest.approx(1.325)
    assert ha["minFDE_6"]["fimp_aux_range"] == [1.3, 1.35] and not ha["minFDE_6"]["beyond_seed_spread"]
    md = report.render_markdown(s, None, [])
    assert "agents each" not in md  # no test-split sizes recorded (results made before they were)
    s["data"] = {"path": "data/sim-dense", "scenes": {"test": 100}, "test_agents_median": 31.0,
                 "test_share_more_than_k_plus_1": 0.84, "test_k": 10}
    md = report.render_markdown(s, None, [])
    assert "100 test scenes (median 31 agents each, 84% with more than k + 1 = 11, where top-k has to choose)" in md
    assert "## Headline: full FIMP vs no future interaction" in md
    assert "## Headline: full FIMP + auxiliary affinity loss vs no future interaction" in md
    assert "`fimp_aux` 1.325" in md


def test_data_info_records_the_generator_settings_and_split_sizes(abl, tmp_path):
    summ = {"preset": "bench-dense", "seed": 0, "scenes": {"test": 5}, "agents_per_scene": {"p50": 30.0},
            "generator_version": 3, "preset_settings": {"name": "bench-dense", "radius": 130.0},
            "agents_per_scene_by_split": {"test": {"p50": 31.0, "share_more_than_11": 0.9}},
            "generation_time_s": {"last_run_wall": 12.5}}
    (tmp_path / "summary.json").write_text(json.dumps(summ))
    info = jobs.data_info(tmp_path)
    assert info["preset_settings"]["radius"] == 130.0 and info["generator_version"] == 3
    assert info["agents_per_scene_by_split"]["test"]["share_more_than_11"] == 0.9
    assert info["generation_wall_s"] == 12.5
    del summ["preset_settings"], summ["agents_per_scene_by_split"]  # a round-1 summary: still readable
    (tmp_path / "summary.json").write_text(json.dumps(summ))
    assert "preset_settings" not in jobs.data_info(tmp_path) and jobs.data_info(tmp_path)["preset"] == "bench-dense"


def test_write_docs_keeps_hand_written_text(abl, tmp_path):
    p = tmp_path / "results.md"
    report.write_docs(p, f"{report.BEGIN}\nfirst\n{report.END}\n")
    p.write_text("# Title\n\nmy notes before\n\n" + p.read_text().split("\n", 2)[2] + "\nmy notes after\n")
    report.write_docs(p, f"{report.BEGIN}\nsecond\n{report.END}\n")
    text = p.read_text()
    assert "my notes before" in text and "my notes after" in text and "second" in text and "first" not in text


def test_pin_code_snapshots_src_and_refuses_after_fimp_import(abl, tmp_path):
    import fimp  # noqa: F401 - the test process has fimp imported already

    assert jobs.pin_code(tmp_path, create=False) is None  # nothing pinned, nothing created
    before = list(sys.path)
    with pytest.raises(common.AblationError, match="imported before"):
        jobs.pin_code(tmp_path, create=True)
    snap = common.Paths(tmp_path).runs / "_code"
    assert (snap / "src" / "fimp" / "model" / "fimp.py").is_file() and (snap / "COMMIT").read_text().strip()
    assert sys.path == before


def test_driver_uses_only_fimp_names_its_own_checkout_defines(abl):
    wanted = jobs.driver_fimp_imports()
    assert "checkpoint_weights" in wanted["fimp.pretrained"] and "analyse_models" in wanted["fimp.analysis"]
    assert jobs.missing_fimp_api(ROOT / "src") == []


def test_pin_older_than_the_driver_is_refused_before_any_job(abl, tmp_path):
    """A pinned copy that lacks what the driver imports fails at the start, not after a job's training."""
    import shutil

    snap = common.Paths(tmp_path).runs / "_code"
    shutil.copytree(ROOT / "src" / "fimp", snap / "src" / "fimp", ignore=shutil.ignore_patterns("__pycache__"))
    (snap / "COMMIT").write_text("0123abc\n")
    pre = snap / "src" / "fimp" / "pretrained.py"
    pre.write_text(pre.read_text().replace("def checkpoint_weights(", "def _older_name("))
    assert jobs.missing_fimp_api(snap / "src") == ["fimp.pretrained.checkpoint_weights"]
    pre.write_text(pre.read_text() + "\ntry:\n    pass\nexcept ImportError:\n    def checkpoint_weights():\n        pass\n")
    assert jobs.missing_fimp_api(snap / "src") == []  # defined inside a top-level try block counts
    pre.write_text(pre.read_text().replace("def checkpoint_weights():", "def _still_older():"))
    assert jobs.missing_fimp_api(snap / "src") == ["fimp.pretrained.checkpoint_weights"]
    shutil.rmtree(snap / "src" / "fimp" / "analysis")
    assert jobs.missing_fimp_api(snap / "src") == ["fimp.analysis", "fimp.pretrained.checkpoint_weights"]
    before = list(sys.path)
    with pytest.raises(common.AblationError, match=r"commit 0123abc\) lacks fimp.analysis, fimp.pretrained.checkpoint_weights"):
        jobs.pin_code(tmp_path, create=False)
    assert sys.path == before


def test_gpu_accelerator_without_cuda_is_a_clear_error(abl, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA; the error path is for machines without it")
    with pytest.raises(SystemExit):
        cli.parse_args(["--accelerator", "gpu"])
    assert "no CUDA device" in capsys.readouterr().err
    args = cli.parse_args(["--accelerator", "cpu", "--gpus", "2"])
    assert args.accelerator == "cpu" and args.gpus == 2


def test_only_report_rebuilds_the_committed_report_from_result_files(abl, tmp_path):
    """The committed results (no runs, no data in git) give exactly the committed docs/results.md block."""
    import shutil

    out, docs = tmp_path / "results", tmp_path / "docs" / "results.md"
    shutil.copytree(ROOT / "benchmarks" / "results", out, ignore=shutil.ignore_patterns("runs"))
    shutil.copytree(ROOT / "docs" / "figures", docs.parent / "figures")
    docs.write_text("# kept\n\nnotes\n")
    committed = json.loads((out / "ablations.json").read_text())
    seeds = max(len(s) for s in committed["per_seed"].values())
    rc = cli.main(["--tables", "all", "--seeds", str(seeds), "--only-report", "--out", str(out), "--docs", str(docs),
                   "--data", str(tmp_path / "sim-bench")])  # a folder of the benchmark's name that is absent
    assert rc == 0
    text = docs.read_text()
    assert text.startswith("# kept\n\nnotes\n") and report.BEGIN in text

    def block(t: str) -> str:
        return t[t.index(report.BEGIN):t.index(report.END)]

    here = block(text).replace(f"`{tmp_path / 'sim-bench'}`", "`data/sim-bench`")  # the only checkout-specific text
    assert here == block((ROOT / "docs" / "results.md").read_text())
    rebuilt = json.loads((out / "ablations.json").read_text())
    for key in ("variants", "per_seed", "train", "headline", "headline_aux", "analysis", "machine", "code"):
        assert rebuilt[key] == committed[key], key
    assert not (out / "ablations" / "runs").exists()  # a report-only run pins (copies) no code


def test_cached_values_survive_another_checkout(abl, tmp_path):
    budget = {"mode": "steps", "steps": 5, "data": "d"}
    f = tmp_path / "analysis.json"
    f.write_text(json.dumps({"key": {"budget": budget, "seed": 0, "before": "/elsewhere/runs/nfi-s0/final.ckpt"},
                             "value": {"x": 1}}))
    key = {"budget": {**budget, "overrides": None}, "seed": 0, "before": str(tmp_path / "runs" / "nfi-s0" / "final.ckpt")}
    assert evaluation.cached(f, key, None) == {"x": 1}
    assert evaluation.cached(f, {**key, "seed": 1}, None) is None  # another seed: not this value
    assert evaluation.cached(f, {**key, "seed": 1}, lambda: {"x": 2}) == {"x": 2}
    assert json.loads(f.read_text())["key"]["seed"] == 1


def test_a_job_trains_through_fit_for_exactly_the_budget_and_resumes(abl, tmp_path):
    from test_train import TINY_MODEL, make_cache

    from fimp.predict import Predictor
    from fimp.train.config import load_config

    train = make_cache(tmp_path / "train")
    base = load_config(None, [f"data.train={train}", "data.batch_size=4", "trainer.threads=1", "trainer.checkpoint_every_n_steps=2",
                              "trainer.log_every_n_steps=1", *TINY_MODEL])
    run = tmp_path / "runs" / "fimp-s0"
    cfg = jobs.job_config(base, "no_future_interaction", 0, run, 5)  # 5 steps: stops inside the second epoch
    budget = {"mode": "steps", "steps": 5, "accelerator": "cpu"}
    info = jobs.train_job(cfg, budget, run)
    assert info["steps"] == 5 and not info["resumed"] and info["epochs"] == pytest.approx(5 * 4 / 12, abs=1e-3)
    assert info["model_config"]["future_agent_agent"] is False and info["params"] > 0
    tail = info["train_loss_tail"]  # the end-of-budget loss travels in the result file (runs are not in git)
    assert len(tail["steps"]) == 4 and tail["steps"] == sorted(tail["steps"]) and tail["loss"] is not None
    ck = torch.load(run / "final.ckpt", map_location="cpu", weights_only=True)
    assert ck["global_step"] == 5 and "optimizer_states" not in ck
    assert (run / "config.yaml").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    p = Predictor.from_checkpoint(run / "final.ckpt")
    assert p.meta["model_config"]["future_agent_agent"] is False
    assert 0 < jobs.probe_step_time(cfg, steps=2) < 30  # --budget-minutes: seconds per step of this model
    again = jobs.train_job(cfg, budget, run)  # finished (train.json): reused, fit is not called again
    assert again["training_reused"] and again["steps"] == 5 and again["wall_s"] == info["wall_s"]
    (run / "train.json").unlink()  # killed between the end of fit and train.json: fit resumes at the budget's end
    again = jobs.train_job(cfg, budget, run)
    assert again["resumed"] and again["steps"] == 5 and not again.get("training_reused")
    after = torch.load(run / "final.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    assert after.keys() == ck["state_dict"].keys() and all(torch.equal(after[k], ck["state_dict"][k]) for k in after)


def test_a_job_with_ema_weights_evaluates_the_average(abl, tmp_path):
    """--set trainer.ema_decay=...: the final weights are the averaged ones that fit checkpoints."""
    from test_train import TINY_MODEL, make_cache

    from fimp.predict import Predictor
    from fimp.train.config import load_config

    train = make_cache(tmp_path / "train", shards=1)
    base = load_config(None, [f"data.train={train}", "data.batch_size=2", "trainer.threads=1", "trainer.ema_decay=0.5",
                              *TINY_MODEL])
    run = tmp_path / "runs" / "fimp-s0"
    info = jobs.train_job(jobs.job_config(base, "fimp", 0, run, 3), {"mode": "steps", "steps": 3, "accelerator": "cpu"}, run)
    assert info["steps"] == 3
    last = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    final = torch.load(run / "final.ckpt", map_location="cpu", weights_only=True)
    assert "current_model_state" in last and "current_model_state" not in final and "averaging_state" not in final
    assert all(torch.equal(final["state_dict"][k], last["state_dict"][k]) for k in last["state_dict"])
    assert any(not torch.equal(last["state_dict"][k], last["current_model_state"][k]) for k in last["state_dict"])
    Predictor.from_checkpoint(run / "final.ckpt")


def test_round1_results_stay_readable(abl, tmp_path):
    """Round 1 (200 steps, another recipe, results without a data fingerprint) rebuilds from its files."""
    import shutil

    src = ROOT / "benchmarks" / "results" / "ablations-round1"
    out = tmp_path / "out"
    (out / "ablations").mkdir(parents=True)
    shutil.copy(src / "ablations.json", out / "ablations.json")
    for f in src.glob("*.json"):
        if f.name != "ablations.json":
            shutil.copy(f, out / "ablations" / f.name)
    old = json.loads((src / "ablations.json").read_text())
    assert cli.main(["--tables", "all", "--seeds", "3", "--only-report", "--out", str(out), "--docs", str(tmp_path / "r.md"),
                     "--data", str(tmp_path / "sim-bench")]) == 0
    new = json.loads((out / "ablations.json").read_text())
    assert new["per_seed"] == old["per_seed"] and new["budget"]["steps"] == 200
    # made before the driver recorded its weights: reported as the saved weights without a selection
    assert new["variants"]["fimp"]["weights"] == report.LEGACY_WEIGHTS
    assert new["weights"]["fimp"]["0"] == {"evaluated": "saved", "mode": None, "ema_decay": None, "selection": None}
    assert f"| {report.LEGACY_WEIGHTS} |" in (tmp_path / "r.md").read_text()
    assert new["headline"]["minFDE_6"]["reduction"] == pytest.approx(old["headline"]["minFDE_6"]["reduction"])
    assert "## Headline: full FIMP vs no future interaction" in (tmp_path / "r.md").read_text()


# ------------------------------------------------------------------------------ --weights (issue 15, round 2)
EMA = "trainer.ema_decay=0.999"


def test_weights_option_resolves_against_the_recipe(abl, tmp_path):
    from fimp.pretrained import WEIGHT_CHOICES

    assert set(cli.WEIGHTS) == {*WEIGHT_CHOICES, "select"}
    base = jobs.base_config(abl_config(), tmp_path / "d")
    ema = jobs.base_config(abl_config(), tmp_path / "d", [EMA])

    def budget(cfg, *argv):
        return jobs.make_budget(cli.parse_args(["--data", str(tmp_path / "d"), *argv]), cfg, data_sha="x")

    plain = budget(base)  # no EMA in the recipe: the saved weights are the only ones
    assert plain["weights"] == "saved" and plain["select"] is None and plain["ema_decay"] is None
    assert budget(base, "--weights", "select")["weights"] == "saved"
    sel = budget(ema)  # with an EMA: select by default, on the first 1000 val scenes
    assert sel["weights"] == "select" and sel["ema_decay"] == 0.999
    assert sel["select"] == {"split": "val", "scenes": 1000, "metric": "brierFDE_6"}
    assert budget(ema, "--select-scenes", "50")["select"]["scenes"] == 50
    assert budget(ema, "--weights", "raw")["weights"] == "raw" and budget(ema, "--weights", "saved")["select"] is None
    with pytest.raises(common.AblationError, match="--weights raw needs a recipe with trainer.ema_decay"):
        budget(base, "--weights", "raw")
    # a budget recorded before --weights evaluated the saved weights: the same key as a recipe without EMA
    old = {k: v for k, v in plain.items() if k not in ("weights", "select", "ema_decay")}
    assert jobs.budget_key(old) == jobs.budget_key(plain) and jobs.budget_key(sel) != jobs.budget_key(plain)
    assert jobs.budget_key(budget(ema, "--weights", "saved")) != jobs.budget_key(sel)
    with pytest.raises(SystemExit):
        cli.parse_args(["--select-scenes", "0"])
    cmd = jobs.job_command(cli.parse_args(["--weights", "raw", "--select-scenes", "50"]), "fimp", 0)
    assert cmd[cmd.index("--weights") + 1] == "raw" and cmd[cmd.index("--select-scenes") + 1] == "50"
    assert "--weights" not in jobs.job_command(cli.parse_args([]), "fimp", 0)  # resolved by the job from the recipe


def _tiny_data(root: Path, val: bool = True) -> Path:
    from test_train import make_cache

    make_cache(root / "train", shards=1)
    make_cache(root / "test", shards=1, base_seed=900, prefix="t")
    if val:
        make_cache(root / "val", shards=2, base_seed=500, prefix="v")
    return root


def _tiny_args(tmp_path, data: Path, *extra: str) -> argparse.Namespace:
    from test_train import TINY_MODEL

    sets = [*TINY_MODEL, "data.batch_size=2", "trainer.log_every_n_steps=1", "trainer.checkpoint_every_n_steps=2"]
    argv = ["--data", str(data), "--out", str(tmp_path / "out"), "--budget-steps", "3", "--no-pin", "--no-progress"]
    return cli.parse_args(argv + [x for kv in sets for x in ("--set", kv)] + list(extra))


def test_weights_raw_or_select_that_cannot_run_fail_before_any_job(abl, tmp_path, capsys):
    data = _tiny_data(tmp_path / "d", val=False)
    out = tmp_path / "out"
    common_argv = ["--data", str(data), "--out", str(out), "--no-pin", "--budget-steps", "3", "--seeds", "1"]
    assert cli.main([*common_argv, "--weights", "raw"]) == 2
    assert "--weights raw needs a recipe with trainer.ema_decay" in capsys.readouterr().err
    assert cli.main([*common_argv, "--set", EMA]) == 2  # select by default: the data has no val split
    assert "chooses on the val split" in capsys.readouterr().err
    assert not (out / "ablations" / "logs").exists() and not (out / "ablations" / "runs").exists()  # no job started


def test_select_weights_takes_the_lower_val_brier(abl, tmp_path, monkeypatch):
    """The choice on hand-set val metrics: the lower brierFDE_6 wins, a tie keeps the saved weights."""
    val = {}

    def fake(ckpt, data, limit, device="cpu"):
        return {"models": {"fimp": {**_metrics(1.0, 0.1), "minFDE_1": 2.0, "brierFDE_6": val[Path(ckpt).name]}},
                "num_scenes": limit}

    monkeypatch.setattr(jobs, "evaluate_checkpoint", fake)
    cands = {"saved": tmp_path / "s.ckpt", "raw": tmp_path / "r.ckpt"}
    for i, (s, r, chosen) in enumerate([(2.0, 1.5, "raw"), (1.2, 1.5, "saved"), (1.5, 1.5, "saved")]):
        val.update({"s.ckpt": s, "r.ckpt": r})
        sel = jobs.select_weights(cands, tmp_path / "val", 7, "cpu", tmp_path / f"sel{i}.json", {"k": i})
        assert sel["chosen"] == chosen and sel["scenes"] == 7 and sel["metric"] == "brierFDE_6"
        assert sel["candidates"]["saved"]["brierFDE_6"] == s and sel["candidates"]["raw"]["brierFDE_6"] == r
    val.update({"s.ckpt": float("nan")})
    with pytest.raises(common.AblationError, match="no finite brierFDE_6"):
        jobs.select_weights(cands, tmp_path / "val", 7, "cpu", tmp_path / "nan.json", {"k": 9})


def _spy(monkeypatch) -> list[tuple[str, str, int | None]]:
    calls: list[tuple[str, str, int | None]] = []
    real = jobs.evaluate_checkpoint

    def spy(ckpt, data, limit, device="cpu"):
        calls.append((Path(ckpt).name, Path(data).name, limit))
        return real(ckpt, data, limit, device)

    monkeypatch.setattr(jobs, "evaluate_checkpoint", spy)
    return calls


def _state(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def test_a_job_with_ema_selects_its_weights_on_val(abl, tmp_path, monkeypatch):
    """--weights select (the default with an EMA): both final weight sets on the first N val scenes,
    the lower brierFDE_6 is the only one evaluated on test; a job killed after training does not retrain."""
    import fimp.train.runner
    from fimp.predict import Predictor

    data = _tiny_data(tmp_path / "d")
    args = _tiny_args(tmp_path, data, "--set", "trainer.ema_decay=0.5", "--select-scenes", "5")
    calls = _spy(monkeypatch)
    res = jobs.run_job("fimp", 0, args)
    run = common.Paths(args.out).run_dir("fimp", 0)
    w = res["weights"]
    assert w["mode"] == "select" and w["ema_decay"] == 0.5 and res["budget"]["weights"] == "select"
    sel = w["selection"]
    assert sel["split"] == "val" and sel["scenes"] == 5 and sel["requested_scenes"] == 5
    vals = sel["candidates"]
    assert set(vals) == {"saved", "raw"} and all({"minFDE_6", "minFDE_1", "brierFDE_6", "overlap_rate"} <= set(m)
                                                  for m in vals.values())
    assert vals["saved"] != vals["raw"]  # EMA 0.5 after 3 steps: two different models
    assert w["evaluated"] == sel["chosen"] == min(vals, key=lambda k: vals[k]["brierFDE_6"])
    # both candidates on the val subset, then only the chosen weights (copied to final.ckpt) on test
    assert calls == [("final-saved.ckpt", "val", 5), ("final-raw.ckpt", "val", 5), ("final.ckpt", "test", None)]
    final, chosen = _state(run / "final.ckpt"), _state(run / f"final-{w['evaluated']}.ckpt")
    assert all(torch.equal(final[k], chosen[k]) for k in chosen)
    direct = jobs.evaluate_checkpoint(run / f"final-{w['evaluated']}.ckpt", data / "test", None)
    assert res["metrics"] == common.clean(direct["models"]["fimp"])
    last = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    raw = _state(run / "final-raw.ckpt")
    assert all(torch.equal(raw[k], last["current_model_state"][k]) for k in raw)
    assert Predictor.from_checkpoint(run / "final.ckpt").meta["weights"] == w["evaluated"]

    # the evaluation was killed (no result file), and the candidates swapped: no training, the other choice
    paths = common.Paths(args.out)
    paths.result("fimp", 0).unlink()
    (run / "selection.json").unlink()
    (run / "final-saved.ckpt").rename(run / "tmp.ckpt")
    (run / "final-raw.ckpt").rename(run / "final-saved.ckpt")
    (run / "tmp.ckpt").rename(run / "final-raw.ckpt")

    def no_fit(*a, **k):
        raise AssertionError("a finished training must not run again")

    monkeypatch.setattr(fimp.train.runner, "fit", no_fit)
    calls.clear()
    again = jobs.run_job("fimp", 0, args)
    other = {"saved": "raw", "raw": "saved"}
    assert again["train"]["training_reused"] and again["train"]["wall_s"] == res["train"]["wall_s"]
    sel2 = again["weights"]["selection"]
    assert sel2["candidates"] == {"saved": vals["raw"], "raw": vals["saved"]}
    assert again["weights"]["evaluated"] == other[w["evaluated"]]
    assert again["metrics"] == res["metrics"]  # the same network, now under the other name
    assert len(calls) == 3 and calls[-1] == ("final.ckpt", "test", None)
    # killed during the test evaluation: the selection is not made again
    paths.result("fimp", 0).unlink()
    calls.clear()
    assert jobs.run_job("fimp", 0, args)["weights"] == again["weights"] and calls == [("final.ckpt", "test", None)]


def test_a_job_without_ema_evaluates_its_saved_weights(abl, tmp_path, monkeypatch):
    data = _tiny_data(tmp_path / "d", val=False)  # no val split needed: there is nothing to select
    args = _tiny_args(tmp_path, data)
    calls = _spy(monkeypatch)
    res = jobs.run_job("no_future_interaction", 0, args)
    assert res["weights"] == {"evaluated": "saved", "mode": "saved", "ema_decay": None, "selection": None}
    assert res["budget"]["weights"] == "saved" and res["budget"]["select"] is None
    assert calls == [("final.ckpt", "test", None)]
    run = common.Paths(args.out).run_dir("no_future_interaction", 0)
    assert not list(run.glob("final-*.ckpt")) and res["train"]["candidates"] == {"saved": "final.ckpt"}


def test_report_states_the_weights_of_each_row(abl, tmp_path):
    args = _tiny_args(tmp_path, tmp_path / "d", "--set", EMA, "--select-scenes", "20")
    paths = common.Paths(args.out)
    old = jobs.make_budget(_args(tmp_path), jobs.base_config(abl_config(), tmp_path / "d"))
    _write_result(abl, paths, "no_future_interaction", 0, old, 1.4, 0.2)  # an old file: no "weights"
    s = report.aggregate(["no_future_interaction"], [0], paths, old, None, {})
    assert s["variants"]["no_future_interaction"]["weights"] == report.LEGACY_WEIGHTS
    md = report.render_markdown({**s, "code": "c"}, None, [])
    assert f"`no_future_interaction` (1) | {report.LEGACY_WEIGHTS} |" in md and "Weight selection on val" not in md

    budget = jobs.make_budget(args, jobs.base_config(args.config, args.data, args.set), data_sha="x")
    val = {"saved": {"minFDE_6": 2.7, "minFDE_1": 9.0, "brierFDE_6": 3.4, "overlap_rate": 0.23},
           "raw": {"minFDE_6": 2.4, "minFDE_1": 8.0, "brierFDE_6": 3.1, "overlap_rate": 0.30}}
    for seed, chosen in ((0, "raw"), (1, "saved")):
        _write_result(abl, paths, "fimp", seed, budget, 1.0, 0.1)
        r = json.loads(paths.result("fimp", seed).read_text())
        r["weights"] = {"evaluated": chosen, "mode": "select", "ema_decay": 0.999,
                        "selection": {"split": "val", "scenes": 20, "metric": "brierFDE_6", "chosen": chosen, "candidates": val}}
        paths.result("fimp", seed).write_text(json.dumps(r))
    s = report.aggregate(["fimp"], [0, 1], paths, budget, None, {})
    label = s["variants"]["fimp"]["weights"]
    assert label == "val-selected: raw (seed 0); val-selected: EMA (seed 1)"
    assert s["weights"]["fimp"]["1"]["selection"]["candidates"] == val
    md = report.render_markdown({**s, "code": "c"}, None, [])
    assert f"`fimp` (2) | {label} |" in md and "first 20 val scenes" in md
    assert "| `fimp` s0 | 20 | 3.400 / 3.100 | 2.700 / 2.400 | 9.000 / 8.000 | 0.230 / 0.300 | raw |" in md
