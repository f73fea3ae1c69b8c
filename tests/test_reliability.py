"""Bad input and faults give a clear one-line error (or a counted skip), never NaN with exit 0,
a traceback, or a write outside the target (issue 12 items 3-6 and 8)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_argoverse1 import sequence_rows, write_map, write_sequence
from test_train import TINY_MODEL, make_cache

from fimp.cli import main
from fimp.data.cache import CacheError, CacheWriter
from fimp.data.scene import SceneError
from fimp.data.synthetic import make_synthetic_scene

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
AV2_SAMPLE = SHARED / "argoverse2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SRC = Path(__file__).resolve().parents[1] / "src"
TINY = dict(hidden=16, heads=2, encoder_layers=1, history_agent_layers=1, future_agent_layers=1, temporal_layers=1,
            top_k=3)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from fimp.model import FIMPConfig
    from fimp.predict import Predictor
    from fimp.train.module import FimpLightningModule

    root = tmp_path_factory.mktemp("rel")
    torch.manual_seed(0)
    module = FimpLightningModule(FIMPConfig.preset("small", **TINY).to_dict())
    ckpt = root / "m.ckpt"
    torch.save({"fimp": module.checkpoint_meta(), "state_dict": module.state_dict()}, ckpt)
    return {"root": root, "ckpt": ckpt, "predictor": Predictor.from_checkpoint(ckpt), "cache": make_cache(root / "c", 1, 2)}


def _scene(seed: int = 0):
    return make_synthetic_scene(num_agents=5, num_lanes=10, seed=seed, scene_id=f"scene-{seed}")


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


# ----------------------------------------------------------------------------- item 3: Predictor input
def test_predictor_refuses_an_overflowing_position_naming_scene_and_track(setup):
    s = _scene()
    s.agents.position[2, 5] = (1e300, 0.0)  # used to turn the whole scene into NaN, exit 0
    with pytest.raises(SceneError, match=rf"scene scene-0: track {s.agents.track_id[2]} at step 5 .*outside"):
        setup["predictor"].predict(s)
    s.agents.position[2, 5] = (np.nan, 0.0)
    with pytest.raises(SceneError, match=rf"non-finite position for track {s.agents.track_id[2]}"):
        setup["predictor"].predict(s)


def test_predictor_refuses_a_scene_without_focal_agent(setup):
    s = _scene()
    s.agents.is_focal[:] = False
    with pytest.raises(SceneError, match="scene scene-0: expected exactly one focal agent"):
        setup["predictor"].predict(s)


def test_non_finite_model_output_is_an_error_naming_the_scene(setup, monkeypatch):
    from fimp.data.features import collate, scene_to_features

    p = setup["predictor"]
    real = p.model.forward

    def broken(batch):
        out = real(batch)
        out.loc[0, 1] = float("nan")
        return out

    monkeypatch.setattr(p.model, "forward", broken)
    batch = collate([scene_to_features(_scene(3))])
    with pytest.raises(ValueError, match=r"scene scene-3: the model's prediction for track \S+ is not finite"):
        p.predict_batch(batch)


def test_prepare_skips_and_lists_a_far_away_av1_sequence(tmp_path):
    maps = write_map(tmp_path / "map_files")
    split = tmp_path / "av1" / "val" / "data"
    split.mkdir(parents=True)
    write_sequence(split / "1.csv", sequence_rows(seed=1))
    rows = sequence_rows(seed=2)
    rows[3] = (*rows[3][:3], 1e300, *rows[3][4:])  # one OTHERS row with X = 1e300
    write_sequence(split / "2.csv", rows)
    out = tmp_path / "cache"
    assert main(["data", "prepare", "--dataset", "av1", "--root", str(tmp_path / "av1"), "--split", "val",
                 "--out", str(out), "--workers", "1", "--no-progress", "--map-dir", str(maps.parent)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_scenes"] == 1
    assert [Path(s["path"]).name for s in summary["skipped"]] == ["2.csv"]
    assert "outside |x|, |y| <= 1e+06 m" in summary["skipped"][0]["reason"]


# ----------------------------------------------------------------------------- item 8: AV1 messages
def test_unknown_av1_city_is_a_counted_skip_not_the_end_of_the_run(tmp_path):
    maps = write_map(tmp_path / "map_files")
    split = tmp_path / "av1" / "val" / "data"
    split.mkdir(parents=True)
    write_sequence(split / "1.csv", sequence_rows(seed=1))
    write_sequence(split / "2.csv", sequence_rows(seed=2, city="XYZ"))
    write_sequence(split / "3.csv", sequence_rows(seed=3, city="*"))  # a glob pattern must not pick a map
    out = tmp_path / "cache"
    assert main(["data", "prepare", "--dataset", "av1", "--root", str(tmp_path / "av1"), "--split", "val",
                 "--out", str(out), "--workers", "1", "--no-progress", "--map-dir", str(maps.parent)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_scenes"] == 1
    reasons = {Path(s["path"]).name: s["reason"] for s in summary["skipped"]}
    assert "unknown CITY_NAME 'XYZ'" in reasons["2.csv"] and "has maps for MIA" in reasons["2.csv"]
    assert "not a city name" in reasons["3.csv"]


def test_ansi_escapes_and_raw_bytes_from_a_csv_are_not_echoed(tmp_path, capsys):
    bad = tmp_path / "csvs"
    bad.mkdir()
    (bad / "1.csv").write_bytes(b"TIMESTAMP,TRACK_ID,\x1b[2J\x1b[31mOBJECT_TYPE,X,Y,CITY_NAME\n1,a,AGENT,1,2,MIA\n")
    (bad / "2.csv").write_bytes(b"TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1,a,\x07\x1b]0;pwn\x07,1,2,MIA\n")
    assert main(["data", "inspect", str(bad)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out, out
    assert "\\x1b[31mOBJECT_TYPE" in out  # shown escaped, so the user still sees what is wrong


# ----------------------------------------------------------------------------- item 4: writes outside the target
def test_viz_default_file_name_from_a_hostile_scene_id_stays_in_the_current_folder(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    s = _scene()
    s.scene_id = "../../escape/../x"
    w = CacheWriter(tmp_path / "c", "synthetic", s.num_history, s.num_future)
    w.write("000", [s])
    w.finalize()
    work = tmp_path / "work" / "deep"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    assert main(["viz", "--data", str(tmp_path / "c")]) == 0
    written = [p for p in tmp_path.rglob("*.png")]
    assert len(written) == 1 and written[0].parent == work and written[0].name == "_.._escape_.._x.png"


def test_write_probe_never_follows_a_planted_symlink(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "out"
    out.mkdir()
    (out / ".fimp-write-test").symlink_to(victim)
    CacheWriter(out, "synthetic", 5, 6)
    from fimp.data.prepare.runner import check_writable

    check_writable(out)  # the probe shared by prepare and sim
    assert victim.read_text() == "precious"


# ----------------------------------------------------------------------------- items 5, 6, 8: CLI errors
def test_negative_radius_limit_and_batch_size_are_usage_errors(setup, capsys):
    for argv in (["viz", "--data", str(setup["cache"]), "--radius", "-5"],
                 ["eval", "--ckpt", str(setup["ckpt"]), "--data", str(setup["cache"]), "--limit", "-1"],
                 ["predict", "--ckpt", str(setup["ckpt"]), "--data", str(setup["cache"]), "--out", "x.parquet",
                  "--batch-size", "0"],
                 ["data", "inspect", str(setup["cache"]), "--limit", "0"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        assert "must be" in capsys.readouterr().err


def test_a_folder_given_as_ckpt_is_reported_as_a_folder(setup, capsys):
    assert main(["eval", "--ckpt", str(setup["root"]), "--data", str(setup["cache"])]) == 2
    assert "is a folder; give the checkpoint file" in _err(capsys)


def test_pickled_checkpoint_message_never_suggests_weights_only_false(setup, capsys):
    class Payload:
        def __reduce__(self):
            return (print, ("pickled code ran",))

    bad = setup["root"] / "evil.ckpt"
    torch.save({"fimp": {}, "x": Payload()}, bad)
    assert main(["eval", "--ckpt", str(bad), "--data", str(setup["cache"])]) == 2
    err = _err(capsys)
    assert "evil.ckpt" in err and "pickled" in err
    assert "weights_only=False" not in err and "Re-running" not in err and "\x1b" not in err


@pytest.mark.parametrize("command", ["predict", "eval", "submit", "viz", "train"])
def test_unwritable_output_path_is_refused_before_any_work(setup, tmp_path, capsys, command):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    target = blocker / "sub" / "out.x"  # its folder cannot be created: a file is in the way
    c, k = str(setup["cache"]), str(tmp_path / "missing.ckpt")  # the checkpoint is never even opened
    argv = {
        "predict": ["predict", "--ckpt", k, "--data", c, "--out", str(target)],
        "eval": ["eval", "--ckpt", k, "--data", c, "--json", str(target)],
        "submit": ["submit", "--ckpt", k, "--data", c, "--format", "av1-h5", "--out", str(target)],
        "viz": ["viz", "--data", c, "--out", str(target)],
        "train": ["train", "--data", c, "--out", str(tmp_path / "run"), "--json", str(target), *TINY_MODEL],
    }[command]
    assert main(argv) == 2
    err = _err(capsys)
    assert str(blocker) in err and "cannot create the folder" in err
    if command == "train":
        assert not (tmp_path / "run" / "config.yaml").exists()


def test_train_resume_with_a_truncated_last_checkpoint_is_one_line(setup, tmp_path, capsys):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(setup["ckpt"].read_bytes()[:2000])
    (run / "config.yaml").write_text(f"out: {run}\ndata:\n  train: {setup['cache']}\n")
    assert main(["train", "--resume", "--out", str(run)]) == 2
    assert "--resume: checkpoint" in _err(capsys)


def test_bad_max_time_is_refused_before_config_yaml_is_written(setup, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(setup["cache"]), "--out", str(run), "trainer.max_time=abc", *TINY_MODEL]) == 2
    assert "trainer.max_time must be a positive number of minutes" in _err(capsys)
    assert not (run / "config.yaml").exists()


def test_inspect_json_into_a_missing_folder_is_written(setup, tmp_path):
    target = tmp_path / "new" / "deeper" / "s.json"
    assert main(["data", "inspect", str(setup["cache"]), "--json", str(target)]) == 0
    assert json.loads(target.read_text())["num_scenes"] == 2


def test_inspect_summarises_the_splits_of_a_sim_output_folder(tmp_path, capsys):
    make_cache(tmp_path / "sim" / "train", 1, 3)
    make_cache(tmp_path / "sim" / "val", 1, 2, base_seed=50, prefix="v")
    (tmp_path / "sim" / "sim-config.json").write_text("{}")
    assert main(["data", "inspect", str(tmp_path / "sim"), "--json", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    assert "train 3" in out and "val 2" in out
    s = json.loads((tmp_path / "s.json").read_text())
    assert {k: v["num_scenes"] for k, v in s["splits"].items()} == {"train": 3, "val": 2}


def test_broken_pipe_into_head_is_quiet(setup):
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1"}
    cmd = f"{sys.executable} -m fimp data inspect {setup['cache']} --json - | head -c 5"
    res = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, env=env, timeout=120)
    assert "Traceback" not in res.stderr and "BrokenPipe" not in res.stderr, res.stderr


# ----------------------------------------------------------------------------- item 5: duplicate ids
def test_duplicate_scene_ids_are_refused_when_the_cache_is_finalised(tmp_path):
    w = CacheWriter(tmp_path / "c", "synthetic", 20, 30)
    w.write("000", [_scene(1)])
    w.write("001", [_scene(1)])
    with pytest.raises(CacheError, match=r"scene id 'scene-1' occurs twice \(shard-000.npz and shard-001.npz\)"):
        w.finalize()


@pytest.mark.skipif(not AV2_SAMPLE.is_dir(), reason=f"the real AV2 sample is not at {AV2_SAMPLE}")
def test_av2_copies_and_folders_without_parquet_are_reported(tmp_path):
    sid = AV2_SAMPLE.name
    split = tmp_path / "av2" / "val"
    shutil.copytree(AV2_SAMPLE, split / sid)
    renamed = split / "other"  # a copy under another name, its parquet renamed to match
    shutil.copytree(AV2_SAMPLE, renamed)
    (renamed / f"scenario_{sid}.parquet").rename(renamed / "scenario_other.parquet")
    (split / "empty-folder").mkdir()
    out = tmp_path / "cache"
    assert main(["data", "prepare", "--dataset", "av2", "--root", str(tmp_path / "av2"), "--split", "val",
                 "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_scenes"] == 1
    reasons = {Path(s["path"]).name: s["reason"] for s in summary["skipped"]}
    assert "does not match the file name" in reasons["scenario_other.parquet"]
    assert "found 0" in reasons["empty-folder"]


def test_av1_header_that_is_not_utf8_is_a_counted_skip(tmp_path):
    """Found by the property tests: the header was decoded outside the reader's error handling."""
    from fimp.data import argoverse1 as av1
    from fimp.data.errors import DataFileError

    f = tmp_path / "1.csv"
    f.write_bytes(b"\xd4TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1,a,AGENT,1,2,MIA\n")
    with pytest.raises(DataFileError, match="1.csv: cannot parse CSV"):
        av1.load_sequence(f, None)


def _nan_cache(root: Path) -> Path:
    """A cache whose second scene has a NaN position (written without validation, as a foreign tool might)."""
    from fimp.data.cache import write_shard

    good, bad = _scene(1), _scene(2)
    bad.agents.position[1, 4] = (np.nan, 0.0)
    root.mkdir(parents=True)
    write_shard(root / "shard-000.npz", [good, bad])
    (root / "manifest.json").write_text(json.dumps({
        "format": "fimp-scene-cache", "format_version": 1, "source": "synthetic", "num_history": 20,
        "num_future": 30, "num_scenes": 2, "shards": [{"file": "shard-000.npz", "num_scenes": 2}], "extra": {}}))
    return root


@pytest.mark.parametrize("command", ["viz", "eval", "submit"])
def test_a_nan_scene_is_a_one_line_error_naming_it(setup, tmp_path, capsys, command):
    c = str(_nan_cache(tmp_path / "nan"))
    argv = {"viz": ["viz", "--data", c, "--scene", "scene-2", "--out", str(tmp_path / "x.png")],
            "eval": ["eval", "--ckpt", str(setup["ckpt"]), "--data", c],
            "submit": ["submit", "--ckpt", str(setup["ckpt"]), "--data", c, "--format", "av1-h5",
                       "--out", str(tmp_path / "s.h5")]}[command]
    assert main(argv) == 2
    err = capsys.readouterr().err
    last = err.replace("\r", "\n").strip().splitlines()[-1]  # after the progress bar's own lines
    assert "Traceback" not in err and last.startswith(f"fimp {command}: error:")
    assert "scene scene-2" in last and "non-finite position" in last


def test_submit_refuses_a_cache_with_a_duplicate_scenario(setup, tmp_path, monkeypatch):
    """A hand-made cache (no CacheWriter) with one id twice: av2-parquet used to keep one silently."""
    from fimp.data.cache import write_shard
    from fimp.submit import SubmitError, submit

    root = tmp_path / "dup"
    root.mkdir()
    write_shard(root / "shard-000.npz", [_scene(4), _scene(4)])
    (root / "manifest.json").write_text(json.dumps({
        "format": "fimp-scene-cache", "format_version": 1, "source": "synthetic", "num_history": 20,
        "num_future": 30, "num_scenes": 2, "shards": [{"file": "shard-000.npz", "num_scenes": 2}], "extra": {}}))
    class SixtyStep:  # the 30-step test model, presented as an AV2 (60-step) one to reach the check
        num_future = 60

        def iter_cache(self, *a, **kw):
            return setup["predictor"].iter_cache(*a, **kw)

    with pytest.raises(SubmitError, match="scene scene-4 appears twice"):
        submit(SixtyStep(), root, "av2-parquet", tmp_path / "s.parquet", progress=False)
