"""Argoverse 2 adapter on the real sample scenario (../shared/data/argoverse2/)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from fimp.data import argoverse2 as av2a
from fimp.data.prepare import DataFileError
from fimp.data.scene import LaneType, ObjectType

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SAMPLE = SHARED / "argoverse2" / SID
PARQUET = SAMPLE / f"scenario_{SID}.parquet"
MAP = SAMPLE / f"log_map_archive_{SID}.json"

pytestmark = pytest.mark.skipif(
    not PARQUET.exists(), reason=f"shared AV2 sample not found at {SAMPLE} (expected ../shared/data next to the repo)"
)


@pytest.fixture(scope="module")
def scene():
    return av2a.load_scenario(SAMPLE)


@pytest.fixture(scope="module")
def table() -> pa.Table:
    return pq.read_table(PARQUET)


def test_counts_and_roles(scene, table) -> None:
    a = scene.agents
    assert (scene.scene_id, scene.source, scene.city) == (SID, "av2", "austin")
    assert (scene.num_history, scene.num_future, scene.dt) == (50, 60, 0.1)
    tracks = set(table.column("track_id").to_pylist())
    assert len(tracks) == 58
    # 20 of the 58 tracks appear only in the future and are dropped
    hist = set(pc.filter(table, pc.less(table["timestep"], 50))["track_id"].to_pylist())
    assert len(hist) == 38 and set(a.track_id.tolist()) == hist and len(a) == 38
    assert a.track_id[a.is_focal].tolist() == ["138951"]
    assert sorted(a.track_id[a.is_scored].tolist()) == ["138951", "139344"]  # FOCAL + SCORED
    assert a.track_id[a.is_av].tolist() == ["AV"]
    assert a.position.shape == (38, 110, 2) and a.position.dtype == np.float64
    # object types: the movers map one to one; static-like types collapse onto STATIC
    kinds = dict(zip(table["track_id"].to_pylist(), table["object_type"].to_pylist(), strict=True))
    expect = {"vehicle": ObjectType.VEHICLE, "pedestrian": ObjectType.PEDESTRIAN, "static": ObjectType.STATIC,
              "riderless_bicycle": ObjectType.STATIC, "background": ObjectType.STATIC}
    assert [int(t) for t in a.object_type] == [int(expect[kinds[t]]) for t in a.track_id]
    assert (a.object_type[a.is_scored | a.is_av] == ObjectType.VEHICLE).all()


def test_masks_and_known_position(scene, table) -> None:
    a = scene.agents
    f = scene.focal_index
    assert a.valid[f].all() and a.heading_valid[f].all()  # the focal track has all 110 steps
    np.testing.assert_array_equal(a.heading_valid, a.valid)
    assert a.valid.sum() == pc.sum(pc.is_in(table["track_id"], pa.array(a.track_id.tolist()))).as_py()
    assert (a.position[~a.valid] == 0).all()
    assert scene.predictable().sum() == 25  # tracks present at t = 49 (all with >= 2 history steps)
    rows = pc.filter(table, pc.equal(table["track_id"], "138951"))
    t = rows["timestep"].to_numpy()
    for step in (0, 49, 109):
        k = int(np.flatnonzero(t == step)[0])
        np.testing.assert_array_equal(a.position[f, step], [rows["position_x"][k].as_py(), rows["position_y"][k].as_py()])
        assert a.heading[f, step] == pytest.approx(rows["heading"][k].as_py(), abs=1e-6)


def test_lanes(scene) -> None:
    raw = json.loads(MAP.read_text())["lane_segments"]
    lanes = scene.lanes
    # "71 lane segments" in av2 terms = 71 lanes (polylines); each centerline of P points gives P-1 pieces
    assert len(lanes.polyline_id) == 71 == len(raw)
    assert len(lanes) == sum(len(r["centerline"]) - 1 for r in raw.values())
    assert lanes.polyline_id.tolist() == sorted(raw, key=int)
    per_lane_type = np.zeros(71, np.int8)
    per_lane_type[lanes.polyline_index] = lanes.lane_type
    assert (per_lane_type == LaneType.VEHICLE).sum() == 34 and (per_lane_type == LaneType.BIKE).sum() == 37
    per_lane_inter = np.zeros(71, bool)
    per_lane_inter[lanes.polyline_index] = lanes.is_intersection
    assert per_lane_inter.sum() == 32
    k = lanes.polyline_id.tolist().index("205119120")
    first = np.flatnonzero(lanes.polyline_index == k)[0]
    np.testing.assert_allclose(lanes.start[first], [-438.53, 1317.34])
    assert not lanes.has_traffic_control.any() and not lanes.turn_direction.any()


def test_matches_official_av2_api(scene) -> None:
    pytest.importorskip("av2", reason="the av2 extra is not installed (pip install 'fimp[av2]')")
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from av2.map.map_api import ArgoverseStaticMap

    sc = load_argoverse_scenario_parquet(PARQUET)
    assert sc.focal_track_id == "138951" and sc.city_name == scene.city
    a = scene.agents
    row = {t: i for i, t in enumerate(a.track_id)}
    for tr in sc.tracks:
        if tr.track_id not in row:
            assert min(s.timestep for s in tr.object_states) >= 50  # only future-only tracks are dropped
            continue
        i = row[tr.track_id]
        steps = [s.timestep for s in tr.object_states]
        assert np.flatnonzero(a.valid[i]).tolist() == steps
        np.testing.assert_array_equal(a.position[i, steps], [s.position for s in tr.object_states])
        assert a.is_scored[i] == (tr.category.value >= 2)
    m = ArgoverseStaticMap.from_json(MAP)
    ls = m.vector_lane_segments
    assert sorted(ls) == [int(x) for x in scene.lanes.polyline_id]
    lane_of = scene.lanes.polyline_id[scene.lanes.polyline_index]
    for seg_lane, inter in zip(lane_of, scene.lanes.is_intersection, strict=True):
        assert ls[int(seg_lane)].is_intersection == inter


def test_midpoint_centerline_option() -> None:
    pytest.importorskip("av2", reason="the av2 extra is not installed (pip install 'fimp[av2]')")
    lanes = av2a.read_map_lanes(MAP, centerline="midpoint")
    assert len(lanes.polyline_id) == 71 and len(lanes) == 71 * 9  # 10 interpolated points per lane


def test_round_trip_to_world(scene) -> None:
    torch = pytest.importorskip("torch")
    from fimp.data.features import collate, scene_to_features

    feats = scene_to_features(scene)
    batch = collate([feats])
    world = batch.agent_to_world(batch.fut)[0].numpy()  # [N, 60, 2]
    mask = batch.fut_mask[0].numpy()
    assert mask.sum() > 0 and batch.track_id[0] == scene.agents.track_id.tolist()
    np.testing.assert_allclose(world[mask], scene.agents.position[:, 50:][mask], atol=2e-3)
    cur = batch.agent_to_world(torch.zeros(1, len(feats.track_id), 2, dtype=torch.float64))[0].numpy()
    f = scene.focal_index
    np.testing.assert_allclose(cur[f], scene.agents.position[f, 49], atol=1e-3)
    assert batch.av_index[0].item() == scene.av_index


def _copy_with(tmp_path: Path, table: pa.Table, name: str = SID) -> Path:
    d = tmp_path / name
    d.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, d / f"scenario_{name}.parquet")
    shutil.copy(MAP, d / f"log_map_archive_{name}.json")
    return d


def test_test_split_scenario(tmp_path: Path, table: pa.Table) -> None:
    obs = pc.filter(table, pc.less(table["timestep"], 50))
    s = av2a.load_scenario(_copy_with(tmp_path, obs))
    assert (s.num_history, s.num_future) == (50, 60) and not s.has_future
    assert len(s.agents) == 38 and s.agents.valid[:, :50].sum() == obs.num_rows


def test_unpredictable_scored_track_becomes_context(tmp_path: Path, table: pa.Table) -> None:
    # drop the SCORED track 139344 from step 48 on: it is no longer observed at the current step
    gone = pc.and_(pc.equal(table["track_id"], "139344"), pc.greater_equal(table["timestep"], 48))
    s = av2a.load_scenario(_copy_with(tmp_path, pc.filter(table, pc.invert(gone))))
    a = s.agents
    assert a.track_id[a.is_scored].tolist() == ["138951"] and "139344" in a.track_id.tolist()


def test_unreadable_files(tmp_path: Path, table: pa.Table) -> None:
    # truncated parquet
    d = _copy_with(tmp_path / "a", table)
    p = d / f"scenario_{SID}.parquet"
    p.write_bytes(PARQUET.read_bytes()[:4000])
    with pytest.raises(DataFileError, match=rf"{p.name}: cannot read parquet"):
        av2a.load_scenario(d)
    # wrong columns
    d = _copy_with(tmp_path / "b", table.drop_columns(["heading"]))
    with pytest.raises(DataFileError, match=r"missing column\(s\) heading"):
        av2a.load_scenario(d)
    # non-finite values
    x = table["position_x"].to_numpy().copy()
    x[5] = np.nan
    d = _copy_with(tmp_path / "c", table.set_column(table.schema.get_field_index("position_x"), "position_x", pa.array(x)))
    with pytest.raises(DataFileError, match="position_x has non-finite"):
        av2a.load_scenario(d)
    # no focal agent
    cat = np.minimum(table["object_category"].to_numpy(), 2)
    t2 = table.set_column(table.schema.get_field_index("object_category"), "object_category", pa.array(cat))
    t2 = t2.set_column(t2.schema.get_field_index("focal_track_id"), "focal_track_id", pa.array(["nope"] * t2.num_rows))
    d = _copy_with(tmp_path / "d", t2)
    with pytest.raises(DataFileError, match="no focal track"):
        av2a.load_scenario(d)
    # broken map
    d = _copy_with(tmp_path / "e", table)
    (d / f"log_map_archive_{SID}.json").write_text('{"lane_segments": {"1": {"id": 1}}}')
    with pytest.raises(DataFileError, match=r"log_map_archive_.*malformed lane segment record"):
        av2a.load_scenario(d)


# ------------------------------------------------------------------- reader="av2" (official path)


@pytest.mark.parametrize("centerline", ["json", "midpoint"])
def test_av2_reader_gives_the_same_scene(scene, centerline: str) -> None:
    pytest.importorskip("av2", reason="the av2 extra is not installed (pip install 'fimp[av2]')")
    fast = scene if centerline == "json" else av2a.load_scenario(SAMPLE, centerline=centerline)
    off = av2a.load_scenario(SAMPLE, centerline=centerline, reader="av2")
    # exact equality, no tolerance: both readers keep av2's float64 values and cast headings once
    assert off.equals(fast)
    assert off.agents.track_id.tolist() == fast.agents.track_id.tolist() and len(off.agents) == 38
    assert off.lanes.polyline_id.tolist() == fast.lanes.polyline_id.tolist() and len(off.lanes.polyline_id) == 71


def test_reader_errors(tmp_path: Path, table: pa.Table, monkeypatch) -> None:
    pytest.importorskip("av2", reason="the av2 extra is not installed (pip install 'fimp[av2]')")
    with pytest.raises(ValueError, match="reader must be one of fast, av2"):
        av2a.load_scenario(SAMPLE, reader="pandas")
    # a file av2 cannot read: one line naming the file, as with the fast reader
    d = _copy_with(tmp_path / "a", table.drop_columns(["heading"]))
    with pytest.raises(DataFileError, match=rf"scenario_{SID}.parquet: av2 cannot read the parquet \(KeyError"):
        av2a.load_scenario(d, reader="av2")
    d = _copy_with(tmp_path / "b", table)
    (d / f"log_map_archive_{SID}.json").write_text('{"lane_segments": {"1": {"id": 1}}}')
    with pytest.raises(DataFileError, match=r"log_map_archive_.*: av2 cannot read the map"):
        av2a.load_scenario(d, reader="av2")
    # av2 not installed: the install hint, from the loader and from prepare
    import sys

    for name in [m for m in sys.modules if m == "av2" or m.startswith("av2.")]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"pip install 'fimp\[av2\]'"):
        av2a.load_scenario(SAMPLE, reader="av2")
    from fimp.data.prepare import PrepareError, PrepareOptions, prepare

    root = tmp_path / "root"
    shutil.copytree(SAMPLE, root / "val" / SID)
    o = PrepareOptions(dataset="av2", root=str(root), split="val", out=str(tmp_path / "c"), reader="av2", progress=False)
    with pytest.raises(PrepareError, match=r"pip install 'fimp\[av2\]'"):
        prepare(o)


def test_prepare_cli_reader_av2(tmp_path: Path, scene) -> None:
    pytest.importorskip("av2", reason="the av2 extra is not installed (pip install 'fimp[av2]')")
    from fimp.cli import main
    from fimp.data.cache import SceneCache

    root = tmp_path / "av2"
    shutil.copytree(SAMPLE, root / "val" / SID)  # the released files, unchanged
    for reader in ("av2", "fast"):
        out = tmp_path / f"cache-{reader}"
        argv = ["data", "prepare", "--dataset", "av2", "--root", str(root), "--split", "val", "--out", str(out)]
        argv += ["--workers", "1", "--no-progress"] + (["--reader", reader] if reader == "av2" else [])
        assert main(argv) == 0
        cache = SceneCache(out)
        assert len(cache) == 1 and cache[0].equals(scene)
        assert cache.manifest["extra"]["reader"] == reader  # "fast" is the default
        assert json.loads((out / "summary.json").read_text())["reader"] == reader


@pytest.mark.parametrize("where", ["folder_of_scenarios", "scenario_folder"])
def test_prepare_from_a_folder_without_split_subfolders(tmp_path, where, capsys) -> None:
    """A downloaded scenario (or a folder of them) prepares as it lies; --split only names the output."""
    from fimp.cli import main
    from fimp.data.cache import SceneCache

    root = SAMPLE.parent if where == "folder_of_scenarios" else SAMPLE
    out = tmp_path / "av2"
    assert main(["data", "prepare", "--dataset", "av2", "--root", str(root), "--split", "val", "--out", str(out),
                 "--no-progress"]) == 0
    cache = SceneCache(out)
    assert len(cache) == 1 and cache[0].scene_id == SID and cache[0].num_future == 60
    # a root whose split folders lack the requested one still fails in one line, naming the layouts
    (tmp_path / "ds" / "train").mkdir(parents=True)
    capsys.readouterr()
    assert main(["data", "prepare", "--dataset", "av2", "--root", str(tmp_path / "ds"), "--split", "val",
                 "--out", str(tmp_path / "o2"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no Argoverse 2 scenarios for split 'val'" in err[0]


def test_shipped_sim_av2_scores_the_real_sample_as_its_model_card_says(tmp_path) -> None:
    """`fimp eval --ckpt sim-av2` on the real AV2 scenario reproduces the figures of its registry entry."""
    from fimp import pretrained
    from fimp.cli import main

    if "sim-av2" not in pretrained.available():
        pytest.skip("sim-av2 is not shipped in this checkout")
    card = pretrained.info("sim-av2")["metrics_real_av2_sample"]
    out = tmp_path / "av2"
    assert main(["data", "prepare", "--dataset", "av2", "--root", str(SAMPLE.parent), "--split", "val",
                 "--out", str(out), "--no-progress"]) == 0
    assert main(["eval", "--ckpt", "sim-av2", "--data", str(out), "--json", str(tmp_path / "m.json")]) == 0
    got = json.loads((tmp_path / "m.json").read_text())
    assert got["num_scenes"] == card["num_scenes"] == 1
    for model in ("fimp", "constant_velocity"):
        for key in ("minFDE_6", "minFDE_1", "brierFDE_6", "all_minFDE_6"):
            assert got["models"][model][key] == pytest.approx(card[model][key], abs=1e-3), (model, key)
