"""The shipped-checkpoint registry: names wherever a checkpoint is accepted, errors, package data."""

from __future__ import annotations

import fnmatch
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train import make_cache

from fimp import pretrained
from fimp.cli import main
from fimp.predict import CheckpointError, Predictor

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def train_ckpt(tmp_path_factory) -> tuple[Path, Path]:
    """A (random-weight) training checkpoint with optimizer state, and a cache to run it on."""
    from fimp.model import FIMPConfig
    from fimp.train.module import FimpLightningModule

    root = tmp_path_factory.mktemp("pre")
    cache = make_cache(root / "c", shards=1, per_shard=3)
    cfg = FIMPConfig.preset("small", hidden=16, heads=2, encoder_layers=1, history_agent_layers=1,
                            future_agent_layers=1, temporal_layers=1, top_k=3).to_dict()
    torch.manual_seed(0)
    module = FimpLightningModule(cfg)
    opt = torch.optim.AdamW(module.parameters())
    for p in module.parameters():  # non-empty optimizer state, as in a real training checkpoint
        p.grad = torch.ones_like(p)
    opt.step()
    path = root / "best.ckpt"
    torch.save({"fimp": module.checkpoint_meta(), "state_dict": module.state_dict(),
                "optimizer_states": [opt.state_dict()], "global_step": 7}, path)
    return path, cache


@pytest.fixture
def zoo(tmp_path, monkeypatch, train_ckpt) -> Path:
    """A registry folder with ``ethucy-eth`` shipped, selected through FIMP_PRETRAINED_DIR."""
    monkeypatch.setenv("FIMP_PRETRAINED_DIR", str(tmp_path / "zoo"))
    pretrained.register("ethucy-eth", train_ckpt[0], {"data": "eth fold", "steps": 7, "cpu_hours": 0.01,
                                                      "metrics": {"ADE": 1.0}})
    return tmp_path / "zoo"


def test_register_strips_training_state_and_records_metadata(zoo, train_ckpt):
    entry = pretrained.info("ethucy-eth")
    assert entry["steps"] == 7 and entry["metrics"] == {"ADE": 1.0} and entry["file"] == "ethucy-eth.ckpt"
    shipped = torch.load(zoo / "ethucy-eth.ckpt", weights_only=True)
    assert set(shipped) == {"fimp", "state_dict"} and shipped["fimp"]["pretrained"]["name"] == "ethucy-eth"
    assert entry["size_bytes"] == (zoo / "ethucy-eth.ckpt").stat().st_size
    assert entry["size_bytes"] < train_ckpt[0].stat().st_size / 2  # optimizer moments dropped
    assert pretrained.available() == ["ethucy-eth"]


def test_name_and_path_load_the_same_model(zoo, train_ckpt):
    from fimp.data.cache import SceneCache

    scene = SceneCache(train_ckpt[1])[0]
    by_path = Predictor.from_checkpoint(train_ckpt[0]).predict(scene)
    by_name = Predictor.from_pretrained("ethucy-eth").predict(scene)
    by_ckpt_arg = Predictor.from_checkpoint("ethucy-eth").predict(scene)
    np.testing.assert_array_equal(by_path.trajectories, by_name.trajectories)
    np.testing.assert_array_equal(by_name.trajectories, by_ckpt_arg.trajectories)


def test_unknown_and_unshipped_names_list_the_available_ones(zoo):
    with pytest.raises(CheckpointError, match=r"unknown pretrained model 'nope'.*available: ethucy-eth"):
        Predictor.from_pretrained("nope")
    with pytest.raises(CheckpointError, match=r"'sim-av2' is not shipped.*available: ethucy-eth"):
        Predictor.from_checkpoint("sim-av2")
    # a path-like argument is never taken for a name
    with pytest.raises(CheckpointError, match=r"checkpoint missing/ethucy-eth does not exist"):
        Predictor.from_checkpoint("missing/ethucy-eth")


def test_a_damaged_file_fails_its_checksum(zoo):
    (zoo / "ethucy-eth.ckpt").write_bytes(b"version https://git-lfs.github.com/spec/v1\noid sha256:0\n")
    with pytest.raises(CheckpointError, match="Git LFS pointer"):
        Predictor.from_pretrained("ethucy-eth")
    assert pretrained.available() == ["ethucy-eth"]  # present, so listed; loading says what is wrong


def test_an_oversized_export_is_refused(zoo, train_ckpt, monkeypatch):
    monkeypatch.setattr(pretrained, "MAX_CHECKPOINT_BYTES", 1000)
    with pytest.raises(pretrained.PretrainedError, match="more than the 1000 allowed"):
        pretrained.register("ethucy-hotel", train_ckpt[0])
    assert not (zoo / "ethucy-hotel.ckpt").exists() and pretrained.available() == ["ethucy-eth"]


def test_cli_accepts_names(zoo, train_ckpt, tmp_path, capsys):
    assert main(["eval", "--ckpt", "ethucy-eth", "--data", str(train_ckpt[1]), "--json", str(tmp_path / "m.json")]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["checkpoint"] == "ethucy-eth"
    assert main(["predict", "--ckpt", "ethucy-eth", "--data", str(train_ckpt[1]), "--out", str(tmp_path / "p.parquet")]) == 0
    capsys.readouterr()
    assert main(["eval", "--ckpt", "sim-av1", "--data", str(train_ckpt[1])]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "available: ethucy-eth" in err
    assert main(["pretrained", "list", "--json", str(tmp_path / "l.json")]) == 0
    assert list(json.loads((tmp_path / "l.json").read_text())) == ["ethucy-eth"]
    assert "not shipped yet: sim-av1" in capsys.readouterr().out


def test_shipped_registry_is_consistent_and_packaged():
    """Every shipped file is listed with its checksum, small, and matched by pyproject's package-data."""
    root = REPO / "src" / "fimp" / "checkpoints"
    reg = pretrained.load_registry(root)
    globs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["fimp"]
    files = sorted(p.name for p in root.iterdir() if not p.name.startswith("."))
    assert "registry.json" in files
    for name in files:
        assert any(fnmatch.fnmatch(f"checkpoints/{name}", g) for g in globs), f"{name} is not package data"
    listed = {e["file"] for e in reg["models"].values()}
    assert listed == {f for f in files if f.endswith(".ckpt")}, "registry and checkpoint files disagree"
    for name, e in reg["models"].items():
        assert name in pretrained.KNOWN_NAMES
        assert e["size_bytes"] <= pretrained.MAX_CHECKPOINT_BYTES
        assert pretrained.path(name, root) == root / e["file"]  # checksum matches


def test_raw_or_averaged_weights_of_an_ema_checkpoint(train_ckpt, tmp_path, capsys):
    """With trainer.ema_decay the saved state_dict is the average; --weights raw exports the step's own weights."""
    ckpt = torch.load(train_ckpt[0], weights_only=False)
    raw = {k: v + 1.0 if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()}
    ema_path = tmp_path / "ema.ckpt"
    torch.save({**ckpt, "current_model_state": raw, "averaging_state": {}}, ema_path)

    saved = torch.load(pretrained.export_checkpoint(ema_path, tmp_path / "saved.ckpt"), weights_only=True)
    assert main(["pretrained", "export", "--ckpt", str(ema_path), "--out", str(tmp_path / "raw.ckpt"),
                 "--weights", "raw"]) == 0
    rawfile = torch.load(tmp_path / "raw.ckpt", weights_only=True)
    assert saved["fimp"]["weights"] == "saved" and rawfile["fimp"]["weights"] == "raw"
    key = next(k for k, v in raw.items() if k.startswith("model.") and v.is_floating_point())
    torch.testing.assert_close(saved["state_dict"][key], ckpt["state_dict"][key])
    torch.testing.assert_close(rawfile["state_dict"][key], raw[key])
    assert set(rawfile["state_dict"]) == {k for k in raw if k.startswith("model.")}
    # the two exports load as models and differ in function
    from fimp.data.cache import SceneCache

    scene = SceneCache(train_ckpt[1])[0]
    a = Predictor.from_checkpoint(tmp_path / "saved.ckpt").predict(scene).trajectories
    b = Predictor.from_checkpoint(tmp_path / "raw.ckpt").predict(scene).trajectories
    assert not np.allclose(a, b)

    # a checkpoint without weight averaging has no raw weights: one clear line, no file written
    capsys.readouterr()
    assert main(["pretrained", "export", "--ckpt", str(train_ckpt[0]), "--out", str(tmp_path / "x.ckpt"),
                 "--weights", "raw"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not trained with trainer.ema_decay" in err
    assert not (tmp_path / "x.ckpt").exists()
    with pytest.raises(pretrained.PretrainedError, match="weights must be one of saved, raw"):
        pretrained.export_checkpoint(ema_path, tmp_path / "y.ckpt", weights="average")


def test_register_raw_weights(zoo, train_ckpt, tmp_path):
    ckpt = torch.load(train_ckpt[0], weights_only=False)
    raw = {k: torch.zeros_like(v) if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()}
    ema_path = tmp_path / "ema.ckpt"
    torch.save({**ckpt, "current_model_state": raw, "averaging_state": {}}, ema_path)
    assert main(["pretrained", "add", "ethucy-hotel", "--ckpt", str(ema_path), "--weights", "raw"]) == 0
    shipped = torch.load(zoo / "ethucy-hotel.ckpt", weights_only=True)
    assert shipped["fimp"]["weights"] == "raw"
    assert all(float(v.abs().sum()) == 0.0 for v in shipped["state_dict"].values() if v.is_floating_point())
