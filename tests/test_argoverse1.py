"""Argoverse 1 adapter: map XML parsing, lane queries, sequence CSVs, errors.

The fixtures are written here, by hand, in the released format (header, column order,
nodes before ways, tag attributes k then v), independently of the code under test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fimp.data import argoverse1 as av1
from fimp.data.prepare import DataFileError
from fimp.data.scene import LaneType, ObjectType, TurnDirection

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
T0 = 315969629.0189

# lane id -> (start xy, end xy, has_traffic_control, is_intersection, turn, l_nb, r_nb, preds, succs)
LANES = {
    9604854: ((0.0, 0.0), (45.0, 0.0), "False", "False", "NONE", "9604855", "None", [], [9604856]),
    9604855: ((0.0, 3.8), (45.0, 3.8), "True", "True", "LEFT", "None", "9604854", [1234], []),
    9604856: ((45.0, 0.0), (60.0, 20.0), "False", "True", "RIGHT", "None", "None", [9604854], []),
    9604857: ((0.0, 80.0), (40.0, 80.0), "False", "False", "NONE", "None", "None", [], []),  # 80 m away
    9604858: ((500.0, 500.0), (540.0, 500.0), "False", "False", "NONE", "None", "None", [], []),  # far
}


def centerline(lane_id: int, n: int = 10) -> np.ndarray:
    s, e = (np.asarray(p) for p in LANES[lane_id][:2])
    return s + np.linspace(0.0, 1.0, n)[:, None] * (e - s)


def write_map(folder: Path, city: str = "MIA", city_id: int = 10316, lanes: dict = LANES) -> Path:
    """A pruned vector map in the released XML layout: all nodes first, then the ways."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["<ArgoverseVectorMap>"]
    node = 0
    way_nodes = {}
    for lid in lanes:
        refs = []
        for x, y in centerline(lid):
            lines.append(f'  <node id="{node}" x="{x:.4f}" y="{y:.4f}" />')
            refs.append(node)
            node += 1
        way_nodes[lid] = refs
    for lid, (_, _, htc, inter, turn, lnb, rnb, preds, succs) in lanes.items():
        lines.append(f'  <way lane_id="{lid}">')
        lines.append(f'    <tag k="has_traffic_control" v="{htc}" />')
        lines.append(f'    <tag k="turn_direction" v="{turn}" />')
        lines.append(f'    <tag k="is_intersection" v="{inter}" />')
        lines.append(f'    <tag k="l_neighbor_id" v="{lnb}" />')
        lines.append(f'    <tag k="r_neighbor_id" v="{rnb}" />')
        for r in way_nodes[lid]:
            lines.append(f'    <nd ref="{r}" />')
        for p in preds:
            lines.append(f'    <tag k="predecessor" v="{p}" />')
        for s in succs:
            lines.append(f'    <tag k="successor" v="{s}" />')
        lines.append("  </way>")
    lines.append("</ArgoverseVectorMap>")
    path = folder / f"pruned_argoverse_{city}_{city_id}_vector_map.xml"
    path.write_text("\n".join(lines) + "\n")
    return path


AGENT_ID = "00000000-0000-0000-0000-000000008206"
AV_ID = "00000000-0000-0000-0000-000000000000"


def sequence_rows(num_steps: int = 50, city: str = "MIA", seed: int = 0) -> list[tuple]:
    """Rows (t, track, type, x, y, city) grouped by timestamp, as in the released files.

    Tracks: AGENT drives along lane 9604854 (x = 1 m/step from 0), AV along 9604855,
    OTHERS "gap" misses steps 5-7, "late" appears at step 10, "futureonly" only after step 25.
    """
    rng = np.random.default_rng(seed)
    ts = T0 + 0.1 * np.arange(num_steps) + rng.uniform(-0.004, 0.004, num_steps)  # not exact 0.1 s
    rows = []
    for k, t in enumerate(ts):
        rows.append((t, "00000000-0000-0000-0000-000000000011", "OTHERS", 2.0, -3.0 + 0.1 * k, city))
        rows.append((t, AGENT_ID, "AGENT", 1.0 * k, 0.2, city))
        rows.append((t, AV_ID, "AV", 0.5 * k, 3.8, city))
        if not 5 <= k <= 7:
            rows.append((t, "00000000-0000-0000-0000-0000000000aa", "OTHERS", 10.0 + 0.5 * k, 5.0, city))
        if k >= 10:
            rows.append((t, "00000000-0000-0000-0000-0000000000bb", "OTHERS", 30.0, 1.0 + 0.2 * k, city))
        if k >= 25:
            rows.append((t, "00000000-0000-0000-0000-0000000000cc", "OTHERS", 20.0, 20.0, city))
    return rows


def write_sequence(path: Path, rows: list[tuple]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n" + "".join(
        f"{float(t)!r},{tid},{ty},{float(x)!r},{float(y)!r},{c}\n" for t, tid, ty, x, y, c in rows
    )
    path.write_text(text)
    return path


@pytest.fixture()
def city_map(tmp_path: Path) -> av1.CityMap:
    return av1.parse_vector_map(write_map(tmp_path / "map_files"))


def test_parse_map_lane_attributes(city_map: av1.CityMap) -> None:
    m = city_map
    assert m.city == "MIA" and len(m) == 5
    assert m.lane_id.tolist() == sorted(LANES)
    k = m.index_of(9604855)
    assert bool(m.has_traffic_control[k]) and bool(m.is_intersection[k])
    assert m.turn_direction[k] == TurnDirection.LEFT
    assert m.turn_direction[m.index_of(9604856)] == TurnDirection.RIGHT
    assert m.l_neighbor_id[k] == -1 and m.r_neighbor_id[k] == 9604854
    assert m.l_neighbor_id[m.index_of(9604854)] == 9604855
    # predecessors / successors: lists in file order, [] (not None) when absent; unknown ids kept
    assert m.predecessors[k] == [1234] and m.successors[k] == []
    assert m.successors[m.index_of(9604854)] == [9604856]
    assert m.predecessors[m.index_of(9604858)] == [] and m.successors[m.index_of(9604858)] == []
    assert m.index_of(1234) is None
    np.testing.assert_allclose(m.centerline(m.index_of(9604856)), centerline(9604856), atol=1e-4)


def test_radius_queries_and_segments(city_map: av1.CityMap) -> None:
    m = city_map
    near = m.lane_id[m.lanes_within(np.array([[10.0, 1.0]]), 50.0)].tolist()
    assert near == [9604854, 9604855, 9604856]
    wide = m.lane_id[m.lanes_within(np.array([[10.0, 1.0]]), 100.0)].tolist()
    assert wide == [9604854, 9604855, 9604856, 9604857]
    both = m.lane_id[m.lanes_within(np.array([[10.0, 1.0], [520.0, 505.0]]), 10.0)].tolist()
    assert both == [9604854, 9604855, 9604858]
    assert len(m.lanes_within(np.array([[-300.0, -300.0]]), 50.0)) == 0
    seg = m.segments(m.lanes_within(np.array([[10.0, 1.0]]), 50.0))
    assert len(seg) == 27 and len(seg.polyline_id) == 3  # 9 segments per 10-point centerline
    np.testing.assert_allclose(seg.end[:-1][seg.polyline_index[:-1] == seg.polyline_index[1:]],
                               seg.start[1:][seg.polyline_index[:-1] == seg.polyline_index[1:]])
    i55 = list(seg.polyline_id).index("9604855")
    rows = seg.polyline_index == i55
    assert seg.has_traffic_control[rows].all() and seg.is_intersection[rows].all()
    assert (seg.turn_direction[rows] == TurnDirection.LEFT).all()
    assert (seg.lane_type == LaneType.VEHICLE).all()


def test_map_errors(tmp_path: Path) -> None:
    bad = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    bad.write_text('<ArgoverseVectorMap>\n<way lane_id="1"><tag k="has_traffic_control" v="False" />'
                   '<tag k="turn_direction" v="NONE" /><tag k="is_intersection" v="False" />'
                   '<nd ref="0" /><nd ref="1" /></way>\n<node id="0" x="0" y="0" /><node id="1" x="1" y="0" />\n'
                   "</ArgoverseVectorMap>\n")
    with pytest.raises(av1.MapError, match="node 0.*nodes must come first"):
        av1.parse_vector_map(bad)
    bad.write_text('<ArgoverseVectorMap><node id="0" x="0" y="0" /><way lane_id="1">'
                   '<tag k="has_traffic_control" v="yes" /></way></ArgoverseVectorMap>')
    with pytest.raises(av1.MapError, match="has_traffic_control must be 'True' or 'False'"):
        av1.parse_vector_map(bad)
    bad.write_text('<ArgoverseVectorMap><node id="0" x="0" y="0" /><area /></ArgoverseVectorMap>')
    with pytest.raises(av1.MapError, match="unexpected element <area>"):
        av1.parse_vector_map(bad)


def test_find_map_dir(tmp_path: Path) -> None:
    write_map(tmp_path / "map_files")
    (tmp_path / "argoverse" / "train" / "data").mkdir(parents=True)
    assert av1.find_map_dir(tmp_path / "argoverse") == tmp_path / "map_files"  # in the parent
    with pytest.raises(av1.MapError, match="--map-dir"):
        av1.find_map_dir(tmp_path / "argoverse", tmp_path / "argoverse")


def test_sequence_to_scene(tmp_path: Path) -> None:
    write_map(tmp_path / "map_files")
    csv = write_sequence(tmp_path / "train" / "data" / "2645.csv", sequence_rows())
    scene = av1.load_sequence(csv, tmp_path / "map_files")
    a = scene.agents
    assert (scene.scene_id, scene.source, scene.city) == ("2645", "av1", "MIA")
    assert (scene.num_history, scene.num_future, scene.dt) == (20, 30, 0.1)
    # future-only track dropped; focal first, AV second; ids stay strings
    assert len(a) == 5 and "00000000-0000-0000-0000-0000000000cc" not in a.track_id
    assert a.track_id[0] == AGENT_ID and a.track_id[1] == AV_ID
    assert a.is_focal.tolist() == [True, False, False, False, False]
    assert a.is_scored.tolist() == a.is_focal.tolist()
    assert a.is_av.tolist() == [False, True, False, False, False]
    assert a.object_type.tolist() == [ObjectType.VEHICLE] * 2 + [ObjectType.UNKNOWN] * 3
    assert a.position.dtype == np.float64 and not a.heading_valid.any()
    assert a.valid[:2].all()
    gap = list(a.track_id).index("00000000-0000-0000-0000-0000000000aa")
    assert a.valid[gap].sum() == 47 and not a.valid[gap, 5:8].any()
    assert (a.position[gap, 5:8] == 0).all()
    late = list(a.track_id).index("00000000-0000-0000-0000-0000000000bb")
    assert np.flatnonzero(a.valid[late])[0] == 10
    np.testing.assert_allclose(a.position[0, 37], [37.0, 0.2])  # step = rank of the timestamp
    np.testing.assert_allclose(a.position[late, 12], [30.0, 3.4])
    # lanes: 50 m around every current agent, 100 m around focal/AV -> 9604857 (80 m) in, 9604858 out
    assert sorted(scene.lanes.polyline_id.tolist()) == ["9604854", "9604855", "9604856", "9604857"]
    assert len(scene.lanes) == 36
    assert scene.predictable()[0] and scene.has_future


def test_lane_radius_is_configurable(tmp_path: Path) -> None:
    m = av1.parse_vector_map(write_map(tmp_path / "map_files"))
    rows = av1.read_sequence(write_sequence(tmp_path / "1.csv", sequence_rows()))
    assert len(rows) == len(sequence_rows()) and rows.city == "MIA"
    scene = av1.sequence_to_scene(rows, "1", m, focal_lane_radius=50.0)
    assert "9604857" not in scene.lanes.polyline_id.tolist()


def test_test_split_has_no_future(tmp_path: Path) -> None:
    write_map(tmp_path / "map_files")
    csv = write_sequence(tmp_path / "test_obs" / "data" / "7.csv", sequence_rows(num_steps=20))
    scene = av1.load_sequence(csv, tmp_path / "map_files")
    assert (scene.num_history, scene.num_future) == (20, 30)
    assert scene.agents.valid.shape[1] == 50
    assert not scene.has_future and not scene.agents.valid[:, 20:].any()
    assert scene.agents.valid[0, :20].all()


def test_focal_selection_and_errors(tmp_path: Path) -> None:
    rows = sequence_rows()
    # no AGENT
    p = write_sequence(tmp_path / "noagent.csv", [r if r[2] != "AGENT" else (*r[:2], "OTHERS", *r[3:]) for r in rows])
    with pytest.raises(DataFileError, match=r"noagent\.csv: expected exactly one AGENT"):
        av1.load_sequence(p, None)
    # two AGENTs
    p = write_sequence(tmp_path / "two.csv", [r if r[2] != "AV" else (*r[:2], "AGENT", *r[3:]) for r in rows])
    with pytest.raises(DataFileError, match="found 2"):
        av1.load_sequence(p, None)
    # wrong columns
    p = tmp_path / "cols.csv"
    p.write_text("TIMESTAMP,TRACK,OBJECT_TYPE,X,Y,CITY_NAME\n1.0,a,AGENT,0,0,MIA\n")
    with pytest.raises(DataFileError, match=r"cols\.csv: missing column\(s\) TRACK_ID"):
        av1.read_sequence_csv(p)
    # truncated in the middle of a line
    full = write_sequence(tmp_path / "full.csv", rows).read_text()
    p = tmp_path / "trunc.csv"
    p.write_text(full[: len(full) // 2].rsplit(",", 2)[0])
    with pytest.raises(DataFileError, match=r"trunc\.csv: cannot parse CSV \(.*Expected 6 columns"):
        av1.load_sequence(p, None)
    # non-finite value
    p = write_sequence(tmp_path / "nan.csv", [(*r[:3], float("nan"), *r[4:]) if i == 3 else r for i, r in enumerate(rows)])
    with pytest.raises(DataFileError, match=r"nan\.csv: column X has missing or non-finite"):
        av1.load_sequence(p, None)
    # empty file
    p = tmp_path / "empty.csv"
    p.write_text("")
    with pytest.raises(DataFileError, match=r"empty\.csv: cannot parse CSV"):
        av1.load_sequence(p, None)
    # wrong number of timestamps
    p = write_sequence(tmp_path / "short.csv", [r for r in rows if r[0] < T0 + 3.0])
    with pytest.raises(DataFileError, match="30 distinct timestamps; expected 50"):
        av1.load_sequence(p, None)


def test_released_column_layout_sample() -> None:
    path = SHARED / "argoverse1" / "forecasting_sample" / "0.csv"
    if not path.exists():
        pytest.skip(f"shared sample data not found at {path} (expected ../shared/data next to the repo)")
    df = av1.read_sequence_csv(path)
    assert list(df.columns) == list(av1.CSV_COLUMNS)
    assert len(df) == 6 and df["X"].dtype == np.float64 and df["TIMESTAMP"].dtype == np.float64
    agent = df[df["OBJECT_TYPE"] == "AGENT"]
    assert agent["TRACK_ID"].unique().tolist() == [AGENT_ID]
    np.testing.assert_array_equal(agent[["X", "Y"]].to_numpy(), [[10.0, 5.0], [10.0, 10.0]])
    assert df["CITY_NAME"].unique().tolist() == ["MIA"]
    assert df.loc[df["OBJECT_TYPE"] == "AV", "TRACK_ID"].unique().tolist() == [AV_ID]
    # only two timestamps: not a forecasting sequence, and the error says so
    with pytest.raises(DataFileError, match=r"0\.csv: has 2 distinct timestamps; expected 50"):
        av1.load_sequence(path, None)
