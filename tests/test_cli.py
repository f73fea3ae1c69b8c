"""The ``fimp`` commands end to end on tiny caches, and kill/resume reliability."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from test_train import TINY_MODEL, make_cache, tiny_config

from fimp.cli import main

COMMON = ["--threads", "1", "--accelerator", "cpu", "trainer.progress_bar=false", *TINY_MODEL]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cli")
    return {
        "root": root,
        "train": make_cache(root / "train"),
        "val": make_cache(root / "val", shards=1, base_seed=500, prefix="v"),
        "av1": make_cache(root / "av1", shards=1, per_shard=3, base_seed=900, numeric_ids=True),
    }


@pytest.fixture(scope="module")
def ckpt(data) -> Path:
    out = data["root"] / "run"
    rc = main(["train", "--data", str(data["train"]), "--val-data", str(data["val"]), "--out", str(out),
               "--max-epochs", "2", "--batch-size", "4", "--json", str(out / "summary.json"), *COMMON])
    assert rc == 0
    return out / "checkpoints" / "best.ckpt"


@pytest.mark.parametrize("command", ["train", "eval", "predict", "submit", "viz"])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    expected = {"train": "--resume", "eval": "--markdown", "predict": "--out", "submit": "av2-parquet", "viz": "--interactions"}
    assert expected[command] in text


def test_train_summary_json(ckpt):
    summary = json.loads((ckpt.parents[1] / "summary.json").read_text())
    assert summary["global_step"] == 6 and summary["best_checkpoint"].endswith("best.ckpt")
    assert summary["best_val_minFDE_6"] == pytest.approx(summary["val"]["val/minFDE_6"]) or summary["best_val_minFDE_6"] > 0


def test_eval_json_layout(ckpt, data, tmp_path, capsys):
    js, md = tmp_path / "m.json", tmp_path / "m.md"
    assert main(["eval", "--ckpt", str(ckpt), "--data", str(data["val"]), "--json", str(js), "--markdown", str(md)]) == 0
    result = json.loads(js.read_text())
    assert result["num_scenes"] == 4 and set(result["models"]) == {"fimp", "constant_velocity"}
    keys = ["minADE_6", "minFDE_6", "MR_6", "brierFDE_6", "minADE_1", "minFDE_1", "MR_1", "all_minADE_6",
            "all_minFDE_6", "world_minFDE_6", "overlap_rate"]
    for model in result["models"].values():
        assert all(isinstance(model[k], float) for k in keys), model
        assert model["minFDE_6"] <= model["minFDE_1"] + 1e-9
    cv = result["models"]["constant_velocity"]
    assert cv["minFDE_6"] == pytest.approx(cv["minFDE_1"])  # one trajectory: K = 6 equals K = 1
    assert "| focal minFDE (K=6) [m] |" in md.read_text() and "constant_velocity" in capsys.readouterr().out
    # --limit evaluates fewer scenes
    assert main(["eval", "--ckpt", str(ckpt), "--data", str(data["val"]), "--limit", "2", "--json", str(js)]) == 0
    assert json.loads(js.read_text())["num_scenes"] == 2 and json.loads(js.read_text())["subset"] == "first"
    # --spread takes them evenly spaced: scenes 0 and 2 of 4, the same figures as a cache of just those two
    from fimp.data.cache import CacheWriter, SceneCache
    from fimp.evaluate import evaluate
    from fimp.predict import Predictor

    assert main(["eval", "--ckpt", str(ckpt), "--data", str(data["val"]), "--limit", "2", "--spread", "--json", str(js)]) == 0
    spread = json.loads(js.read_text())
    assert spread["num_scenes"] == 2 and spread["subset"] == "spread"
    src = SceneCache(data["val"])
    w = CacheWriter(tmp_path / "two", src.source, src.num_history, src.num_future)
    w.write("000", [src[0], src[2]])
    w.finalize()
    two = evaluate(Predictor.from_checkpoint(ckpt), tmp_path / "two", progress=False)
    assert [s.scene_id for s in (src[0], src[2])] == ["v-0-0", "v-0-2"]
    for key in ("minFDE_6", "minFDE_1", "all_minFDE_6"):
        assert spread["models"]["fimp"][key] == pytest.approx(two["models"]["fimp"][key], rel=1e-6), key
    assert "subset" not in two
    capsys.readouterr()
    assert main(["eval", "--ckpt", str(ckpt), "--data", str(data["val"]), "--spread"]) == 2
    assert "give --limit N as well" in capsys.readouterr().err


def test_predict_parquet(ckpt, data, tmp_path):
    out = tmp_path / "p.parquet"
    assert main(["predict", "--ckpt", str(ckpt), "--data", str(data["val"]), "--out", str(out)]) == 0
    t = pq.read_table(out).to_pandas()
    assert list(t.columns) == ["scene_id", "track_id", "mode", "step", "x", "y", "probability"]
    assert set(t["scene_id"]) == {f"v-0-{i}" for i in range(4)}
    assert set(t["mode"]) == set(range(6)) and set(t["step"]) == set(range(1, 31))
    per_agent = t[t["step"] == 1].groupby(["scene_id", "track_id"])["probability"].sum()
    np.testing.assert_allclose(per_agent.to_numpy(), 1.0, atol=1e-5)
    assert len(t) == len(per_agent) * 6 * 30


def test_viz_png_and_gif(ckpt, data, tmp_path):
    png, gif = tmp_path / "v.png", tmp_path / "v.gif"
    assert main(["viz", "--ckpt", str(ckpt), "--data", str(data["val"]), "--scene", "v-0-2", "--out", str(png),
                 "--interactions", "--mode", "1", "--zone", "3"]) == 0
    assert png.stat().st_size > 20_000
    assert main(["viz", "--ckpt", str(ckpt), "--data", str(data["val"]), "--gif", str(gif), "--interactions"]) == 0
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 5  # one frame per zone
    assert main(["viz", "--ckpt", str(ckpt), "--data", str(data["val"]), "--scene", "nope"]) == 2
    assert main(["viz", "--ckpt", str(ckpt), "--data", str(data["val"]), "--zone", "9", "--interactions"]) == 2


def test_submit_av1_through_cli(ckpt, data, tmp_path):
    import h5py

    out = tmp_path / "sub.h5"
    assert main(["submit", "--ckpt", str(ckpt), "--data", str(data["av1"]), "--format", "av1-h5", "--out", str(out)]) == 0
    with h5py.File(out) as f:
        rows = f["argoverse_forecasting"][()]
    assert rows.shape == (3 * 6 * 30, 4)
    assert set(rows[:, 0].astype(int)) == {900 + 1000, 901 + 1000, 902 + 1000}
    # av2 needs a 60-step model: refused with a clear message
    assert main(["submit", "--ckpt", str(ckpt), "--data", str(data["av1"]), "--format", "av2-parquet", "--out", str(tmp_path / "x.parquet")]) == 2


def test_user_errors_are_one_line(data, tmp_path, capsys):
    assert main(["eval", "--ckpt", str(tmp_path / "missing.ckpt"), "--data", str(data["val"])]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["train", "--data", str(data["train"]), "--out", str(tmp_path / "r"), "optim.lrr=1"]) == 2
    assert "optim.lrr" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r2")]) == 2
    assert "manifest.json" in capsys.readouterr().err
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["eval", "--ckpt", str(bad), "--data", str(data["val"])]) == 2
    assert "is not a torch checkpoint" in capsys.readouterr().err


def _csv_steps(run: Path) -> dict[str, list[int]]:
    out = {}
    for f in sorted((run / "logs").glob("version_*/metrics.csv")):
        with f.open() as fh:
            out[f.parent.name] = sorted({int(r["step"]) for r in csv.DictReader(fh) if r.get("train/loss_step")})
    return out


def test_sigkill_then_resume_matches_uninterrupted_run(data, tmp_path):
    """Kill `fimp train` with SIGKILL mid-run; `--resume` continues from last.ckpt and ends at the same weights."""
    from fimp.train.runner import fit

    steps = ["trainer.max_epochs=6", "data.batch_size=2", "trainer.checkpoint_every_n_steps=2", "trainer.log_every_n_steps=1"]
    total = 6 * 6  # 12 scenes / batch 2 = 6 steps per epoch
    ref = fit(tiny_config(data["train"], data["val"], tmp_path / "ref", *steps))
    assert ref["global_step"] == total

    run = tmp_path / "killed"
    cmd = [sys.executable, "-m", "fimp", "train", "--data", str(data["train"]), "--val-data", str(data["val"]),
           "--out", str(run), *COMMON, *steps]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    last = run / "checkpoints" / "last.ckpt"
    deadline = time.time() + 120
    try:
        while not last.exists():
            assert proc.poll() is None, "fimp train ended before it could be killed"
            assert time.time() < deadline
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    killed_at = torch.load(last, weights_only=True)["global_step"]
    assert 0 < killed_at < total

    resumed = subprocess.run([sys.executable, "-m", "fimp", "train", "--out", str(run), "--resume", "--json",
                              str(run / "resumed.json")], capture_output=True, text=True, env=env, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    summary = json.loads((run / "resumed.json").read_text())
    assert summary["global_step"] == total
    logged = _csv_steps(run)
    second = logged[max(logged)]  # the resumed run's log starts where the checkpoint stopped
    assert second and min(second) >= killed_at and max(second) == total - 1

    a = torch.load(tmp_path / "ref" / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    b = torch.load(last, weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=f"parameter {k} differs after resume")


def test_demo_runs_end_to_end_on_a_tiny_dataset(data, tmp_path, capsys, monkeypatch):
    """`python -m fimp.demo` with a few seconds of training: metrics.json in the eval layout, plots, reuse;
    with a shipped checkpoint in the registry it is evaluated on the same scenes and draws the plots."""
    from fimp import demo, pretrained

    ds = tmp_path / "ds"
    ds.mkdir()
    for split, src in (("train", data["train"]), ("val", data["val"]), ("test", data["val"])):
        (ds / split).symlink_to(src)
    out = tmp_path / "demo"
    monkeypatch.setenv("FIMP_PRETRAINED_DIR", str(tmp_path / "zoo"))  # an empty registry: no shipped model
    assert demo.main(["--data", str(ds), "--out", str(out), "--minutes", "0.03", "--threads", "1", "--plots", "2"]) == 0
    result = json.loads((out / "metrics.json").read_text())
    assert set(result["models"]) == {"fimp", "constant_velocity"} and result["num_scenes"] == 4
    assert len(list(out.glob("scene-*.png"))) == 2 and (out / "metrics.md").is_file()
    printed = capsys.readouterr().out
    assert "constant velocity" in printed and "no shipped checkpoint 'sim-av1'" in printed
    # ship the demo's own run as "sim-av1": the second run reuses the training and evaluates the shipped one
    evaluated = json.loads((out / "demo_summary.json").read_text())["checkpoint"]
    pretrained.register("sim-av1", evaluated, {"steps": 1}, root=tmp_path / "zoo")
    assert demo.main(["--data", str(ds), "--out", str(out), "--plots", "1", "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    assert "reusing the finished run" in printed and "shipped sim-av1" in printed
    result = json.loads((out / "metrics.json").read_text())
    assert set(result["models"]) == {"fimp", "constant_velocity", "fimp_pretrained"} and result["pretrained"] == "sim-av1"
    # the shipped copy of the evaluated checkpoint gives the same numbers on the same scenes
    for key in ("minFDE_6", "minFDE_1", "overlap_rate"):
        assert result["models"]["fimp_pretrained"][key] == pytest.approx(result["models"]["fimp"][key], abs=1e-6)
    assert demo.main(["--data", str(ds), "--out", str(out), "--plots", "1", "--threads", "1", "--pretrained", "none"]) == 0
    assert "fimp_pretrained" not in json.loads((out / "metrics.json").read_text())["models"]
