"""benchmarks/ethucy.py end to end on a tiny synthetic ETH/UCY-format fold: prepare, train with the
runner, evaluate once, resume without retraining, ethucy.json layout, docs, shipping by name."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import ethucy  # noqa: E402

TINY = """
seed: 0
model: {preset: small, hidden: 16, heads: 2, dropout: 0.0, num_modes: 20, num_zones: 3, top_k: 3, encoder_layers: 1,
        history_agent_layers: 1, future_agent_layers: 1, temporal_layers: 1, loc_parametrization: delta,
        history_agent_lane: false, future_agent_lane: false}
data: {batch_size: 2, limit_val_scenes: 4}
optim: {lr: 1.0e-3}
trainer: {max_epochs: 1, accelerator: cpu, threads: 1, checkpoint_every_n_steps: 1, monitor: val/all_minFDE_20,
          log_every_n_steps: 1, progress_bar: false}
"""


def _write_split(path: Path, seed: int) -> None:
    """24 frames of 5 pedestrians walking straight (rows: frame, id, x, y; 10 frames apart)."""
    rng = np.random.default_rng(seed)
    rows = []
    for pid in range(5):
        p0, v = rng.uniform(-5, 5, 2), rng.normal(0, 0.5, 2)
        for f in range(24):
            x, y = p0 + v * f
            rows.append(f"{10 * f}\t{pid + 1}\t{x:.3f}\t{y:.3f}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("ethb")
    for i, split in enumerate(("train", "val", "test")):
        _write_split(root / "raw" / "eth" / split / "scene.txt", i)
    cfg = root / "tiny.yaml"
    cfg.write_text(TINY)
    args = ["--folds", "eth", "--seeds", "1", "--steps", "3", "--max-minutes", "5", "--workers", "1", "--config", str(cfg),
            "--raw", str(root / "raw"), "--data", str(root / "data"), "--out", str(root / "out"), "--docs", str(root / "r.md")]
    assert ethucy.main(args) == 0
    return root, args


def test_result_layout_and_docs(bench):
    root, _ = bench
    s = json.loads((root / "out" / "ethucy.json").read_text())
    e = s["folds"]["eth"]
    assert set(e) >= {"fimp", "constant_velocity", "constant_velocity_sampled", "num_scored"}
    for model in ("fimp", "constant_velocity"):
        assert set(e[model]) >= {"ADE", "FDE", "collision_rate"} and e[model]["FDE"] > 0
    # straight walkers: constant velocity is exact
    assert e["constant_velocity"]["FDE"] < 0.02  # exact up to the 1 mm rounding of the files
    assert s["steps_done"] == {"eth/fimp/s0": 3} and s["cpu_hours"]["total"] > 0
    assert s["avg"]["fimp"]["num_folds"] == 1 and s["latency_ms"]["eth"]["median"] > 0
    job = json.loads((root / "out" / "ethucy" / "eth-fimp-s0.json").read_text())
    assert job["train"]["model_config"]["num_modes"] == 20 and not job["train"]["model_config"]["history_agent_lane"]
    md = (root / "r.md").read_text()
    assert ethucy.BEGIN in md and "Trajectron++ (ECCV'20) (published)" in md and "**FIMP (this repo)**" in md
    assert "not measured on all five folds" in md


def test_rerun_does_not_retrain_or_retest(bench, monkeypatch):
    root, args = bench
    monkeypatch.setattr(ethucy, "_run_pool", lambda jobs, a: jobs and pytest.fail(f"reran {jobs}") or [])
    before = (root / "out" / "ethucy" / "eth-fimp-s0.json").read_text()
    assert ethucy.main(args) == 0
    assert (root / "out" / "ethucy" / "eth-fimp-s0.json").read_text() == before


def test_other_budget_is_refused(bench, capsys):
    root, args = bench
    other = [a if a != "3" else "4" for a in args]
    assert ethucy.main([*other, "--report-only"]) == 2
    assert "was made with budget" in capsys.readouterr().err


def test_ship_registers_the_fold_model(bench, tmp_path, monkeypatch):
    from fimp import pretrained
    from fimp.predict import Predictor

    root, args = bench
    monkeypatch.setenv("FIMP_PRETRAINED_DIR", str(tmp_path / "zoo"))
    assert ethucy.main([*args, "--report-only", "--ship"]) == 0
    entry = pretrained.info("ethucy-eth")
    assert entry["steps"] == 3 and entry["metrics"]["FDE_best_of_20"] > 0 and entry["data"]["fold"] == "eth"
    assert Predictor.from_pretrained("ethucy-eth").meta["model_config"]["num_modes"] == 20


def test_collision_variant_trains_and_ships_by_choice(bench, tmp_path, monkeypatch):
    """The collision-aware recipe runs through the runner (its penalty is logged) and --ship-variant
    registers it instead of the paper's loss."""
    from fimp import pretrained
    from fimp.predict import Predictor

    root, args = bench
    assert ethucy.main([*args, "--variants", "fimp_collision"]) == 0
    res = json.loads((root / "out" / "ethucy" / "eth-fimp_collision-s0.json").read_text())
    assert res["train"]["model_config"]["collision_weight"] == ethucy.COLLISION_WEIGHT
    logs = list((root / "out" / "ethucy" / "runs" / "eth-fimp_collision-s0").rglob("metrics.csv"))
    assert logs and "train/col" in logs[0].read_text().splitlines()[0]
    monkeypatch.setenv("FIMP_PRETRAINED_DIR", str(tmp_path / "zoo"))
    assert ethucy.main([*args, "--report-only", "--ship", "--ship-variant", "fimp_collision"]) == 0
    entry = pretrained.info("ethucy-eth")
    assert entry["variant"] == "fimp_collision" and "--ship-variant fimp_collision" in entry["command"]
    assert Predictor.from_pretrained("ethucy-eth").meta["model_config"]["collision_weight"] == ethucy.COLLISION_WEIGHT


def test_goal_check_by_hand():
    folds = {f: {"fimp": {"ADE": 0.2, "FDE": 0.4, "collision_rate": 0.01, "collision_rate_std": 0.001, "num_seeds": 2},
                 "no_future_interaction": {"ADE": 0.2, "FDE": 0.4, "collision_rate": 0.02, "collision_rate_std": 0.001, "num_seeds": 2},
                 "constant_velocity": {"FDE": 0.5 if f == "eth" else 1.0}} for f in ethucy.FOLDS}
    g = ethucy.goals(folds, {"fimp": {"ADE": 0.2, "FDE": 0.4, "num_folds": 5}})
    assert g["avg_ade_fde_le_0.25_0.45"] is True
    assert g["fde_reduction_vs_cv"]["eth"] == pytest.approx(0.2) and g["every_fold_30pct_below_cv"] is False
    assert all(v["beyond_spread"] for v in g["collision_below_no_future_interaction"].values())


def _row(rates: list[float], ade: float = 0.2, fde: float = 0.4) -> dict:
    """A fold entry of one model as aggregate() writes it, from per-seed collision rates."""
    per = {str(i): {"ADE": ade + 0.001 * i, "FDE": fde, "collision_rate": r} for i, r in enumerate(rates)}
    m, s = ethucy._mean_std(rates)
    return {"ADE": ade + 0.0005 * (len(rates) - 1), "FDE": fde, "collision_rate": m, "ADE_std": 0.001, "FDE_std": 0.0,
            "collision_rate_std": s, "num_seeds": len(rates), "per_seed": per}


def _summary(fimp: dict[str, list[float]], nofut: dict[str, list[float]]) -> dict:
    folds = {f: {"fimp": _row(fimp[f]), "no_future_interaction": _row(nofut[f]), "num_scored": 100,
                 "constant_velocity": {"FDE": 1.0, "gt_collision_rate": 0.0}} for f in ethucy.FOLDS}
    avg = {}
    for model in ("fimp", "no_future_interaction"):
        have = list(ethucy.FOLDS)
        avg[model] = {k: sum(folds[f][model][k] for f in have) / 5 for k in ethucy.METRICS}
        avg[model].update({"num_folds": 5, "folds": have, **ethucy.seed_spread(folds, model, have)})
    return {"folds": folds, "avg": avg, "comparison": ethucy.compare(folds, avg)}


def test_seed_spread_of_the_fold_average():
    folds = {f: {"fimp": _row([0.1, 0.3] if f == "eth" else [0.1, 0.1])} for f in ethucy.FOLDS}
    folds["hotel"]["fimp"]["per_seed"]["2"] = {"ADE": 0.2, "FDE": 0.4, "collision_rate": 0.9}  # seed 2 only on hotel
    s = ethucy.seed_spread(folds, "fimp", list(ethucy.FOLDS))
    assert s["num_seeds"] == 2 and set(s["per_seed"]) == {"0", "1"}  # seed 2 is not on every fold
    assert s["per_seed"]["0"]["collision_rate"] == pytest.approx(0.1)
    assert s["per_seed"]["1"]["collision_rate"] == pytest.approx(0.14)
    assert s["collision_rate_std"] == pytest.approx(0.04 / 2 ** 0.5)
    one = {f: {"fimp": _row([0.1])} for f in ethucy.FOLDS}
    assert ethucy.seed_spread(one, "fimp", list(ethucy.FOLDS))["collision_rate_std"] is None


def test_collision_goal_met_only_beyond_the_spread():
    lo, hi = [0.050, 0.052], [0.080, 0.082]
    s = _summary({f: lo for f in ethucy.FOLDS}, {f: hi for f in ethucy.FOLDS})
    c = s["comparison"]["no_future_interaction"]
    assert c["avg"]["collision_rate"]["gap"] == pytest.approx(0.03) and c["avg"]["collision_rate"]["beyond_spread"]
    assert c["fimp_lower_on"]["collision_rate"] == 5 and c["fimp_lower_beyond_spread_on"]["collision_rate"] == 5
    g = ethucy.goals(s["folds"], s["avg"])
    assert g["collision_goal"]["met"] is True
    assert ethucy.verdicts(s)[0].startswith("**Yes, future interaction helps here**")
    # same means, but one seed of FIMP far off: the gap is inside the spread
    s = _summary({f: [0.02, 0.08] for f in ethucy.FOLDS}, {f: [0.07, 0.07] for f in ethucy.FOLDS})
    assert ethucy.goals(s["folds"], s["avg"])["collision_goal"]["met"] is False
    assert ethucy.verdicts(s)[0].startswith("**No measurable help from future interaction here**")
    # FIMP collides more often, beyond the spread
    s = _summary({f: hi for f in ethucy.FOLDS}, {f: lo for f in ethucy.FOLDS})
    g = ethucy.goals(s["folds"], s["avg"])
    assert g["collision_goal"]["met"] is False and g["collision_goal"]["avg_gap"] == pytest.approx(-0.03)
    assert ethucy.verdicts(s)[0].startswith("**No, future interaction does not help here**")


def test_comparison_needs_two_seeds_and_renders():
    s = _summary({f: [0.05] for f in ethucy.FOLDS}, {f: [0.08, 0.08] for f in ethucy.FOLDS})
    assert s["comparison"] == {} and "collision_goal" not in ethucy.goals(s["folds"], s["avg"])
    assert "Not measured" in "\n".join(ethucy.render_comparison(s))
    s = _summary({f: [0.050, 0.052] for f in ethucy.FOLDS}, {f: [0.080, 0.082] for f in ethucy.FOLDS})
    md = "\n".join(ethucy.render_comparison(s))
    assert "| ETH | 100 | 5.0%, 5.2% | 8.0%, 8.2% | +3.0 (beyond ±0.3) |" in md
    assert "| AVG | 500 in all |" in md


def test_collision_variants_are_compared_with_fimp_collision():
    """The collision-aware pair is judged against itself: no_future_interaction_collision minus fimp_collision,
    whatever the plain pair says; the goal is reported for both losses."""
    s = _summary({f: [0.080, 0.082] for f in ethucy.FOLDS}, {f: [0.080, 0.082] for f in ethucy.FOLDS})
    for f in ethucy.FOLDS:
        s["folds"][f]["fimp_collision"] = _row([0.040, 0.042])
        s["folds"][f]["no_future_interaction_collision"] = _row([0.070, 0.072])
    for model in ("fimp_collision", "no_future_interaction_collision"):
        have = list(ethucy.FOLDS)
        s["avg"][model] = {k: sum(s["folds"][f][model][k] for f in have) / 5 for k in ethucy.METRICS}
        s["avg"][model].update({"num_folds": 5, "folds": have, **ethucy.seed_spread(s["folds"], model, have)})
    s["comparison"] = ethucy.compare(s["folds"], s["avg"])
    cj = s["comparison"]["no_future_interaction_collision"]
    assert cj["reference"] == "fimp_collision"
    assert cj["avg"]["collision_rate"]["gap"] == pytest.approx(0.03)
    assert s["comparison"]["no_future_interaction"]["avg"]["collision_rate"]["gap"] == pytest.approx(0.0)
    g = ethucy.goals(s["folds"], s["avg"])
    assert g["collision_goal"]["met"] is False and g["collision_goal_collision"]["met"] is True
    v = ethucy.verdicts(s)
    assert v[0].startswith("**No measurable help") and v[-1].startswith("**Yes, future interaction helps here**")
    assert "collision-aware training" in v[-1]
    md = "\n".join(ethucy.render_comparison(s))
    assert "(`no_future_interaction_collision`) against `fimp_collision`" in md
    assert "| ETH | 100 | 4.0%, 4.2% | 7.0%, 7.2% | +3.0 (beyond ±0.3) |" in md
