"""Argoverse 2 motion forecasting, read as released (scenario parquet + local map JSON).

Layout::

    <root>/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet
    <root>/{train,val,test}/<scenario_id>/log_map_archive_<scenario_id>.json

The files follow the ``av2`` package's schema (``av2.datasets.motion_forecasting`` and
``av2.map``), which the tests cross-check. For speed the hot path reads them directly: the
parquet with one vectorised ``pyarrow`` read (about 2 ms, against 30-100 ms for
``load_argoverse_scenario_parquet``, which builds a Python object per state), and the map JSON
with :mod:`json`, because the av2 ``LaneSegment`` drops the JSON ``centerline`` that is used
here. ``av2`` (``pip install 'fimp[av2]'``) is needed only for ``centerline="midpoint"`` and
for ``reader="av2"``.

Two readers give the same :class:`Scene` (``Scene.equals`` on the real sample, tested):

* ``reader="fast"`` (default): the direct pyarrow/json read above.
* ``reader="av2"``: the official path, ``load_argoverse_scenario_parquet`` (an
  ``ArgoverseScenario`` of ``Track`` objects) and ``ArgoverseStaticMap.from_json``, whose
  tracks, categories, object types and lane attributes then go through the same conversion.
  Two differences follow from av2 itself: av2 orders tracks by ``track_id`` (pandas
  ``groupby``), the fast reader by first appearance in the file (the released files are written
  in ``track_id`` order, so the two agree on them); and av2's ``LaneSegment`` has no
  ``centerline``, so for ``centerline="json"`` the centerline points still come from the JSON.

Decisions (documented in ``docs/data.md``):

* 50 history + 60 future steps on the int ``timestep`` axis (0..109); test scenarios have only
  steps 0..49 and keep 60 all-invalid future steps.
* Track categories: FOCAL (3) -> ``is_focal`` and ``is_scored``; SCORED (2) -> ``is_scored``;
  UNSCORED (1) and FRAGMENT (0) -> context. A scored track that cannot be predicted (not observed
  at step 49 or < 2 history steps) stays as context rather than making the scene invalid.
  ``track_id == "AV"`` -> ``is_av``. Ids stay strings. Future-only tracks are dropped.
* Object types: vehicle, pedestrian, motorcyclist, cyclist, bus map one to one; static,
  background, construction and riderless_bicycle -> ``STATIC``; unknown (and anything else)
  -> ``UNKNOWN``.
* Headings from the data (radians, map frame); ``heading_valid`` where the track is observed.
* Lanes: every lane segment of the local map (as QCNet; the map is already scenario-local),
  sorted by lane id, cut into straight pieces along the **JSON centerline** (about 2 m spacing,
  QCNet's choice; ``centerline="midpoint"`` uses av2's 10-point boundary-midpoint centerline).
  ``lane_type`` VEHICLE/BIKE/BUS, ``is_intersection`` from the map; AV2 has no traffic-control
  or turn-direction attributes (False / NONE).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from fimp.data.errors import DataFileError
from fimp.data.scene import MIN_HISTORY_STEPS, AgentTracks, LaneSegments, LaneType, ObjectType, Scene, SceneError

__all__ = [
    "NUM_HISTORY",
    "NUM_FUTURE",
    "DT",
    "OBJECT_TYPES",
    "REQUIRED_COLUMNS",
    "scenario_files",
    "read_scenario_table",
    "read_map_lanes",
    "load_scenario",
    "require_av2",
    "READERS",
]

NUM_HISTORY = 50
NUM_FUTURE = 60
DT = 0.1
FOCAL, SCORED = 3, 2
OBJECT_TYPES: dict[str, ObjectType] = {
    "vehicle": ObjectType.VEHICLE,
    "pedestrian": ObjectType.PEDESTRIAN,
    "motorcyclist": ObjectType.MOTORCYCLIST,
    "cyclist": ObjectType.CYCLIST,
    "bus": ObjectType.BUS,
    "static": ObjectType.STATIC,
    "background": ObjectType.STATIC,
    "construction": ObjectType.STATIC,
    "riderless_bicycle": ObjectType.STATIC,
    "unknown": ObjectType.UNKNOWN,
}
LANE_TYPES = {"VEHICLE": LaneType.VEHICLE, "BIKE": LaneType.BIKE, "BUS": LaneType.BUS}
REQUIRED_COLUMNS = (
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "scenario_id",
    "focal_track_id",
    "city",
)
AV2_HINT = "pip install 'fimp[av2]'"
READERS = ("fast", "av2")


def require_av2():
    """Import av2 (map and scenario APIs) or raise a one-line error saying how to install it."""
    try:
        import av2  # noqa: F401
        from av2.datasets.motion_forecasting import scenario_serialization  # noqa: F401
        from av2.map.map_api import ArgoverseStaticMap
    except ImportError:
        raise ImportError(f"the av2 package is needed for this ({AV2_HINT})") from None
    return ArgoverseStaticMap


def _av2_scenario_loader():
    """av2's ``load_argoverse_scenario_parquet``, or a one-line error saying how to install av2."""
    try:
        from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    except ImportError:
        raise ImportError(f"the av2 package is needed for reader='av2' ({AV2_HINT})") from None
    return load_argoverse_scenario_parquet


def _check_reader(reader: str) -> None:
    if reader not in READERS:
        raise ValueError(f"reader must be one of {', '.join(READERS)}, not {reader!r}")


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def scenario_files(scenario: str | Path) -> tuple[Path, Path]:
    """(parquet, map json) of a scenario folder, or of a parquet path next to its map."""
    p = Path(scenario)
    if p.is_dir():
        d, sid = p, p.name
        parquet = d / f"scenario_{sid}.parquet"
        if not parquet.exists():
            found = sorted(d.glob("scenario_*.parquet"))
            if len(found) != 1:
                raise DataFileError(d, f"expected one scenario_<id>.parquet in the folder, found {len(found)}")
            parquet = found[0]
    else:
        parquet, d = p, p.parent
    sid = parquet.stem.removeprefix("scenario_")
    js = d / f"log_map_archive_{sid}.json"
    if not js.exists():
        found = sorted(d.glob("log_map_archive_*.json"))
        if len(found) != 1:
            raise DataFileError(d, f"no map log_map_archive_{sid}.json next to the scenario")
        js = found[0]
    return parquet, js


def read_scenario_table(path: str | Path) -> dict[str, np.ndarray]:
    """The scenario parquet as numpy columns (one vectorised pyarrow read)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        table = pq.read_table(path, columns=list(REQUIRED_COLUMNS))
    except FileNotFoundError:
        raise DataFileError(path, "file not found") from None
    except (pa.ArrowException, OSError, KeyError, ValueError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "No match for FieldRef" in msg or "not in schema" in msg or isinstance(e, KeyError):
            have = _schema_names(path)
            missing = [c for c in REQUIRED_COLUMNS if have is not None and c not in have]
            msg = f"missing column(s) {', '.join(missing)}" if missing else msg
        raise DataFileError(path, f"cannot read parquet ({msg})") from None
    if table.num_rows == 0:
        raise DataFileError(path, "no rows")
    cols = {}
    for c in REQUIRED_COLUMNS:
        col = table.column(c)
        if col.null_count:
            raise DataFileError(path, f"column {c} has {col.null_count} null value(s)")
        cols[c] = col.to_numpy()
    return cols


def _schema_names(path: Path) -> list[str] | None:
    import pyarrow.parquet as pq

    try:
        return list(pq.read_schema(path).names)
    except Exception:
        return None


def read_scenario_av2(path: str | Path) -> dict[str, np.ndarray]:
    """The scenario parquet read through av2's ``load_argoverse_scenario_parquet``, flattened to
    the same numpy columns as :func:`read_scenario_table` (tracks in av2's order)."""
    load = _av2_scenario_loader()
    path = Path(path)
    if not path.exists():
        raise DataFileError(path, "file not found")
    try:
        sc = load(path)
    except Exception as e:  # av2 lets pandas/pyarrow errors through (bad file, missing column, bad enum)
        raise DataFileError(path, f"av2 cannot read the parquet ({_first_line(e)})") from None
    tid, otype, cat, ts, x, y, hd = [], [], [], [], [], [], []
    for tr in sc.tracks:
        k = len(tr.object_states)
        tid += [str(tr.track_id)] * k
        otype += [tr.object_type.value] * k
        cat += [int(tr.category.value)] * k
        for st in tr.object_states:
            ts.append(st.timestep)
            x.append(st.position[0])
            y.append(st.position[1])
            hd.append(st.heading)
    if not ts:
        raise DataFileError(path, "no rows")
    # scenario-level fields: one value suffices (only [0] / unique values are used)
    return {
        "track_id": np.asarray(tid, object),
        "object_type": np.asarray(otype, object),
        "object_category": np.asarray(cat, np.int64),
        "timestep": np.asarray(ts, np.int64),
        "position_x": np.asarray(x, np.float64),
        "position_y": np.asarray(y, np.float64),
        "heading": np.asarray(hd, np.float64),
        "scenario_id": np.asarray([str(sc.scenario_id)], object),
        "focal_track_id": np.asarray([str(sc.focal_track_id)], object),
        "city": np.asarray([str(sc.city_name)], object),
    }


def read_map_lanes(path: str | Path, centerline: str = "json", reader: str = "fast") -> LaneSegments:
    """Lane segments of a ``log_map_archive_<id>.json`` (all lanes of the local map, by id).

    ``reader="av2"`` takes lane ids, ``is_intersection`` and ``lane_type`` from
    ``ArgoverseStaticMap.from_json``; av2's ``LaneSegment`` drops the JSON centerline, so with
    ``centerline="json"`` the points are still read from the JSON.
    """
    path = Path(path)
    if centerline not in ("json", "midpoint"):
        raise ValueError(f"centerline must be 'json' or 'midpoint', not {centerline!r}")
    _check_reader(reader)
    records = None
    if reader == "fast" or centerline == "json":
        try:
            with open(path, "rb") as f:
                data = json.load(f)
            records = data["lane_segments"]
            records.values()  # a dict, else AttributeError below
        except FileNotFoundError:
            raise DataFileError(path, "map file not found") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DataFileError(path, f"map JSON is not valid ({e})") from None
        except (KeyError, TypeError, AttributeError):
            raise DataFileError(path, "map JSON has no 'lane_segments'") from None
    avmap = None
    if reader == "av2" or centerline == "midpoint":
        static_map = require_av2()
        if not path.exists():
            raise DataFileError(path, "map file not found")
        try:
            avmap = static_map.from_json(path)
        except Exception as e:  # av2 lets json/KeyError/enum errors through
            raise DataFileError(path, f"av2 cannot read the map ({_first_line(e)})") from None
    try:
        if reader == "av2":
            attrs = [(int(s.id), bool(s.is_intersection), s.lane_type.value) for s in avmap.vector_lane_segments.values()]
        else:
            attrs = [(int(r["id"]), bool(r["is_intersection"]), r["lane_type"]) for r in records.values()]
        attrs.sort(key=lambda a: a[0])
        by_id = {int(r["id"]): r for r in records.values()} if centerline == "json" else {}
        lines, ids, inter, ltype = [], [], [], []
        for lid, is_inter, lt in attrs:
            if centerline == "json":
                pts = np.asarray([(p["x"], p["y"]) for p in by_id[lid]["centerline"]], np.float64)
            else:
                pts = np.asarray(avmap.get_lane_segment_centerline(lid)[:, :2], np.float64)
            lines.append(pts.reshape(-1, 2))
            ids.append(str(lid))
            inter.append(is_inter)
            if lt not in LANE_TYPES:
                raise ValueError(f"lane {lid} has unknown lane_type {lt!r}")
            ltype.append(int(LANE_TYPES[lt]))
    except (KeyError, TypeError, ValueError) as e:
        raise DataFileError(path, f"malformed lane segment record ({type(e).__name__}: {e})") from None
    lanes = LaneSegments.from_polylines(lines, ids, inter, lane_type=ltype)
    if len(lanes) and not (np.isfinite(lanes.start).all() and np.isfinite(lanes.end).all()):
        raise DataFileError(path, "non-finite lane centerline coordinates")
    return lanes


def load_scenario(scenario: str | Path, centerline: str = "json", reader: str = "fast") -> Scene:
    """Read one scenario folder (or its parquet path) into a :class:`Scene`.

    Args:
        scenario: the scenario folder or its ``scenario_<id>.parquet``.
        centerline: ``"json"`` (the map JSON's centerline) or ``"midpoint"`` (av2's).
        reader: ``"fast"`` (pyarrow + json, default) or ``"av2"`` (the av2 package's
            ``load_argoverse_scenario_parquet`` and ``ArgoverseStaticMap.from_json``; same Scene).

    Raises:
        ImportError: ``reader="av2"`` or ``centerline="midpoint"`` without av2 installed.
        ValueError: an unknown ``reader`` or ``centerline``.
        DataFileError: naming the file and the reason (unreadable parquet or map, missing
            columns, non-finite values, no or unobserved focal track, ...).
    """
    _check_reader(reader)
    parquet, map_json = scenario_files(scenario)
    c = read_scenario_table(parquet) if reader == "fast" else read_scenario_av2(parquet)
    steps_total = NUM_HISTORY + NUM_FUTURE
    ts = c["timestep"].astype(np.int64)
    if ts.min() < 0 or ts.max() >= steps_total:
        raise DataFileError(parquet, f"timestep outside 0..{steps_total - 1} (found {ts.min()}..{ts.max()})")
    x = c["position_x"].astype(np.float64)
    y = c["position_y"].astype(np.float64)
    hd = c["heading"].astype(np.float64)
    for name, v in (("position_x", x), ("position_y", y), ("heading", hd)):
        if not np.isfinite(v).all():
            raise DataFileError(parquet, f"column {name} has non-finite values")
    codes, tids = pd.factorize(c["track_id"], sort=False)
    n_all = len(tids)
    key = codes.astype(np.int64) * steps_total + ts
    if len(np.unique(key)) != len(key):
        raise DataFileError(parquet, "duplicate rows for the same track and timestep")
    cat = c["object_category"].astype(np.int64)
    cat_t = np.full(n_all, -1, np.int64)
    cat_t[codes] = cat
    cmin = np.full(n_all, 99, np.int64)
    np.minimum.at(cmin, codes, cat)
    if (cmin != cat_t).any():
        raise DataFileError(parquet, f"track {tids[int(np.flatnonzero(cmin != cat_t)[0])]} changes object_category")
    type_names = np.empty(n_all, object)
    type_names[codes] = c["object_type"]

    pos = np.zeros((n_all, steps_total, 2), np.float64)
    head = np.zeros((n_all, steps_total), np.float32)
    valid = np.zeros((n_all, steps_total), bool)
    pos[codes, ts, 0] = x
    pos[codes, ts, 1] = y
    head[codes, ts] = hd
    valid[codes, ts] = True

    tid_str = np.asarray(tids, dtype=str)
    focal_ids = pd.unique(c["focal_track_id"])
    focal_rows = np.flatnonzero(cat_t == FOCAL)
    if len(focal_ids) == 1 and str(focal_ids[0]) in set(tid_str):
        focal = int(np.flatnonzero(tid_str == str(focal_ids[0]))[0])
        if len(focal_rows) and focal not in focal_rows:
            raise DataFileError(parquet, f"focal_track_id {focal_ids[0]} is not the FOCAL_TRACK category track")
    elif len(focal_rows) == 1:
        focal = int(focal_rows[0])
    else:
        raise DataFileError(parquet, f"no focal track (focal_track_id {list(map(str, focal_ids))}, {len(focal_rows)} FOCAL tracks)")
    seen = valid[:, :NUM_HISTORY].any(axis=1)
    if not seen[focal]:
        raise DataFileError(parquet, f"the focal track {tid_str[focal]} is not observed in the first {NUM_HISTORY} steps")
    keep = np.flatnonzero(seen)
    is_focal = np.zeros(n_all, bool)
    is_focal[focal] = True
    hv = valid[:, :NUM_HISTORY]
    predictable = hv[:, NUM_HISTORY - 1] & (hv.sum(1) >= MIN_HISTORY_STEPS)
    is_scored = (is_focal | (cat_t == SCORED)) & (predictable | is_focal)
    otype = np.asarray([OBJECT_TYPES.get(str(t), ObjectType.UNKNOWN) for t in type_names], np.int8)
    agents = AgentTracks(
        track_id=tid_str[keep],
        object_type=otype[keep],
        is_focal=is_focal[keep],
        is_scored=is_scored[keep],
        is_av=(tid_str == "AV")[keep],
        position=pos[keep],
        heading=head[keep],
        heading_valid=valid[keep].copy(),
        valid=valid[keep],
    )
    lanes = read_map_lanes(map_json, centerline, reader)
    sids = pd.unique(c["scenario_id"])
    stem_id = parquet.stem.removeprefix("scenario_")
    if len(sids) > 1:
        raise DataFileError(parquet, f"holds {len(sids)} different scenario_id values; one scenario per file")
    if len(sids) == 1 and str(sids[0]) != stem_id:
        # a copied / renamed scenario would otherwise become a second scene with the same id
        raise DataFileError(parquet, f"its scenario_id {str(sids[0])[:80]!r} does not match the file name "
                                     f"(scenario_<scenario_id>.parquet)")
    scene = Scene(
        scene_id=stem_id,
        source="av2",
        city=str(c["city"][0]),
        dt=DT,
        num_history=NUM_HISTORY,
        num_future=NUM_FUTURE,
        agents=agents,
        lanes=lanes,
    )
    try:
        return scene.validate()
    except SceneError as e:
        raise DataFileError(parquet, str(e)) from None
