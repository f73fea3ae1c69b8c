"""`fimp data prepare` / `fimp data inspect`: sharding, skipping, strict mode, resuming, summaries."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_argoverse1 import sequence_rows, write_map, write_sequence

from fimp.cli import main
from fimp.data import argoverse1 as av1
from fimp.data.cache import CacheWriter, SceneCache
from fimp.data.prepare import PrepareError, PrepareOptions, inspect_path, prepare

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV2_SAMPLE = SHARED / "argoverse2" / SID


@pytest.fixture()
def av1_root(tmp_path: Path) -> Path:
    """<root>/train/data/{1..5}.csv (one of them broken) + <root>/map_files/ (MIA)."""
    root = tmp_path / "av1"
    write_map(root / "map_files")
    data = root / "train" / "data"
    for k in (1, 2, 3, 10, 20):
        rows = sequence_rows(seed=k)
        rows = [(t, tid, ty, x + k, y, c) for t, tid, ty, x, y, c in rows]
        write_sequence(data / f"{k}.csv", rows)
    (data / "3.csv").write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1.0,a,AGENT,0.0")  # truncated
    return root


def opts(root: Path, out: Path, **kw) -> PrepareOptions:
    kw.setdefault("shard_size", 2)
    kw.setdefault("progress", False)
    return PrepareOptions(dataset=kw.pop("dataset", "av1"), root=str(root), split=kw.pop("split", "train"), out=str(out), **kw)


def test_prepare_av1_skips_bad_files_and_resumes(av1_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "cache"
    s = prepare(opts(av1_root, out))
    assert s["num_files"] == 5 and s["num_scenes"] == 4 and s["num_skipped"] == 1
    assert s["skipped"][0]["path"].endswith("3.csv") and s["skipped"][0]["reason"]
    assert s["this_run"]["files"] == 5
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["skipped"] == s["skipped"]
    cache = SceneCache(out)
    assert len(cache) == 4 and cache.source == "av1"
    assert cache.manifest["extra"]["dataset"] == "av1" and cache.manifest["extra"]["split"] == "train"
    # files sorted by integer stem: 1, 2, (3 skipped), 10, 20 -> shards 000000 [1,2], 000001 [3,10], 000002 [20]
    assert [sc.scene_id for sc in cache] == ["1", "2", "10", "20"]
    assert [len(r) for r in cache.shard_ranges()] == [2, 1, 1]
    direct = av1.load_sequence(av1_root / "train" / "data" / "10.csv", av1_root / "map_files")
    assert cache.find("10").equals(direct)

    # rerun: nothing to do, same summary
    s2 = prepare(opts(av1_root, out))
    assert s2["this_run"]["files"] == 0 and s2["num_scenes"] == 4 and s2["num_skipped"] == 1
    # a killed run: one shard missing, a half-written temporary left behind
    (out / "shard-000001.npz").unlink()
    (out / ".shard-000001.npz.abc.tmp").write_bytes(b"partial")
    s3 = prepare(opts(av1_root, out))
    assert s3["this_run"]["files"] == 2 and s3["num_scenes"] == 4
    assert not list(out.glob(".*.tmp")) and len(SceneCache(out)) == 4
    # --limit: first 2 files only; shards of the longer run are dropped from the cache
    s4 = prepare(opts(av1_root, out, limit=2))
    assert s4["num_scenes"] == 2 and s4["num_files_available"] == 5 and s4["this_run"]["files"] == 0
    assert [sc.scene_id for sc in SceneCache(out)] == ["1", "2"]
    # other chunking into the same folder is refused (it would break resuming)
    with pytest.raises(PrepareError, match="shard_size: 2 then, 3 now"):
        prepare(opts(av1_root, out, shard_size=3))


def test_prepare_strict_and_missing_map(av1_root: Path, tmp_path: Path) -> None:
    with pytest.raises(PrepareError, match=r"3\.csv: .*--strict"):
        prepare(opts(av1_root, tmp_path / "strict", strict=True))
    shutil.rmtree(av1_root / "map_files")
    with pytest.raises(PrepareError, match="no Argoverse 1 map found"):
        prepare(opts(av1_root, tmp_path / "nomap"))
    maps = write_map(tmp_path / "elsewhere").parent
    with pytest.raises(PrepareError, match="no Argoverse 1 CSV files for split 'val'"):
        prepare(opts(av1_root, tmp_path / "x", split="val", map_dir=str(maps)))
    s = prepare(opts(av1_root / "train", tmp_path / "y", map_dir=str(maps)))  # --root = the split folder
    assert s["num_scenes"] == 4 and s["map_dir"] == str(maps)


def test_prepare_av1_test_split_reads_test_obs(tmp_path: Path) -> None:
    root = tmp_path / "av1"
    write_map(root / "map_files")
    for k in (4, 9):
        write_sequence(root / "test_obs" / "data" / f"{k}.csv", sequence_rows(num_steps=20, seed=k))
    s = prepare(opts(root, tmp_path / "cache", split="test"))
    assert s["num_scenes"] == 2 and s["scenes_with_future"] == 0
    assert s["num_history"] == [20] and s["num_future"] == [30]
    assert SceneCache(tmp_path / "cache").manifest["extra"]["split"] == "test"


def _av2_split(tmp_path: Path, n: int) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(AV2_SAMPLE / f"scenario_{SID}.parquet")
    root = tmp_path / "av2"
    for k in range(n):
        sid = f"{k:08d}-0000-0000-0000-000000000000"
        d = root / "val" / sid
        d.mkdir(parents=True)
        t = table.set_column(table.schema.get_field_index("scenario_id"), "scenario_id", pa.array([sid] * table.num_rows))
        pq.write_table(t, d / f"scenario_{sid}.parquet")
        shutil.copy(AV2_SAMPLE / f"log_map_archive_{SID}.json", d / f"log_map_archive_{sid}.json")
    return root


@pytest.mark.skipif(not AV2_SAMPLE.exists(), reason=f"shared AV2 sample not found at {AV2_SAMPLE}")
def test_prepare_av2_parallel_and_inspect(tmp_path: Path) -> None:
    root = _av2_split(tmp_path, 5)
    out = tmp_path / "cache"
    s = prepare(opts(root, out, dataset="av2", split="val", workers=2))
    assert s["num_scenes"] == 5 and s["num_skipped"] == 0
    assert s["agents_per_scene"] == {"mean": 38.0, "max": 38, "min": 38}
    assert s["lane_polylines_per_scene"]["max"] == 71
    cache = SceneCache(out)
    assert [sc.scene_id for sc in cache] == [f"{k:08d}-0000-0000-0000-000000000000" for k in range(5)]
    assert (cache.num_history, cache.num_future) == (50, 60)
    # inspect: the raw folder and the cache agree
    raw = inspect_path(root / "val")
    cached = inspect_path(out)
    assert raw["kind"] == "av2" and cached["kind"] == "cache"
    for k in ("num_scenes", "agents_per_scene", "lanes_per_scene", "object_types", "roles", "num_history", "num_future"):
        assert raw[k] == cached[k], k
    assert cached["object_types"] == {"PEDESTRIAN": 35, "STATIC": 45, "VEHICLE": 110}
    assert cached["roles"]["focal"] == 5 and cached["roles"]["scored"] == 10 and cached["roles"]["av"] == 5
    assert cached["num_history"] == [50] and cached["num_future"] == [60]


def test_inspect_raw_av1_and_cli_json(av1_root: Path, tmp_path: Path, capsys) -> None:
    js = tmp_path / "inspect.json"
    assert main(["data", "inspect", str(av1_root / "train"), "--json", str(js)]) == 0
    d = json.loads(js.read_text())
    assert d["kind"] == "av1" and d["num_scenes"] == 4 and len(d["skipped"]) == 1
    assert d["agents_per_scene"]["max"] == 5 and d["lanes_per_scene"]["max"] == 36
    assert d["object_types"] == {"UNKNOWN": 12, "VEHICLE": 8}
    assert "skipped files: 1" in capsys.readouterr().out
    # the CLI prepare path, then inspect of the cache it wrote
    out = tmp_path / "cli-cache"
    rc = main(["data", "prepare", "--dataset", "av1", "--root", str(av1_root), "--split", "train",
               "--out", str(out), "--workers", "1", "--no-progress"])
    assert rc == 0 and (out / "manifest.json").exists()
    assert main(["data", "inspect", str(out), "--json", str(js)]) == 0
    d2 = json.loads(js.read_text())
    assert d2["num_scenes"] == 4 and d2["skipped"] == d["skipped"] and d2["object_types"] == d["object_types"]
    # bad input: one line, exit code 2
    assert main(["data", "inspect", str(tmp_path / "nothing-here")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_inspect_sumo_style_cache(tmp_path: Path) -> None:
    from fimp.data.synthetic import make_synthetic_scene

    w = CacheWriter(tmp_path / "sumo", source="sumo", num_history=20, num_future=30)
    scenes = []
    for k in range(3):
        sc = make_synthetic_scene(num_agents=4 + k, num_lanes=20, seed=k, scene_id=f"sumo-{k}", with_heading=True)
        sc.source = "sumo"
        scenes.append(sc)
    w.write("000000", scenes)
    w.finalize(extra={"generator": "sumo"})
    d = inspect_path(tmp_path / "sumo")
    assert d["num_scenes"] == 3 and d["source"] == "sumo" and d["skipped"] == []
    assert d["agents_per_scene"] == {"mean": 5.0, "max": 6, "min": 4}
    assert d["lanes_per_scene"]["max"] == max(len(s.lanes) for s in scenes)
    assert sum(d["object_types"].values()) == 15
    assert np.isclose(d["lanes_per_scene"]["mean"], np.mean([len(s.lanes) for s in scenes]), atol=1e-3)
