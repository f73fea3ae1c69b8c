"""Tests of the SUMO dataset generator (fimp.data.simtraffic). They run SUMO on tiny networks."""

from __future__ import annotations

import json
import stat
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fimp.data.cache import CacheWriter, SceneCache
from fimp.data.scene import ObjectType, TurnDirection
from fimp.data.simtraffic import PRESETS, GridlockError, NoScenarioError, SimError, generate, plan_shards, run_shard
from fimp.data.simtraffic.demand import Demand, VType, write_vtypes
from fimp.data.simtraffic.lanes import extract_lanes
from fimp.data.simtraffic.simulate import SimStats, check_gridlock, parse_statistics, read_tracks, run_sumo
from fimp.data.simtraffic.slicing import SliceConfig, agent_reach, slice_scenes
from fimp.data.simtraffic.sumo_env import binary, run
from fimp.metrics import distance_to_segments

TINY = PRESETS["tiny"]


# --------------------------------------------------------------------------- hand-built networks
def _netconvert(tmp: Path, nodes: str, edges: str, name: str = "hand") -> Path:
    (tmp / f"{name}.nod.xml").write_text(f"<nodes>{nodes}</nodes>")
    (tmp / f"{name}.edg.xml").write_text(f"<edges>{edges}</edges>")
    out = tmp / f"{name}.net.xml"
    run([binary("netconvert"), "-n", tmp / f"{name}.nod.xml", "-e", tmp / f"{name}.edg.xml", "--no-turnarounds",
         "--no-warnings", "-o", out], "netconvert (test)")
    return out


@pytest.fixture(scope="module")
def hand_net(tmp_path_factory) -> Path:
    """W - A(traffic light) - B(priority) - M(lane drop, 2 neighbours) - E, with arms N1/S1 at A and N2 at B."""
    tmp = tmp_path_factory.mktemp("handnet")
    nodes = """
      <node id="W" x="0" y="0"/> <node id="A" x="200" y="0" type="traffic_light"/>
      <node id="B" x="400" y="0" type="priority"/> <node id="M" x="500" y="0" type="priority"/>
      <node id="E" x="700" y="0"/> <node id="N1" x="200" y="200"/> <node id="S1" x="200" y="-200"/>
      <node id="N2" x="400" y="200"/>"""
    pairs = [("W", "A", 1), ("A", "B", 1), ("B", "M", 1), ("M", "E", 2), ("A", "N1", 1), ("A", "S1", 1), ("B", "N2", 1)]
    edges = ""
    for a, b, n in pairs:
        edges += f'<edge id="{a}{b}" from="{a}" to="{b}" numLanes="{n}" speed="13.89"/>'
        edges += f'<edge id="{b}{a}" from="{b}" to="{a}" numLanes="{n}" speed="13.89"/>'
    return _netconvert(tmp, nodes, edges)


def _via_chain(net_file: Path, from_lane: str, to_lane: str) -> list[str]:
    """The internal lanes a connection from_lane -> to_lane passes through (split turns included)."""
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=True)
    lane = net.getLane(from_lane)
    con = [c for c in lane.getOutgoing() if c.getToLane().getID() == to_lane]
    assert con, f"no connection {from_lane} -> {to_lane}"
    chain, via = [], con[0].getViaLaneID()
    while via:
        chain.append(via)
        nxt = [c.getViaLaneID() for c in net.getLane(via).getOutgoing()]
        via = nxt[0] if nxt else ""
    return chain


def _lane_attrs(segs) -> dict[str, tuple[bool, bool, int]]:
    ids = segs.polyline_id[segs.polyline_index]
    out = {}
    for lid in np.unique(ids):
        m = ids == lid
        vals = {(bool(a), bool(b), int(c)) for a, b, c in
                zip(segs.is_intersection[m], segs.has_traffic_control[m], segs.turn_direction[m], strict=True)}
        assert len(vals) == 1, f"lane {lid} has mixed attributes {vals}"
        out[str(lid)] = vals.pop()
    return out


def test_lane_attributes_match_the_hand_built_network(hand_net):
    lanes = extract_lanes(hand_net, max_segment_length=5.0)
    attrs = _lane_attrs(lanes.segments)
    # normal lanes: never intersections, no turn; approaches of the light are controlled
    for lid in ("WA_0", "N1A_0", "S1A_0", "BA_0"):
        assert attrs[lid] == (False, True, int(TurnDirection.NONE)), lid
    for lid in ("AB_0", "AN1_0", "N2B_0", "MB_0", "BM_0", "ME_0", "ME_1"):
        assert attrs[lid] == (False, False, int(TurnDirection.NONE)), lid
    # junction A (traffic light): left / right / straight, all controlled intersection lanes
    expect = {("WA_0", "AN1_0"): TurnDirection.LEFT, ("WA_0", "AS1_0"): TurnDirection.RIGHT,
              ("WA_0", "AB_0"): TurnDirection.NONE, ("BA_0", "AS1_0"): TurnDirection.LEFT}
    for (a, b), turn in expect.items():
        chain = _via_chain(hand_net, a, b)
        assert chain
        for via in chain:  # every piece of a split turn
            assert attrs[via] == (True, True, int(turn)), (a, b, via)
    # junction B (priority, 3 neighbours): intersection, not controlled
    for (a, b), turn in {("AB_0", "BN2_0"): TurnDirection.LEFT, ("N2B_0", "BM_0"): TurnDirection.LEFT,
                         ("N2B_0", "BA_0"): TurnDirection.RIGHT, ("AB_0", "BM_0"): TurnDirection.NONE}.items():
        for via in _via_chain(hand_net, a, b):
            assert attrs[via] == (True, False, int(turn)), (a, b, via)
    # M has only two neighbouring nodes (a lane-count change): its internal lanes are plain road
    for via in _via_chain(hand_net, "BM_0", "ME_0"):
        assert attrs[via][0] is False
    # resampling: no segment longer than 5 m, centerlines are continuous
    seg_len = np.hypot(*(lanes.segments.end - lanes.segments.start).T)
    assert seg_len.max() <= 5.0 + 1e-9
    assert lanes.junction_points.shape == (2, 2)  # A and B only
    assert 2.0 < lanes.passenger_lane_km < 3.5  # 14 one-lane edges of ~200 m (plus ME_1)


# --------------------------------------------------------------------------- one vehicle driving east
@pytest.fixture(scope="module")
def east_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("east").resolve()
    net = _netconvert(tmp, '<node id="a" x="0" y="0"/><node id="b" x="1000" y="0"/>',
                      '<edge id="ab" from="a" to="b" numLanes="1" speed="13.89"/>', "east")
    vt = [VType("carDist0", "passenger", 5.0, {"carFollowModel": "IDM", "accel": "2.6", "decel": "4.5",
                                                 "speedDev": "0"})]
    write_vtypes(vt, tmp / "vt.add.xml")
    (tmp / "r.rou.xml").write_text('<routes><vehicle id="v0" type="carDist" depart="0" departSpeed="5">'
                                   '<route edges="ab"/></vehicle></routes>')
    demand = Demand(tmp / "vt.add.xml", [tmp / "r.rou.xml"], max_vehicles=10, max_persons=0, vtypes=vt)
    fcd, pfcd, stats = run_sumo(net, demand, tmp, warmup_s=1.0, end_s=21.0, seed=1)
    tracks = read_tracks(fcd, pfcd, demand, begin=1.0, num_steps=200)
    return net, fcd, tracks, stats


def test_vehicle_driving_east_has_heading_zero_and_centre_position(east_run):
    import pyarrow.parquet as pq

    net, fcd, tracks, stats = east_run
    assert stats.inserted == 1 and stats.teleports == 0
    assert list(tracks.ids) == ["v0"] and tracks.object_type[0] == ObjectType.VEHICLE
    v = tracks.valid[0]
    assert v.sum() > 100
    np.testing.assert_allclose(tracks.heading[0, v], 0.0, atol=1e-4)
    raw = pq.read_table(fcd).to_pandas()
    raw = raw[raw["timestep_time"] >= 1.0 - 1e-9]
    steps = np.rint((raw["timestep_time"].to_numpy() - 1.0) / 0.1).astype(int)
    # SUMO reports the front bumper: the centre is half the vehicle length (5 m) behind it
    np.testing.assert_allclose(tracks.position[0, steps, 0], raw["vehicle_x"].to_numpy() - 2.5, atol=1e-6)
    # the lane centerline: one 3.2 m lane right of the edge line
    lane_y = extract_lanes(net).segments.start[:, 1]
    np.testing.assert_allclose(tracks.position[0, v, 1], lane_y[0], atol=1e-6)
    assert abs(lane_y[0] + 1.6) < 1e-6
    # moving east at the reported speed
    dx = np.diff(tracks.position[0, v, 0])
    assert (dx >= -1e-9).all()
    sp = tracks.speed[0, v]
    np.testing.assert_allclose(dx, 0.1 * sp[1:], atol=0.05)


def test_fcd_rows_of_empty_time_steps_are_ignored(east_run, tmp_path):
    """SUMO writes a row with null fields for a time step with no agent of a kind (person FCD
    once every pedestrian has left); such rows must not crash the reader or add an agent."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    net, fcd, tracks, _ = east_run
    table = pq.read_table(fcd)
    empty = {c: pa.nulls(3, type=table.schema.field(c).type) for c in table.schema.names if c != "timestep_time"}
    empty["timestep_time"] = pa.array([5.0, 25.0, 30.0], type=table.schema.field("timestep_time").type)
    holes = pa.concat_tables([table, pa.table(empty).select(table.schema.names)])
    pq.write_table(holes, tmp_path / "holes.parquet")
    demand = Demand(Path(), [], max_vehicles=10, max_persons=0,
                    vtypes=[VType("carDist0", "passenger", 5.0, {})])
    again = read_tracks(tmp_path / "holes.parquet", None, demand, begin=1.0, num_steps=200)
    assert list(again.ids) == list(tracks.ids) == ["v0"]
    np.testing.assert_array_equal(again.valid, tracks.valid)
    np.testing.assert_allclose(again.position, tracks.position)
    # a file of empty time steps only holds no agent
    pq.write_table(pa.table(empty).select(table.schema.names), tmp_path / "only-holes.parquet")
    assert len(read_tracks(tmp_path / "only-holes.parquet", None, demand, begin=1.0, num_steps=200).ids) == 0


def test_a_lonely_vehicle_gives_no_scenario(east_run):
    net, _, tracks, _ = east_run
    with pytest.raises(NoScenarioError, match="no valid scenario"):
        slice_scenes(tracks, extract_lanes(net), SliceConfig(), np.random.default_rng(0), "x", "east")


# --------------------------------------------------------------------------- the shard pipeline on a tiny preset
def _tiny_job(tmp: Path, seed: int = 3):
    jobs = plan_shards(replace(TINY, scenes=12), 20, 30, seed, tmp)
    return jobs[0]


@pytest.fixture(scope="module")
def tiny_shard(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("shard")
    job = _tiny_job(tmp)
    res = run_shard(job)
    assert res.skipped is None, res.skipped
    return job, res, tmp


def test_tiny_shard_scenes_are_physical(tiny_shard):
    job, res, tmp = tiny_shard
    assert 1 <= len(res.scenes) <= job.max_scenes
    assert not any(tmp.iterdir()), "temporary files left behind"
    for s in res.scenes:
        s.validate(20, 30)
        a = s.agents
        assert s.source == "sumo" and s.dt == pytest.approx(0.1)
        fi = s.focal_index
        assert a.valid[fi].all(), "the focal agent must be observed over all 50 steps"
        assert a.object_type[fi] == ObjectType.VEHICLE
        assert (a.heading_valid == a.valid).all()
        both = a.valid[:, 1:] & a.valid[:, :-1]
        step = np.hypot(*(a.position[:, 1:] - a.position[:, :-1]).transpose(2, 0, 1))
        # 16.67 m/s * speedFactor 1.3 = 21.7 m/s -> 2.2 m per step; a teleport jumps far more
        assert step[both].max(initial=0) < 3.0, s.scene_id
        # no gaps inside a track: valid steps are one contiguous run
        for row in a.valid:
            idx = np.flatnonzero(row)
            assert idx[-1] - idx[0] + 1 == len(idx), s.scene_id
        # heading agrees with the direction of motion of moving vehicles (median over the scene)
        d = a.position[:, 1:] - a.position[:, :-1]
        mv = both & (step > 0.3)
        if mv.any():
            err = np.abs(np.angle(np.exp(1j * (np.arctan2(d[..., 1], d[..., 0]) - a.heading[:, 1:]))))[mv]
            assert np.median(err) < np.radians(3)
        # AV: another fully observed vehicle; scored agents are fully observed
        if s.av_index is not None:
            assert s.av_index != fi and a.valid[s.av_index].all()
        assert a.is_scored[fi] and (a.valid[a.is_scored].all(axis=1)).all()
        # agents come within 100 m of the focal's current position; lanes lie within 100 m of it or
        # within the reach of an agent observed now (generator version 4), which covers where they end
        p0 = a.position[fi, s.current_step]
        mids = 0.5 * (s.lanes.start + s.lanes.end)
        now = a.valid[:, s.current_step]
        near_focal = np.hypot(*(mids - p0).T) <= 100.0 + 1e-6
        reach = agent_reach(np.full(now.sum(), 40.0), 3.0, 2.0, 10.0)  # 40 m/s is faster than any SUMO car here
        near_agent = (np.hypot(*(mids[:, None] - a.position[now, s.current_step][None]).transpose(2, 0, 1))
                      <= reach[None] + 1e-6).any(1)
        assert len(s.lanes) > 0 and (near_focal | near_agent).all()
        dist = np.where(a.valid, np.hypot(*(a.position - p0).transpose(2, 0, 1)), np.inf)
        assert (dist.min(axis=1) <= 100.0 + 1e-6).all()
        end = a.position[a.is_scored, -1]
        d_end = distance_to_segments(end[None], s.lanes.start[None], s.lanes.end[None],
                                     np.ones((1, len(s.lanes)), bool))[0]
        assert (d_end <= 2.5).mean() >= 0.95, (s.scene_id, d_end)
    assert res.stats["scenes"] == len(res.scenes)


def test_same_seed_same_scenes_other_seed_differs(tiny_shard, tmp_path):
    job, res, _ = tiny_shard
    again = run_shard(replace(job, workroot=str(tmp_path)))
    assert len(again.scenes) == len(res.scenes)
    assert all(a.equals(b) for a, b in zip(res.scenes, again.scenes, strict=True))
    other = run_shard(replace(job, seed=job.seed + 1, workroot=str(tmp_path)))
    assert not (len(other.scenes) == len(res.scenes)
                and all(a.equals(b) for a, b in zip(res.scenes, other.scenes, strict=True)))


def test_max_agents_keeps_the_focal_the_av_and_the_nearest(tiny_shard, tmp_path):
    job, res, _ = tiny_shard
    capped = run_shard(replace(job, preset=replace(job.preset, max_agents=3), workroot=str(tmp_path)))
    full = {sc.scene_id: sc for sc in res.scenes}
    assert capped.scenes and max(len(sc.agents) for sc in res.scenes) > 3
    for sc in capped.scenes:
        ref = full[sc.scene_id]  # the same focal choice: the cap only trims the agent list
        n = min(3, len(ref.agents))
        assert len(sc.agents) == n
        assert list(sc.agents.track_id) == list(ref.agents.track_id[:n])
        assert sc.agents.is_focal[0] and (ref.av_index is None or sc.av_index == ref.av_index)


def test_simulator_scenes_round_trip_through_the_cache(tiny_shard, tmp_path):
    _, res, _ = tiny_shard
    w = CacheWriter(tmp_path / "c", "sumo", 20, 30)
    w.write("k", res.scenes)
    w.finalize()
    back = list(SceneCache(tmp_path / "c"))
    assert len(back) == len(res.scenes)
    assert all(a.equals(b) for a, b in zip(res.scenes, back, strict=True))


def test_generate_writes_splits_summary_and_resumes(tmp_path):
    out = tmp_path / "sim"
    s = generate(out, TINY, scenes=6, workers=1, seed=5, progress=False)
    assert set(s["scenes"]) == {"train", "val", "test", "total"}
    for split in ("train", "val", "test"):
        c = SceneCache(out / split)
        assert len(c) == s["scenes"][split] >= 1
        assert c.num_history == 20 and c.num_future == 30 and c.source == "sumo"
    ids = [sc.scene_id for split in ("train", "val", "test") for sc in SceneCache(out / split)]
    assert len(set(ids)) == len(ids)
    # splits come from different networks
    cities = {split: {sc.city for sc in SceneCache(out / split)} for split in ("train", "val", "test")}
    assert not (cities["train"] & cities["val"]) and not (cities["train"] & cities["test"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenes"]["total"] == s["scenes"]["total"] == len(ids)
    assert set(summary["focal_categories"]) == {"junction", "queue", "turning", "braking", "following"}
    assert summary["agents_per_scene"]["p50"] > 1 and summary["lanes_per_scene"]["p50"] > 10
    # agents per scene per split and the share of scenes where top-10 has to choose, from the caches
    for split in ("train", "val", "test"):
        n = np.asarray([len(sc.agents) for sc in SceneCache(out / split)])
        got = summary["agents_per_scene_by_split"][split]
        assert got["p50"] == float(np.median(n)) and got["max"] == int(n.max())
        assert got["share_more_than_11"] == round(float((n > 11).mean()), 4)
    n_all = np.asarray([len(sc.agents) for split in ("train", "val", "test") for sc in SceneCache(out / split)])
    assert summary["agents_per_scene"]["share_more_than_11"] == round(float((n_all > 11).mean()), 4)
    # the settings are recorded: generator version and every preset field (the data fingerprint reads them)
    assert summary["generator_version"] == 4 and summary["preset_settings"]["radius"] == TINY.radius
    assert summary["generation_time_s"]["cpu_sum_over_shards"] > 0
    for split in ("train", "val", "test"):  # every focal has exactly one primary category
        assert sum(summary["focal_primary_category_by_split"][split].values()) == pytest.approx(1.0, abs=1e-3)
    assert not (out / ".sim-work").exists()
    shard = next((out / "train").glob("shard-*.npz"))
    mtime = shard.stat().st_mtime_ns
    s2 = generate(out, TINY, scenes=6, workers=1, seed=5, progress=False)  # resumes: nothing to redo
    assert shard.stat().st_mtime_ns == mtime and s2["scenes"] == s["scenes"]
    assert s2["generation_time_s"]["wall"] == s["generation_time_s"]["wall"] > 0
    with pytest.raises(SimError, match="other settings"):
        generate(out, TINY, scenes=6, workers=1, seed=6, progress=False)
    # --splits test: only the test networks, the same scenes as the whole dataset's test split
    alone = tmp_path / "test-only"
    s3 = generate(alone, TINY, scenes=6, workers=1, seed=5, progress=False, splits=["test"])
    assert s3["scenes"]["test"] == s["scenes"]["test"] and s3["scenes"]["train"] == s3["scenes"]["val"] == 0
    assert s3["splits_generated"] == ["test"] and s["splits_generated"] == ["train", "val", "test"]
    assert not (alone / "train").exists() and not (alone / "val").exists()
    assert all(x.equals(y) for x, y in zip(SceneCache(out / "test"), SceneCache(alone / "test"), strict=True))
    with pytest.raises(SimError, match="unknown split"):
        generate(alone, TINY, scenes=6, workers=1, seed=5, progress=False, splits=["tset"])


def test_bench_dense_preset_is_denser_and_recorded_in_the_config():
    from fimp.data.simtraffic.pipeline import _config

    dense, bench = PRESETS["bench-dense"], PRESETS["bench"]
    assert dense.radius > bench.radius and dense.density_scale > 1.0 and dense.net_size == "dense"
    cfg = _config(dense, 0, "av1")["preset"]
    assert cfg["name"] == "bench-dense" and cfg["density_scale"] == dense.density_scale
    assert cfg["radius"] == dense.radius and cfg["net_size"] == "dense"
    # a preset at the old default leaves the new field out, so folders written before it still resume
    assert "density_scale" not in _config(bench, 0, "av1")["preset"]
    assert _config(replace(bench, density_scale=1.5), 0, "av1") != _config(bench, 0, "av1")


def test_bench_wide_preset_spreads_its_scenes_over_more_networks():
    wide, bench = PRESETS["bench-wide"], PRESETS["bench"]
    n_wide = {s: sum(j.split == s for j in plan_shards(wide, 20, 30, 7)) for s in ("train", "val", "test")}
    n_bench = {s: sum(j.split == s for j in plan_shards(bench, 20, 30, 0)) for s in ("train", "val", "test")}
    # ~2.4x the networks of bench for 60% of its scenes: ~4x fewer scenes per network
    assert n_wide == {"train": 89, "val": 12, "test": 12} and n_bench == {"train": 38, "val": 5, "test": 5}
    per_net_wide = wide.scenes * 0.8 / n_wide["train"]
    per_net_bench = bench.scenes * 0.8 / n_bench["train"]
    assert per_net_bench / per_net_wide > 3.5
    # the same network drawing and recording rate: only the shard plan changes
    assert (wide.net_size, wide.radius, wide.max_vehicles) == (bench.net_size, bench.radius, bench.max_vehicles)


def test_dense_networks_have_more_lanes_and_an_unknown_size_is_refused():
    from fimp.data.simtraffic.network import random_net_spec

    dense = [random_net_spec(np.random.default_rng(i), 1, size="dense") for i in range(40)]
    normal = [random_net_spec(np.random.default_rng(i), 1) for i in range(40)]
    assert {s.lanes for s in dense} == {2, 3} and 1 in {s.lanes for s in normal}
    assert [s.kind for s in dense] == [s.kind for s in normal]  # same layout draw, busier roads
    with pytest.raises(ValueError, match="unknown network size 'huge'"):
        random_net_spec(np.random.default_rng(0), 1, size="huge")


def test_density_scale_raises_the_vehicle_cap(tmp_path):
    from fimp.data.simtraffic.demand import build_demand
    from fimp.data.simtraffic.network import build_network, random_net_spec

    spec = random_net_spec(np.random.default_rng(0), 7, size="tiny")
    net = build_network(spec, tmp_path)
    km = extract_lanes(net).passenger_lane_km
    caps = [build_demand(spec, net, km, 30.0, tmp_path, np.random.default_rng(1), 1, density_scale=f).max_vehicles
            for f in (1.0, 2.0)]
    assert caps[1] == pytest.approx(2 * caps[0], abs=1)


def test_av2_horizon_plans_longer_scenes():
    jobs = plan_shards(PRESETS["demo"], 50, 60, 0)
    assert {j.num_history for j in jobs} == {50} and {j.num_future for j in jobs} == {60}
    assert len(jobs) > len(plan_shards(PRESETS["demo"], 20, 30, 0))


# --------------------------------------------------------------------------- errors
def test_unwritable_output_folder_is_a_clear_error(tmp_path, capsys):
    from fimp.cli import main

    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(SimError, match="cannot write to output folder"):
        generate(blocker / "out", TINY, progress=False)
    assert main(["data", "sim", "--out", str(blocker / "out"), "--scenes", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write to output folder" in err[0]


def test_missing_or_broken_sumo_is_a_clear_error(tmp_path, monkeypatch):
    from fimp.data.simtraffic.sumo_env import sumo_version

    monkeypatch.setenv("FIMP_SUMO_HOME", str(tmp_path / "nowhere"))
    with pytest.raises(SimError, match="SUMO binary .* not found"):
        sumo_version()
    home = tmp_path / "broken"
    (home / "bin").mkdir(parents=True)
    fake = home / "bin" / "sumo"
    fake.write_text("#!/bin/sh\necho 'segmentation fault' >&2\nexit 139\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("FIMP_SUMO_HOME", str(home))
    with pytest.raises(SimError, match="sumo failed with exit code 139: segmentation fault"):
        generate(tmp_path / "out", TINY, progress=False)
    assert not list((tmp_path / "out").glob("*/shard-*.npz"))


def test_sumo_programs_are_limited_by_cpu_time_not_wall_time():
    # a busy loop is stopped after its CPU seconds; a sleeping child (a niced job waiting for a core
    # looks the same to a wall clock) is not
    with pytest.raises(SimError, match="spin: sh used more than 1 CPU seconds and was stopped"):
        run(["/bin/sh", "-c", "while :; do :; done"], "spin", timeout=1)
    assert run(["/bin/sh", "-c", "sleep 2; echo done"], "sleep", timeout=1).strip() == "done"


def test_gridlock_detection(tmp_path):
    xml = tmp_path / "stats.xml"
    xml.write_text('<statistics><vehicles loaded="300" inserted="200" running="150" waiting="90"/>'
                   '<teleports total="60" jam="50" yield="10" wrongLane="0"/></statistics>')
    st = parse_statistics(xml)
    assert st == SimStats(loaded=300, inserted=200, running=150, waiting=90, teleports=60, teleports_jam=50,
                          teleports_yield=10)
    with pytest.raises(GridlockError, match="gridlock: 60 teleports"):
        check_gridlock(st, max_vehicles=200)
    check_gridlock(replace(st, teleports=3), max_vehicles=200)  # a few teleports are fine
    with pytest.raises(GridlockError, match="could be inserted"):
        check_gridlock(replace(st, teleports=0, inserted=10), max_vehicles=200)


def test_pedestrians_and_cyclists_on_a_network_with_sidewalks(tmp_path):
    job = plan_shards(replace(TINY, peds_bikes_share=1.0, scenes=12), 20, 30, 3, tmp_path)[0]
    res = run_shard(job)
    assert res.skipped is None and res.stats["network"]["peds_bikes"]
    types = np.concatenate([s.agents.object_type for s in res.scenes])
    assert (types == ObjectType.PEDESTRIAN).any() and (types == ObjectType.CYCLIST).any()
    for s in res.scenes:
        a = s.agents
        assert a.object_type[s.focal_index] == ObjectType.VEHICLE
        for kind, limit in ((ObjectType.PEDESTRIAN, 1.0), (ObjectType.CYCLIST, 1.0)):
            m = a.object_type == kind
            both = a.valid[m][:, 1:] & a.valid[m][:, :-1]
            step = np.hypot(*(a.position[m][:, 1:] - a.position[m][:, :-1]).transpose(2, 0, 1))
            assert step[both].max(initial=0) < limit, (s.scene_id, kind)
