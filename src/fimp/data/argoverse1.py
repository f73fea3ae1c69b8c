"""Argoverse 1 motion forecasting, read as released (CSV sequences + the vector-map XML).

Layout (see ``docs/data.md`` and the project's data-formats notes)::

    <root>/train/data/<seq_id>.csv       50 timestamps (20 history + 30 future)
    <root>/val/data/<seq_id>.csv         50 timestamps
    <root>/test_obs/data/<seq_id>.csv    20 timestamps (observed part only)
    map_files/pruned_argoverse_{MIA_10316,PIT_10314}_vector_map.xml
                                         under <root>, its parent, or ``map_dir``

The official ``argoverse`` API is not on PyPI, so the XML is parsed here (nodes first, then
ways, exactly the official one-pass rules) once per city and process, into a
:class:`CityMap` with a KD-tree over all centerline vertices for radius queries.

Decisions (documented in ``docs/data.md``):

* **Steps** are the rank of each row's timestamp among the file's sorted unique timestamps
  (never ``(t - t0) / 0.1``). 50 unique timestamps give a full sequence; 20 an observation-only
  (test) sequence whose 30 future steps are all invalid. Anything else is an error.
* **Roles**: ``AGENT`` is the focal agent and the only scored one; ``AV`` is the ego track;
  ``OTHERS`` are context. Track ids stay strings. Future-only tracks are dropped.
* **Object types**: AV1 has no classes. ``AGENT`` and ``AV`` are vehicles by construction of
  the dataset, so they get ``VEHICLE``; ``OTHERS`` (cars, pedestrians, cyclists, ...) get
  ``UNKNOWN``.
* **Headings**: AV1 has none, so ``heading_valid`` is all False (the feature builder estimates
  headings from motion).
* **Lanes**: every lane with a centerline vertex within :data:`FOCAL_LANE_RADIUS` (100 m, L2)
  of the focal or the AV current position (the model's future-interaction region), plus every
  lane with a vertex within :data:`AGENT_LANE_RADIUS` (50 m, L2) of any agent observed at the
  current step (the history agent-lane radius; HiVT uses an L-inf box of 50 m around every
  actor). Each centerline of P points gives P - 1 segments (9 from the released 10).
"""

from __future__ import annotations

import re
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from fimp.data.errors import DataFileError
from fimp.data.scene import AgentTracks, LaneSegments, LaneType, ObjectType, Scene, SceneError, TurnDirection

__all__ = [
    "NUM_HISTORY",
    "NUM_FUTURE",
    "DT",
    "AGENT_LANE_RADIUS",
    "FOCAL_LANE_RADIUS",
    "CSV_COLUMNS",
    "MapError",
    "CityMap",
    "parse_vector_map",
    "find_map_dir",
    "load_city_map",
    "SequenceRows",
    "read_sequence",
    "read_sequence_csv",
    "sequence_to_scene",
    "load_sequence",
    "split_dir",
]

NUM_HISTORY = 20
NUM_FUTURE = 30
DT = 0.1
#: lanes within this L2 distance of any agent observed at the current step are kept
AGENT_LANE_RADIUS = 50.0
#: lanes within this L2 distance of the focal agent or the AV (current step) are kept
FOCAL_LANE_RADIUS = 100.0
CSV_COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
_ROLES = ("AGENT", "AV", "OTHERS")
_TURN = {"NONE": TurnDirection.NONE, "LEFT": TurnDirection.LEFT, "RIGHT": TurnDirection.RIGHT}
_BOOL = {"True": True, "False": False}
MAP_GLOB = "pruned_argoverse_{city}_*_vector_map.xml"


class MapError(RuntimeError):
    """The vector map is missing or malformed (fatal for a whole preparation run)."""


def split_dir(split: str) -> str:
    """Folder name of a split in the released layout (``test`` is ``test_obs``)."""
    return "test_obs" if split == "test" else split


# --------------------------------------------------------------------------------------- map


@dataclass(eq=False)
class CityMap:
    """One city's lane graph with a KD-tree over every centerline vertex.

    Attributes:
        city: ``PIT`` or ``MIA``.
        lane_id: int64 [L], sorted ascending.
        points: float64 [P, 2] all centerline vertices, lane after lane, in travel direction.
        point_offset: int64 [L + 1]; lane k owns ``points[point_offset[k]:point_offset[k+1]]``.
        has_traffic_control, is_intersection: bool [L].
        turn_direction: int8 [L] (:class:`TurnDirection`).
        l_neighbor_id, r_neighbor_id: int64 [L], -1 when there is none.
        predecessors, successors: lists of lane ids per lane ([] when absent; ids missing from
            the map are kept as written, look them up with :meth:`index_of`).
    """

    city: str
    lane_id: np.ndarray
    points: np.ndarray
    point_offset: np.ndarray
    has_traffic_control: np.ndarray
    is_intersection: np.ndarray
    turn_direction: np.ndarray
    l_neighbor_id: np.ndarray
    r_neighbor_id: np.ndarray
    predecessors: list[list[int]]
    successors: list[list[int]]
    source: str = ""
    _tree: object = field(default=None, repr=False)
    _owner: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(len(self.lane_id))

    @property
    def tree(self):
        """scipy ``cKDTree`` over :attr:`points` (built on first use)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points, balanced_tree=False, compact_nodes=False)
            counts = np.diff(self.point_offset)
            self._owner = np.repeat(np.arange(len(self), dtype=np.int64), counts)
        return self._tree

    def index_of(self, lane_id: int) -> int | None:
        """Row of ``lane_id`` or None when the lane is not in this map."""
        k = int(np.searchsorted(self.lane_id, lane_id))
        return k if k < len(self.lane_id) and self.lane_id[k] == lane_id else None

    def centerline(self, index: int) -> np.ndarray:
        return self.points[self.point_offset[index] : self.point_offset[index + 1]]

    def lanes_within(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted rows of lanes with a centerline vertex within ``radius`` (L2) of any point ``xy`` [K, 2]."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if len(xy) == 0 or len(self) == 0:
            return np.zeros((0,), np.int64)
        tree = self.tree
        hits = tree.query_ball_point(xy, r=radius, return_sorted=False)
        if len(xy) == 1:
            idx = np.asarray(hits[0], np.int64)
        else:
            idx = np.concatenate([np.asarray(h, np.int64) for h in hits])
        return np.unique(self._owner[idx])

    def segments(self, rows: np.ndarray) -> LaneSegments:
        """The centerline segments of lanes ``rows`` (consecutive vertex pairs)."""
        rows = np.asarray(rows, np.int64)
        if len(rows) == 0:
            return LaneSegments.empty()
        first = self.point_offset[rows]
        nseg = self.point_offset[rows + 1] - first - 1
        nseg = np.maximum(nseg, 0)
        total = int(nseg.sum())
        owner = np.repeat(np.arange(len(rows), dtype=np.int32), nseg)
        seg_start = np.concatenate([[0], np.cumsum(nseg)[:-1]])
        pidx = np.repeat(first, nseg) + (np.arange(total) - np.repeat(seg_start, nseg))
        return LaneSegments(
            start=self.points[pidx],
            end=self.points[pidx + 1],
            is_intersection=self.is_intersection[rows][owner],
            has_traffic_control=self.has_traffic_control[rows][owner],
            turn_direction=self.turn_direction[rows][owner],
            lane_type=np.full(total, LaneType.VEHICLE, np.int8),
            polyline_index=owner,
            polyline_id=self.lane_id[rows].astype(str),
        )


def parse_vector_map(path: str | Path, city: str | None = None) -> CityMap:
    """Parse ``pruned_argoverse_<CITY>_<ID>_vector_map.xml`` (one pass: nodes before ways).

    Raises:
        MapError: naming the file and the problem (unknown root child, bad tag value, a way
            referring to an unknown or later node, ...).
    """
    path = Path(path)
    if city is None:
        parts = path.name.split("_")
        city = parts[2] if len(parts) > 3 else path.stem
    nodes: dict[int, tuple[float, float]] = {}
    lanes: list[tuple] = []
    try:
        context = ET.iterparse(path, events=("start", "end"))
        _, root = next(context)
        depth = 0
        for event, elem in context:
            if event == "start":
                depth += 1
                continue
            depth -= 1
            if depth != 0:
                continue  # children of a way are handled with their way
            if elem.tag == "node":
                a = elem.attrib
                try:
                    nodes[int(a["id"])] = (float(a["x"]), float(a["y"]))
                except (KeyError, ValueError) as e:
                    raise MapError(f"{path}: malformed <node> {dict(a)} ({e})") from None
            elif elem.tag == "way":
                lanes.append(_parse_way(path, elem, nodes))
            else:
                raise MapError(f"{path}: unexpected element <{elem.tag}> under the root (only <node> and <way>)")
            root.clear()
    except ET.ParseError as e:
        raise MapError(f"{path}: not a valid vector-map XML ({e})") from None
    except FileNotFoundError:
        raise MapError(f"{path}: map file not found") from None
    if not lanes:
        raise MapError(f"{path}: the map has no lanes (<way> elements)")
    lanes.sort(key=lambda r: r[0])
    ids = np.asarray([r[0] for r in lanes], np.int64)
    if len(np.unique(ids)) != len(ids):
        raise MapError(f"{path}: duplicate lane_id values")
    counts = np.asarray([len(r[6]) for r in lanes], np.int64)
    return CityMap(
        city=city,
        lane_id=ids,
        points=np.concatenate([r[6] for r in lanes]).reshape(-1, 2),
        point_offset=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        has_traffic_control=np.asarray([r[1] for r in lanes], bool),
        is_intersection=np.asarray([r[2] for r in lanes], bool),
        turn_direction=np.asarray([r[3] for r in lanes], np.int8),
        l_neighbor_id=np.asarray([r[4] for r in lanes], np.int64),
        r_neighbor_id=np.asarray([r[5] for r in lanes], np.int64),
        predecessors=[r[7] for r in lanes],
        successors=[r[8] for r in lanes],
        source=str(path),
    )


def _parse_way(path: Path, elem: ET.Element, nodes: dict[int, tuple[float, float]]) -> tuple:
    try:
        lane_id = int(elem.attrib["lane_id"])
    except (KeyError, ValueError):
        raise MapError(f"{path}: <way> without an integer lane_id ({dict(elem.attrib)})") from None
    tags: dict[str, str] = {}
    pred: list[int] = []
    succ: list[int] = []
    refs: list[int] = []
    for child in elem:
        a = child.attrib
        if "k" in a:  # the official parser: a child whose first attribute is k is a tag
            k, v = a["k"], a.get("v", "")
            if k == "predecessor":
                pred.append(int(v))
            elif k == "successor":
                succ.append(int(v))
            else:
                tags[k] = v
        elif "ref" in a:
            refs.append(int(a["ref"]))
        else:
            raise MapError(f"{path}: lane {lane_id}: child <{child.tag}> is neither a tag (k/v) nor a node ref")
    for k in ("has_traffic_control", "is_intersection"):
        if tags.get(k) not in _BOOL:
            raise MapError(f"{path}: lane {lane_id}: tag {k} must be 'True' or 'False', got {tags.get(k)!r}")
    turn = tags.get("turn_direction")
    if turn not in _TURN:
        raise MapError(f"{path}: lane {lane_id}: turn_direction must be NONE/LEFT/RIGHT, got {turn!r}")

    def neighbour(k: str) -> int:
        v = tags.get(k, "None")
        return -1 if v == "None" else int(v)

    try:
        pts = np.asarray([nodes[r] for r in refs], np.float64).reshape(-1, 2)
    except KeyError as e:
        raise MapError(
            f"{path}: lane {lane_id} refers to node {e.args[0]}, which is not defined before it (nodes must come first)"
        ) from None
    if len(pts) < 2:
        raise MapError(f"{path}: lane {lane_id} has {len(pts)} centerline node(s); need at least 2")
    return (
        lane_id,
        _BOOL[tags["has_traffic_control"]],
        _BOOL[tags["is_intersection"]],
        int(_TURN[turn]),
        neighbour("l_neighbor_id"),
        neighbour("r_neighbor_id"),
        pts,
        pred,
        succ,
    )


def find_map_dir(root: str | Path, map_dir: str | Path | None = None) -> Path:
    """The ``map_files`` folder: ``map_dir`` if given, else under ``root`` or one of its parents."""
    if map_dir is not None:
        p = Path(map_dir)
        if not p.is_dir() or not any(p.glob(MAP_GLOB.format(city="*"))):
            raise MapError(f"--map-dir {p} holds no pruned_argoverse_*_vector_map.xml")
        return p
    root = Path(root).resolve()
    tried = []
    for base in (root, *list(root.parents)[:3]):
        for cand in (base / "map_files", base):
            tried.append(cand)
            if cand.is_dir() and any(cand.glob(MAP_GLOB.format(city="*"))):
                return cand
    raise MapError(
        "no Argoverse 1 map found (pruned_argoverse_{MIA_10316,PIT_10314}_vector_map.xml); looked in "
        + ", ".join(str(t) for t in tried[:6])
        + "; unpack hd_maps.tar.gz there or pass --map-dir"
    )


_CITY_NAME = re.compile(r"[A-Za-z0-9_-]{1,40}")
_MAPS: dict[tuple[str, str], CityMap] = {}
_MAPS_LOCK = threading.Lock()


def load_city_map(map_dir: str | Path, city: str) -> CityMap:
    """The parsed map of ``city`` (parsed once per process and cached)."""
    key = (str(Path(map_dir).resolve()), city)
    with _MAPS_LOCK:
        m = _MAPS.get(key)
        if m is None:
            files = sorted(Path(map_dir).glob(MAP_GLOB.format(city=city)))
            if not files:
                raise MapError(f"{map_dir}: no map for city {city!r} ({MAP_GLOB.format(city=city)})")
            m = parse_vector_map(files[0], city=city)
            _ = m.tree  # build the index now, once
            _MAPS[key] = m
        return m


# ------------------------------------------------------------------------------------- CSV


@dataclass(eq=False)
class SequenceRows:
    """The rows of one sequence CSV as numpy columns (file order).

    ``track_code`` indexes ``track_names`` (first-appearance order); ``role`` is 0 for
    AGENT, 1 for AV and 2 for OTHERS.
    """

    timestamp: np.ndarray  # float64 [R]
    track_code: np.ndarray  # int64 [R]
    track_names: list[str]
    role: np.ndarray  # int8 [R]
    x: np.ndarray  # float64 [R]
    y: np.ndarray  # float64 [R]
    city: str

    def __len__(self) -> int:
        return int(len(self.timestamp))

    def to_pandas(self) -> pd.DataFrame:
        """The rows in the released column layout (X/Y/TIMESTAMP float64, the rest strings)."""
        return pd.DataFrame(
            {
                "TIMESTAMP": self.timestamp,
                "TRACK_ID": np.asarray(self.track_names, dtype=object)[self.track_code],
                "OBJECT_TYPE": np.asarray(_ROLES, dtype=object)[self.role],
                "X": self.x,
                "Y": self.y,
                "CITY_NAME": self.city,
            }
        )


def _csv_options():
    import pyarrow as pa
    import pyarrow.csv as pcsv

    types = {c: pa.float64() for c in ("TIMESTAMP", "X", "Y")}
    types.update({c: pa.string() for c in ("TRACK_ID", "OBJECT_TYPE", "CITY_NAME")})
    # a single small file per call: threads only add overhead
    return pcsv.ReadOptions(use_threads=False), pcsv.ConvertOptions(column_types=types, strings_can_be_null=True)


def read_sequence(path: str | Path) -> SequenceRows:
    """Read one sequence CSV (one vectorised pyarrow read) into :class:`SequenceRows`.

    Raises:
        DataFileError: naming the file and the problem (unreadable or truncated, wrong columns,
            missing or non-finite values, unknown OBJECT_TYPE, several cities).
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pcsv

    path = Path(path)
    ro, co = _csv_options()
    try:
        table = pcsv.read_csv(path, read_options=ro, convert_options=co)
        names = table.column_names  # decodes the header: bytes that are not UTF-8 fail here
    except FileNotFoundError:
        raise DataFileError(path, "file not found") from None
    except (pa.ArrowException, OSError, UnicodeDecodeError) as e:
        raise DataFileError(path, f"cannot parse CSV ({str(e).strip().splitlines()[0] if str(e).strip() else e})") from None
    missing = [c for c in CSV_COLUMNS if c not in names]
    if missing:
        raise DataFileError(
            path, f"missing column(s) {', '.join(missing)}; expected {','.join(CSV_COLUMNS)}, got {','.join(names)}"
        )
    if table.num_rows == 0:
        raise DataFileError(path, "no rows")
    num = {}
    for c in ("TIMESTAMP", "X", "Y"):
        col = table.column(c)
        arr = col.to_numpy() if col.null_count == 0 else None
        if arr is None or not np.isfinite(arr).all():
            raise DataFileError(path, f"column {c} has missing or non-finite values (truncated file?)")
        num[c] = arr.astype(np.float64, copy=False)
    for c in ("TRACK_ID", "OBJECT_TYPE", "CITY_NAME"):
        if table.column(c).null_count:
            raise DataFileError(path, f"column {c} has empty values (truncated file?)")
    tid = pc.dictionary_encode(table.column("TRACK_ID")).combine_chunks()
    typ = pc.dictionary_encode(table.column("OBJECT_TYPE")).combine_chunks()
    type_names = typ.dictionary.to_pylist()
    bad = [t for t in type_names if t not in _ROLES]
    if bad:
        raise DataFileError(path, f"unknown OBJECT_TYPE {bad[0]!r} (expected AGENT, AV or OTHERS)")
    role_of = np.asarray([_ROLES.index(t) for t in type_names], np.int8)
    cities = pc.unique(table.column("CITY_NAME")).to_pylist()
    if len(cities) != 1:
        raise DataFileError(path, f"several cities in one file: {sorted(cities)}")
    return SequenceRows(
        timestamp=num["TIMESTAMP"],
        track_code=tid.indices.to_numpy().astype(np.int64),
        track_names=tid.dictionary.to_pylist(),
        role=role_of[typ.indices.to_numpy()],
        x=num["X"],
        y=num["Y"],
        city=str(cities[0]),
    )


def read_sequence_csv(path: str | Path) -> pd.DataFrame:
    """Read one sequence CSV as a pandas frame in the released layout (checked; X/Y/TIMESTAMP float64)."""
    return read_sequence(path).to_pandas()


def sequence_to_scene(
    rows: SequenceRows,
    scene_id: str,
    city_map: CityMap | None,
    path: str | Path = "<memory>",
    agent_lane_radius: float = AGENT_LANE_RADIUS,
    focal_lane_radius: float = FOCAL_LANE_RADIUS,
) -> Scene:
    """Build a :class:`Scene` from the rows of one sequence (see :func:`read_sequence`).

    ``city_map=None`` gives a scene without lanes (used by ``fimp data inspect`` without maps).
    """
    steps_total = NUM_HISTORY + NUM_FUTURE
    uniq, step = np.unique(rows.timestamp, return_inverse=True)
    if len(uniq) not in (steps_total, NUM_HISTORY):
        raise DataFileError(
            path,
            f"has {len(uniq)} distinct timestamps; expected {steps_total} (train/val) or {NUM_HISTORY} (test_obs)",
        )
    codes, tids = rows.track_code, rows.track_names
    n_all = len(tids)
    key = codes * steps_total + step
    if len(np.unique(key)) != len(key):
        raise DataFileError(path, "duplicate rows for the same track and timestamp")
    rmin = np.full(n_all, 3, np.int8)
    rmax = np.full(n_all, -1, np.int8)
    np.minimum.at(rmin, codes, rows.role)
    np.maximum.at(rmax, codes, rows.role)
    if (rmin != rmax).any():
        k = int(np.flatnonzero(rmin != rmax)[0])
        raise DataFileError(path, f"track {tids[k]} changes OBJECT_TYPE within the file")
    focal = np.flatnonzero(rmin == 0)
    if len(focal) != 1:
        raise DataFileError(path, f"expected exactly one AGENT (focal) track, found {len(focal)}")
    if (rmin == 1).sum() > 1:
        raise DataFileError(path, f"expected at most one AV track, found {int((rmin == 1).sum())}")

    pos = np.zeros((n_all, steps_total, 2), np.float64)
    valid = np.zeros((n_all, steps_total), bool)
    pos[codes, step, 0] = rows.x
    pos[codes, step, 1] = rows.y
    valid[codes, step] = True
    # order: focal, AV, then others by first appearance; future-only tracks dropped
    seen = valid[:, :NUM_HISTORY].any(axis=1)
    if not seen[focal[0]]:
        raise DataFileError(path, f"the AGENT (focal) track {tids[focal[0]]} is not observed in the first {NUM_HISTORY} steps")
    order = np.concatenate([focal, np.flatnonzero(rmin == 1), np.flatnonzero(rmin == 2)])
    order = order[seen[order]]
    n = len(order)
    r = rmin[order]
    agents = AgentTracks(
        track_id=np.asarray(tids, dtype=str)[order],
        object_type=np.where(r == 2, ObjectType.UNKNOWN, ObjectType.VEHICLE).astype(np.int8),
        is_focal=r == 0,
        is_scored=r == 0,
        is_av=r == 1,
        position=pos[order],
        heading=np.zeros((n, steps_total), np.float32),
        heading_valid=np.zeros((n, steps_total), bool),
        valid=valid[order],
    )
    lanes = LaneSegments.empty()
    if city_map is not None:
        cur = NUM_HISTORY - 1
        now = agents.valid[:, cur]
        hits = [city_map.lanes_within(agents.position[now, cur], agent_lane_radius)]
        key_agents = now & (agents.is_focal | agents.is_av)
        if key_agents.any() and focal_lane_radius > agent_lane_radius:
            hits.append(city_map.lanes_within(agents.position[key_agents, cur], focal_lane_radius))
        lanes = city_map.segments(np.unique(np.concatenate(hits)))
    city = rows.city
    scene = Scene(
        scene_id=str(scene_id),
        source="av1",
        city=city,
        dt=DT,
        num_history=NUM_HISTORY,
        num_future=NUM_FUTURE,
        agents=agents,
        lanes=lanes,
    )
    try:
        return scene.validate()
    except SceneError as e:
        raise DataFileError(path, str(e)) from None


def load_sequence(
    path: str | Path,
    map_dir: str | Path | None,
    agent_lane_radius: float = AGENT_LANE_RADIUS,
    focal_lane_radius: float = FOCAL_LANE_RADIUS,
) -> Scene:
    """Read one released sequence CSV into a :class:`Scene` (scene id = file stem).

    ``map_dir`` is the ``map_files`` folder (see :func:`find_map_dir`); None gives no lanes.
    Raises :class:`DataFileError` for a bad file and :class:`MapError` for a missing map.
    """
    path = Path(path)
    rows = read_sequence(path)
    city_map = None
    if map_dir is not None:
        if not _CITY_NAME.fullmatch(rows.city):
            raise DataFileError(path, f"CITY_NAME {rows.city[:40]!r} is not a city name (letters, digits, _ or -)")
        if not any(Path(map_dir).glob(MAP_GLOB.format(city=rows.city))):
            # one file with an unknown city is skipped (and counted), not the end of the run
            have = sorted({p.name.split("_")[2] for p in Path(map_dir).glob(MAP_GLOB.format(city="*"))
                           if len(p.name.split("_")) > 3})
            raise DataFileError(path, f"unknown CITY_NAME {rows.city!r}: {map_dir} has maps for {', '.join(have) or 'no city'}")
        city_map = load_city_map(map_dir, rows.city)
    return sequence_to_scene(rows, path.stem, city_map, path, agent_lane_radius, focal_lane_radius)
