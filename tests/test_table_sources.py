"""The `table` and `ethucy` sources: windowing, roles, ids, bad input, and the ETH/UCY protocol on the real files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fimp.cli import main
from fimp.data import sources
from fimp.data.cache import SceneCache
from fimp.data.errors import DataFileError, PrepareError
from fimp.data.prepare import PrepareOptions, inspect_path, prepare
from fimp.data.scene import ObjectType
from fimp.data.sources.table import ETHUCY, TableSpec, read_table, table_scenes

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
ETH = SHARED / "ethucy"
need_eth = pytest.mark.skipif(not (ETH / "eth" / "test").is_dir(), reason=f"shared ETH/UCY folds not found at {ETH}")


def _write(path: Path, rows: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n")
    return path


def _eth_rows() -> list[str]:
    """Frames 0, 10, .. 230 (24 frames); id 7 everywhere, id 3 in frames 0..190 (20 frames),
    id 5 only at frames 30 and 40 (2 observed steps of the first window), id 9 once at frame 70."""
    rows = []
    for k in range(24):
        f = 10 * k
        rows.append(f"{f}\t7.0\t{0.5 * k:.2f}\t1.00")
        if k < 20:
            rows.append(f"{f}\t3.0\t{-0.4 * k:.2f}\t{0.1 * k:.2f}")
        if k in (3, 4):
            rows.append(f"{f}\t5.0\t2.0\t{k:.1f}")
        if k == 7:
            rows.append(f"{f}\t9.0\t4.0\t4.0")
    return rows


def test_registry_lists_every_source() -> None:
    assert sources.names() == ["av1", "av2", "sumo", "ethucy", "table"]
    for n in sources.names():
        s = sources.get(n)
        assert s.name == n and s.description
        th, tf = s.horizons(s.resolve(Path("."), None, {"dt": 0.1}) if n == "table" else s.defaults())
        assert th >= 2 and tf >= 1
    with pytest.raises(PrepareError, match="unknown dataset 'nope'.*av1, av2, sumo, ethucy, table"):
        sources.get("nope")
    from fimp.data import argoverse2
    from fimp.data.simtraffic.presets import HORIZONS
    from fimp.data.sources.argoverse import AV2_READERS
    from fimp.data.sources.sumo import _HORIZONS

    assert _HORIZONS == HORIZONS and AV2_READERS == argoverse2.READERS


def test_ethucy_windows_roles_and_ids(tmp_path: Path) -> None:
    f = _write(tmp_path / "test" / "scene_a.txt", _eth_rows())
    scenes = sources.get("ethucy").load(f, {})
    # 24 frames -> 5 windows of 20; id 7 is in all of them, id 3 only in the first
    assert [s.scene_id for s in scenes] == ["scene_a:0", "scene_a:10", "scene_a:20", "scene_a:30", "scene_a:40"]
    s0 = scenes[0]
    assert (s0.num_history, s0.num_future, s0.dt, s0.source, s0.city) == (8, 12, 0.4, "ethucy", "scene_a")
    assert len(s0.lanes) == 0
    # tracks in id order; 9 has one observed step only -> dropped; 5 has two -> context
    assert s0.agents.track_id.tolist() == ["3", "5", "7"]
    assert s0.agents.is_scored.tolist() == [True, False, True]
    assert s0.agents.is_focal.tolist() == [True, False, False]  # the first scored pedestrian by id
    assert (s0.agents.object_type == ObjectType.PEDESTRIAN).all() and not s0.agents.is_av.any()
    assert not s0.agents.heading_valid.any()
    assert s0.agents.valid[1].tolist() == [False] * 3 + [True, True] + [False] * 15
    np.testing.assert_allclose(s0.agents.position[0, 19], [-0.4 * 19, 1.9])
    np.testing.assert_allclose(s0.agents.position[2, :, 0], 0.5 * np.arange(20))
    s1 = scenes[1]  # frames 10..200: id 3 ends at 190 -> context; 7 focal
    assert s1.agents.track_id.tolist() == ["3", "5", "7"] and s1.agents.is_scored.tolist() == [False, False, True]
    assert s1.agents.is_focal.tolist() == [False, False, True]
    assert scenes[4].agents.track_id.tolist() == ["3", "7"]  # 5 has left the observed part
    # stride 2 of the generic table gives every other window; gaps in frame numbers are not filled
    spec = TableSpec(dt=0.4, history=8, future=12, stride=2)
    assert [s.scene_id for s in table_scenes(read_table(f, spec), spec)] == ["scene_a:0", "scene_a:20", "scene_a:40"]


def test_table_columns_by_name_time_heading_and_type(tmp_path: Path) -> None:
    rows = ["time,kind,yaw,track,px,py"]
    for k in range(6):
        t = round(0.1 * k, 10) + (1e-12 if k == 3 else 0.0)  # float noise in the time column
        rows.append(f"{t},Car,{0.1 * k},car_1,{k}.0,0.0")
        rows.append(f"{t},cyclist,0.5,b2,0.0,{k}.0")
    f = _write(tmp_path / "t.csv", rows)
    spec = TableSpec(dt=0.1, history=3, future=3, frame_col="time", id_col="track", x_col="px", y_col="py",
                     heading_col="yaw", type_col="kind")
    (s,) = table_scenes(read_table(f, spec), spec)
    assert s.scene_id == "t:0" and s.agents.track_id.tolist() == ["b2", "car_1"]
    assert s.agents.object_type.tolist() == [ObjectType.CYCLIST, ObjectType.VEHICLE]
    assert s.agents.heading_valid.all()
    np.testing.assert_allclose(s.agents.heading[1], 0.1 * np.arange(6), rtol=1e-6)
    # the same by position, through prepare and the CLI options
    out = tmp_path / "cache"
    rc = main(["data", "prepare", "--dataset", "table", "--root", str(f), "--split", "train", "--out", str(out),
               "--dt", "0.1", "--history", "3", "--future", "3", "--frame-col", "0", "--id-col", "3", "--x-col", "4",
               "--y-col", "5", "--heading-col", "2", "--type-col", "1", "--workers", "1", "--no-progress"])
    assert rc == 0
    cache = SceneCache(out)
    assert cache.source == "table" and (cache.num_history, cache.num_future) == (3, 3) and cache[0].equals(s)
    assert cache.manifest["extra"]["dt"] == 0.1 and cache.manifest["extra"]["history"] == 3


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        (["0 1 1.0 2.0", "10 1 1.0"], r"line 2: 3 fields, expected 4"),
        (["0 1 1.0 2.0", "10 1 nan 2.0"], r"line 2: x is 'nan' \(not finite\)"),
        (["0 1 1.0 2.0", "", "10 1 abc 2.0"], r"line 3: x 'abc' is not a number"),
        (["0 1 1.0 2.0", "0 1 1.5 2.0"], r"lines 1 and 2: duplicate row for id 1 at frame 0"),
        (["0 1 1.0 2.0", "10 1 1.1 2.0"], r"no complete window: 2 distinct frames"),
        ([f"{10 * k} {k} 1.0 2.0" for k in range(25)], r"no complete window: 6 windows, none with an agent present"),
        (["frame id x", "0 1 1.0"], r"y column 3 does not exist"),
        ([], r"no data rows"),
    ],
)
def test_bad_tables_are_clear_errors(tmp_path: Path, rows: list[str], match: str) -> None:
    f = _write(tmp_path / "bad.txt", rows)
    with pytest.raises(DataFileError, match=match) as e:
        sources.get("ethucy").load(f, {})
    assert e.value.path == str(f)


def test_undecodable_bytes_and_unknown_type(tmp_path: Path) -> None:
    f = tmp_path / "b.txt"
    f.write_bytes(b"0 1 1.0 2.0\n10 1 \xff\x1b[31m 2.0\n")
    with pytest.raises(DataFileError, match=r"not UTF-8 text"):
        sources.get("ethucy").load(f, {})
    g = _write(tmp_path / "c.csv", ["0,1,1.0,2.0,\x1b[31mrobot"])
    spec = TableSpec(dt=0.1, history=2, future=1, type_col="4")
    with pytest.raises(DataFileError, match=r"line 1: unknown agent type '\?\[31mrobot'"):
        read_table(g, spec)


def test_prepare_skips_bad_tables_and_checks_options(tmp_path: Path) -> None:
    root = tmp_path / "fold"
    _write(root / "val" / "good.txt", _eth_rows())
    _write(root / "val" / "broken.txt", ["0 1 1.0 2.0", "10 1 x 2.0"])
    o = PrepareOptions(dataset="ethucy", root=str(root), split="val", out=str(tmp_path / "c"), progress=False)
    s = prepare(o)
    assert s["num_files"] == 2 and s["num_skipped"] == 1 and s["num_scenes"] == 5
    assert s["skipped"][0]["path"].endswith("broken.txt") and "line 2" in s["skipped"][0]["reason"]
    with pytest.raises(PrepareError, match=r"broken\.txt: line 2: .*--strict"):
        prepare(PrepareOptions(dataset="ethucy", root=str(root), split="val", out=str(tmp_path / "s"),
                               progress=False, strict=True))
    with pytest.raises(PrepareError, match="--dataset table needs --dt"):
        prepare(PrepareOptions(dataset="table", root=str(root), split="val", out=str(tmp_path / "t"), progress=False))
    with pytest.raises(PrepareError, match="--dt does not apply to --dataset av1"):
        prepare(PrepareOptions(dataset="av1", root=str(root), split="val", out=str(tmp_path / "u"), progress=False,
                               options={"dt": 0.1}))
    with pytest.raises(PrepareError, match="SUMO data is generated"):
        prepare(PrepareOptions(dataset="sumo", root=str(root), split="val", out=str(tmp_path / "v"), progress=False))
    with pytest.raises(PrepareError, match=r"no ETH/UCY files .* for split 'test'"):
        prepare(PrepareOptions(dataset="ethucy", root=str(root / "val"), split="test", out=str(tmp_path / "w"),
                               progress=False))
    assert ETHUCY.history + ETHUCY.future == 20


def test_zero_lane_cache_goes_through_loader_and_model(tmp_path: Path) -> None:
    import torch

    from fimp.model import FIMP, FIMPConfig
    from fimp.train.datamodule import SceneDataset, make_loader

    f = _write(tmp_path / "val" / "a.txt", _eth_rows())
    prepare(PrepareOptions(dataset="ethucy", root=str(f.parent), split="val", out=str(tmp_path / "c"), progress=False))
    batch = next(iter(make_loader(SceneDataset(tmp_path / "c"), batch_size=3)))
    assert batch.lane_mask.sum() == 0 and batch.scored_mask.sum() == 2 + 1 + 1
    cfg = FIMPConfig.preset("small", num_history=8, num_future=12, num_modes=20, num_zones=4, hidden=16, heads=2)
    torch.manual_seed(0)
    with torch.no_grad():
        out = FIMP(cfg).eval()(batch)
    assert out.loc.shape[2:] == (20, 12, 2) and torch.isfinite(out.loc[batch.agent_mask]).all()


@need_eth
def test_ethucy_test_splits_match_the_protocol_table(tmp_path: Path) -> None:
    # ../shared/data/ethucy/README.md: windows with a scored pedestrian, scored pedestrian-windows and
    # the constant-velocity ADE/FDE recomputed on the same test files
    expected = {"eth": (253, 364, 1.075, 2.282), "zara1": (705, 2356, 0.427, 0.952)}
    for fold, (windows, scored, cv_ade, cv_fde) in expected.items():
        out = tmp_path / fold
        rc = main(["data", "prepare", "--dataset", "ethucy", "--root", str(ETH / fold), "--split", "test",
                   "--out", str(out), "--workers", "1", "--no-progress"])
        assert rc == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["num_scenes"] == windows and summary["roles"]["scored"] == scored
        assert summary["roles"]["focal"] == windows and summary["num_skipped"] == 0
        cache = SceneCache(out)
        ade = fde = 0.0
        for s in cache:
            p = s.agents.position[s.agents.is_scored]
            v = p[:, 7] - p[:, 6]
            err = np.linalg.norm(p[:, 7:8] + v[:, None] * np.arange(1, 13)[None, :, None] - p[:, 8:], axis=-1)
            ade += err.mean(1).sum()
            fde += err[:, -1].sum()
        assert round(ade / scored, 3) == cv_ade and round(fde / scored, 3) == cv_fde
    # the other folds straight from the source (same code path as the workers)
    for fold, (windows, scored, cv_ade, cv_fde) in {"hotel": (445, 1197, 0.319, 0.614), "univ": (947, 24334, 0.524, 1.165),
                                                    "zara2": (998, 5910, 0.324, 0.724)}.items():
        src = sources.get("ethucy")
        scenes = [sc for f in src.list_files(ETH / fold, "test", {}) for sc in src.load(f, {})]
        p = [s.agents.position[s.agents.is_scored] for s in scenes]
        p = np.concatenate(p)
        v = p[:, 7] - p[:, 6]
        err = np.linalg.norm(p[:, 7:8] + v[:, None] * np.arange(1, 13)[None, :, None] - p[:, 8:], axis=-1)
        assert (len(scenes), len(p)) == (windows, scored), fold
        assert (round(err.mean(1).mean(), 3), round(err[:, -1].mean(), 3)) == (cv_ade, cv_fde), fold
    first = SceneCache(tmp_path / "eth")[0]
    assert first.scene_id == "biwi_eth:800" and first.agents.track_id.tolist() == ["1", "2", "3", "4", "5", "6"]
    d = inspect_path(ETH / "eth" / "test")
    assert d["kind"] == "ethucy" and d["num_scenes"] == 253 and d["roles"]["scored"] == 364


def test_inspect_a_dataset_folder_of_splits_and_a_named_table(tmp_path: Path, capsys) -> None:
    from fimp.data.cache import CacheWriter
    from fimp.data.synthetic import make_synthetic_scene

    for split, n in (("train", 3), ("val", 1), ("test", 2)):  # the layout `fimp data sim --out` writes
        w = CacheWriter(tmp_path / "sim" / split, source="sumo", num_history=20, num_future=30)
        w.write("000000", [make_synthetic_scene(num_agents=3, num_lanes=5, seed=k, scene_id=f"{split}-{k}")
                           for k in range(n)])
        w.finalize()
    d = inspect_path(tmp_path / "sim")
    assert d["kind"] == "splits" and d["num_scenes"] == 6
    assert {k: v["num_scenes"] for k, v in d["splits"].items()} == {"test": 2, "train": 3, "val": 1}
    assert main(["data", "inspect", str(tmp_path / "sim")]) == 0
    assert "splits: test 2, train 3, val 1" in capsys.readouterr().out
    # a table named explicitly, with its options; without the required --dt a one-line error
    f = _write(tmp_path / "t.txt", _eth_rows())
    d = inspect_path(f, dataset="table", options={"dt": 0.4, "history": 8, "future": 12})
    assert d["kind"] == "table" and d["num_scenes"] == 5 and d["roles"]["scored"] == 6
    assert main(["data", "inspect", str(f), "--dataset", "table"]) == 2
    assert "not readable as table: --dataset table needs --dt" in capsys.readouterr().err


def test_string_ids_in_the_first_column_are_data_not_a_header(tmp_path: Path) -> None:
    rows = [f"ped_{k % 2},{10 * (k // 2)},{k},0.5" for k in range(8)]  # id, frame, x, y: no header
    f = _write(tmp_path / "s.csv", rows)
    spec = TableSpec(dt=0.1, history=2, future=2, id_col="0", frame_col="1", x_col="2", y_col="3")
    t = read_table(f, spec)
    assert len(t.frame) == 8 and t.track.tolist()[:2] == ["ped_0", "ped_1"]
    (s,) = table_scenes(t, spec)
    assert s.scene_id == "s:0" and s.agents.track_id.tolist() == ["ped_0", "ped_1"]
