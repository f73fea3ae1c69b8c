"""Trajectory tables (``--dataset table``) and the ETH/UCY benchmark (``--dataset ethucy``).

A trajectory table is a text file with one observation per row: a frame number (or a time), an
agent id, x and y in metres in a fixed world frame, optionally a heading (radians, counter-clockwise
from +x) and an agent type. Fields are separated by commas, semicolons or whitespace (``auto``
picks the first of ``,`` ``;`` that occurs in the first data row, else whitespace); a first row
whose required fields are not all numbers is a header. Columns are chosen by header name or by
0-based position (``--frame-col`` ... ``--type-col``). Lines starting with ``#`` and blank lines
are ignored.

Scenes are sliding windows over the file's **sorted unique frames**: a window is ``history +
future`` consecutive entries of that list (gaps in the frame numbers are not filled, as
Social-GAN and Trajectron++ do for ETH/UCY), windows start every ``stride`` entries. In a window:

* an agent present in every frame of the window is **scored**; the first scored agent in track-id
  order is the scene's **focal** agent (the scene format needs exactly one; metrics on these
  sources use every scored agent, the ``all_`` metrics of ``fimp eval``);
* another agent with at least :data:`~fimp.data.scene.MIN_HISTORY_STEPS` observed (history)
  steps is context; agents with fewer observed steps are dropped;
* a window without a scored agent gives no scene.

Scene ids are ``<file stem>:<first frame of the window>`` (the frame as an integer when it is
one), track ids the file's agent ids (integers printed without ``.0``), so predictions join back
onto the raw rows. Frames are compared after rounding to 6 decimals (times such as 0.30000000004).

A bad file (a row with another number of fields, a missing, non-numeric or non-finite value, a
duplicate (frame, id), undecodable bytes, no complete window) raises
:class:`~fimp.data.errors.DataFileError` naming the line, so ``prepare`` skips and lists it.

ETH/UCY (``ethucy``) is this table with fixed settings: tab-separated ``frame id x y``, 0.4 s per
frame, 8 observed + 12 future frames, stride 1, every agent a pedestrian, no lanes; files are
``<fold>/<split>/*.txt`` (see ``docs/data.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fimp.data.errors import DataFileError, PrepareError
from fimp.data.scene import MIN_HISTORY_STEPS, AgentTracks, LaneSegments, ObjectType, Scene, SceneError
from fimp.data.sources import Option, Source

__all__ = ["TableSpec", "read_table", "table_scenes", "TableSource", "EthUcySource", "TYPE_NAMES", "TABLE_SUFFIXES"]

TABLE_SUFFIXES = (".csv", ".txt", ".tsv", ".dat", ".ssv")
_DELIMITERS = {"auto": None, "comma": ",", "semicolon": ";", "tab": "\t", "whitespace": ""}

#: type column values (case-insensitive) -> ObjectType; integers are read as ObjectType values
TYPE_NAMES = {
    **{t.name.lower(): t for t in ObjectType},
    "ped": ObjectType.PEDESTRIAN,
    "person": ObjectType.PEDESTRIAN,
    "car": ObjectType.VEHICLE,
    "truck": ObjectType.VEHICLE,
    "van": ObjectType.VEHICLE,
    "trailer": ObjectType.VEHICLE,
    "bicycle": ObjectType.CYCLIST,
    "bicyclist": ObjectType.CYCLIST,
    "biker": ObjectType.CYCLIST,
    "bike": ObjectType.CYCLIST,
    "skater": ObjectType.CYCLIST,
    "motorcycle": ObjectType.MOTORCYCLIST,
    "cart": ObjectType.VEHICLE,
}


@dataclass(frozen=True)
class TableSpec:
    """How to read a table and cut it into scenes (every field is a ``--dataset table`` option)."""

    dt: float
    history: int
    future: int
    stride: int = 1
    frame_col: str = "0"
    id_col: str = "1"
    x_col: str = "2"
    y_col: str = "3"
    heading_col: str | None = None
    type_col: str | None = None
    delimiter: str = "auto"
    agent_type: str = "pedestrian"
    source: str = "table"

    def check(self) -> TableSpec:
        """Raise :class:`PrepareError` for impossible settings."""
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise PrepareError(f"--dt must be a positive number of seconds, got {self.dt}")
        if self.history < MIN_HISTORY_STEPS:
            raise PrepareError(f"--history must be >= {MIN_HISTORY_STEPS}, got {self.history}")
        if self.future < 1 or self.stride < 1:
            raise PrepareError(f"--future and --stride must be >= 1, got {self.future} and {self.stride}")
        if self.delimiter not in _DELIMITERS:
            raise PrepareError(f"--delimiter {self.delimiter!r}: choose from {', '.join(_DELIMITERS)}")
        if self.agent_type.lower() not in TYPE_NAMES:
            raise PrepareError(f"--agent-type {self.agent_type!r}: choose from {', '.join(sorted(TYPE_NAMES))}")
        cols = [c for c in (self.frame_col, self.id_col, self.x_col, self.y_col, self.heading_col, self.type_col) if c]
        if len(set(cols)) != len(cols):
            raise PrepareError(f"the columns {cols} must be different")
        return self


@dataclass(eq=False)
class Table:
    """The rows of one table file, checked. ``line`` is each row's 1-based line number."""

    path: Path
    frame: np.ndarray  # float64 [R], rounded to 6 decimals
    track: np.ndarray  # str [R]
    xy: np.ndarray  # float64 [R, 2]
    heading: np.ndarray | None  # float64 [R]
    otype: np.ndarray  # int8 [R]
    line: np.ndarray  # int64 [R]


def _split_lines(path: Path, delimiter: str) -> tuple[list[list[str]], list[int]]:
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DataFileError(path, f"cannot read ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise DataFileError(path, f"not UTF-8 text (byte {e.start})") from None
    rows, lines = [], []
    sep = _DELIMITERS[delimiter]
    for i, ln in enumerate(text.splitlines(), 1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        if sep is None:  # auto, decided on the first row
            sep = "," if "," in s else ";" if ";" in s else ""
        rows.append([f.strip() for f in (s.split(sep) if sep else s.split())])
        lines.append(i)
    return rows, lines


def _printable(s: str, n: int = 40) -> str:
    """A field as it may be echoed in a message: no control characters, cut to ``n``."""
    s = "".join(c if c.isprintable() else "?" for c in s)
    return s if len(s) <= n else s[:n] + "..."


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _column(path: Path, spec: str, header: list[str] | None, width: int, what: str) -> int:
    if spec.isdigit():
        k = int(spec)
        if k >= width:
            raise DataFileError(path, f"{what} column {k} does not exist (the rows have {width} fields)")
        return k
    if header is None:
        raise DataFileError(path, f"{what} column {spec!r} is a name but the file has no header row")
    low = [h.lower() for h in header]
    if spec.lower() not in low:
        raise DataFileError(path, f"no {what} column {spec!r} in the header ({', '.join(map(_printable, header))})")
    return low.index(spec.lower())


def _floats(path: Path, values: list[str], lines: list[int], what: str) -> np.ndarray:
    try:
        out = np.asarray(values, dtype=np.float64)
    except ValueError:
        for v, ln in zip(values, lines, strict=True):
            if not _is_number(v):
                raise DataFileError(path, f"line {ln}: {what} {_printable(v)!r} is not a number") from None
        raise
    bad = ~np.isfinite(out)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataFileError(path, f"line {lines[k]}: {what} is {_printable(values[k])!r} (not finite)")
    return out


def read_table(path: str | Path, spec: TableSpec) -> Table:
    """Read and check one table file (see the module docstring); raises :class:`DataFileError`."""
    path = Path(path)
    rows, lines = _split_lines(path, spec.delimiter)
    if not rows:
        raise DataFileError(path, "no data rows")
    header = None
    numeric = [spec.frame_col, spec.x_col, spec.y_col]  # the fields that must be numbers in a data row
    names_given = any(not c.isdigit() for c in (*numeric, spec.id_col))
    first = rows[0]
    if names_given or not all(int(c) < len(first) and _is_number(first[int(c)]) for c in numeric):
        header, rows, lines = rows[0], rows[1:], lines[1:]
        if not rows:
            raise DataFileError(path, "no data rows after the header")
    width = len(header) if header is not None else len(rows[0])
    widths = np.fromiter((len(r) for r in rows), np.int64, len(rows))
    if (widths != width).any():
        k = int(np.flatnonzero(widths != width)[0])
        raise DataFileError(path, f"line {lines[k]}: {widths[k]} fields, expected {width}")
    cols = {
        what: _column(path, c, header, width, what)
        for what, c in (("frame", spec.frame_col), ("id", spec.id_col), ("x", spec.x_col), ("y", spec.y_col),
                        ("heading", spec.heading_col), ("type", spec.type_col))
        if c is not None
    }
    col = {what: [r[k] for r in rows] for what, k in cols.items()}
    frame = np.round(_floats(path, col["frame"], lines, "frame"), 6)
    x = _floats(path, col["x"], lines, "x")
    y = _floats(path, col["y"], lines, "y")
    heading = _floats(path, col["heading"], lines, "heading") if "heading" in col else None
    ids = col["id"]
    empty = [k for k, v in enumerate(ids) if not v]
    if empty:
        raise DataFileError(path, f"line {lines[empty[0]]}: empty id")
    try:
        num = np.asarray(ids, dtype=np.float64)
        if np.isfinite(num).all() and (num == np.round(num)).all() and np.abs(num).max() < 2**53:
            ids = [str(int(v)) for v in num]  # "12.0" -> "12", as the raw files mean it
    except ValueError:
        pass
    track = np.asarray([_printable(v, 64) for v in ids])
    if "type" in col:
        otype = np.empty(len(rows), np.int8)
        for k, v in enumerate(col["type"]):
            t = TYPE_NAMES.get(v.lower())
            if t is None and v.lstrip("-").isdigit() and int(v) in {int(o) for o in ObjectType}:
                t = ObjectType(int(v))
            if t is None:
                raise DataFileError(path, f"line {lines[k]}: unknown agent type {_printable(v)!r}")
            otype[k] = t
    else:
        otype = np.full(len(rows), TYPE_NAMES[spec.agent_type.lower()], np.int8)
    line = np.asarray(lines, np.int64)
    # duplicate (frame, id): two positions for one agent at one time
    order = np.lexsort((track, frame))
    same = (frame[order][1:] == frame[order][:-1]) & (track[order][1:] == track[order][:-1])
    if same.any():
        k = int(np.flatnonzero(same)[0])
        a, b = sorted((int(line[order][k]), int(line[order][k + 1])))
        raise DataFileError(path, f"lines {a} and {b}: duplicate row for id {track[order][k]} at frame {frame[order][k]:g}")
    return Table(path, frame, track, np.stack([x, y], -1), heading, otype, line)


def _id_order(track: np.ndarray) -> np.ndarray:
    """Sort key of the unique ids: numeric ids by value, others after them by string."""
    uniq = np.unique(track)
    num = np.array([float(t) if _is_number(t) else np.inf for t in uniq])
    return uniq[np.lexsort((uniq, num))]


def _frame_label(f: float) -> str:
    return str(int(f)) if f == int(f) else f"{f:g}"


def table_scenes(table: Table, spec: TableSpec, stats: dict | None = None) -> list[Scene]:
    """Cut a checked table into scenes (see the module docstring). ``stats`` (optional) gets the
    counts ``windows`` (all windows) and ``windows_without_scored`` added to it."""
    w = spec.history + spec.future
    frames, fidx = np.unique(table.frame, return_inverse=True)
    ids = _id_order(table.track)
    rank = {t: i for i, t in enumerate(ids.tolist())}
    code = np.fromiter((rank[t] for t in table.track.tolist()), np.int64, len(table.track))
    order = np.lexsort((code, fidx))
    fidx, code = fidx[order], code[order]
    xy = table.xy[order]
    head = table.heading[order] if table.heading is not None else None
    otype_rows = table.otype[order]
    starts = list(range(0, len(frames) - w + 1, spec.stride))
    bounds = np.searchsorted(fidx, np.arange(len(frames) + 1))
    scenes: list[Scene] = []
    empty = 0
    stem = table.path.stem
    for s in starts:
        r0, r1 = bounds[s], bounds[s + w]
        agents_c, inv = np.unique(code[r0:r1], return_inverse=True)
        t = fidx[r0:r1] - s
        n = len(agents_c)
        valid = np.zeros((n, w), bool)
        valid[inv, t] = True
        scored = valid.all(1)
        if not scored.any():
            empty += 1
            continue
        keep = scored | (valid[:, : spec.history].sum(1) >= MIN_HISTORY_STEPS)
        pos = np.zeros((n, w, 2), np.float64)
        pos[inv, t] = xy[r0:r1]
        heading = np.zeros((n, w), np.float32)
        if head is not None:
            heading[inv, t] = head[r0:r1]
        otype = np.zeros(n, np.int8)
        otype[inv] = otype_rows[r0:r1]
        focal = np.zeros(n, bool)
        focal[int(np.flatnonzero(scored)[0])] = True
        k = np.flatnonzero(keep)
        agents = AgentTracks(
            track_id=ids[agents_c[k]],
            object_type=otype[k],
            is_focal=focal[k],
            is_scored=scored[k],
            is_av=np.zeros(len(k), bool),
            position=pos[k],
            heading=heading[k],
            heading_valid=valid[k] if head is not None else np.zeros((len(k), w), bool),
            valid=valid[k],
        )
        scene = Scene(
            scene_id=f"{stem}:{_frame_label(frames[s])}",
            source=spec.source,
            city=stem,
            dt=float(spec.dt),
            num_history=spec.history,
            num_future=spec.future,
            agents=agents,
            lanes=LaneSegments.empty(),
        )
        try:
            scenes.append(scene.validate())
        except SceneError as e:
            raise DataFileError(table.path, str(e)) from None
    if stats is not None:
        stats["windows"] = stats.get("windows", 0) + len(starts)
        stats["windows_without_scored"] = stats.get("windows_without_scored", 0) + empty
    if not scenes:
        what = f"{len(frames)} distinct frames" if len(frames) < w else f"{len(starts)} windows"
        raise DataFileError(
            table.path,
            f"no complete window: {what}, none with an agent present in all {w} frames "
            f"({spec.history} history + {spec.future} future)",
        )
    return scenes


def _list_tables(root: Path, split: str | None, what: str, split_folder: bool) -> list[Path]:
    """The table files of a split: ``root/<split>/``, or ``root`` itself when it is that split's
    folder (or, with ``split_folder=False``, any folder of tables: the split is then a label)."""
    if root.is_file():
        return [root]
    cands = [root / split] if split else []
    if not split or root.name == split or not split_folder:
        cands.append(root)
    for d in cands:
        if d.is_dir():
            files = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in TABLE_SUFFIXES)
            if files:
                return files
    raise PrepareError(
        f"no {what} files ({', '.join('*' + s for s in TABLE_SUFFIXES)}) for split {split!r} under {root} "
        f"(expected {root}/{split or '<split>'}/*.txt or the files in {root})"
    )


def _col_spec(v) -> str | None:
    return None if v is None or v == "" else str(v)


class TableSource(Source):
    name = "table"
    description = "any trajectory table (CSV or whitespace; frame/time, id, x, y[, heading, type])"
    options = (
        Option("dt", "seconds per frame (required)", type=float),
        Option("history", "history (observed) frames per scene, current one included", default=8, type=int),
        Option("future", "future frames per scene", default=12, type=int),
        Option("stride", "frames between the starts of consecutive windows", default=1, type=int),
        Option("frame_col", "frame or time column, a header name or 0-based position", default="0"),
        Option("id_col", "agent id column (name or position)", default="1"),
        Option("x_col", "x column in metres (name or position)", default="2"),
        Option("y_col", "y column in metres (name or position)", default="3"),
        Option("heading_col", "optional heading column, radians CCW from +x (name or position)"),
        Option("type_col", "optional agent type column (pedestrian, car, cyclist, ... or an ObjectType int)"),
        Option("delimiter", "field separator", default="auto", choices=tuple(_DELIMITERS)),
        Option("agent_type", "type of every agent when there is no type column", default="pedestrian"),
    )

    def spec(self, options: dict) -> TableSpec:
        o = {**self.defaults(), **{k: v for k, v in options.items() if v is not None}}
        if o.get("dt") is None:
            raise PrepareError("--dataset table needs --dt (seconds per frame)")
        return TableSpec(
            dt=float(o["dt"]), history=int(o["history"]), future=int(o["future"]), stride=int(o["stride"]),
            frame_col=str(o["frame_col"]), id_col=str(o["id_col"]), x_col=str(o["x_col"]), y_col=str(o["y_col"]),
            heading_col=_col_spec(o.get("heading_col")), type_col=_col_spec(o.get("type_col")),
            delimiter=str(o["delimiter"]), agent_type=str(o["agent_type"]), source=self.name,
        ).check()

    def resolve(self, root: Path, split: str | None, options: dict) -> dict:
        opts = super().resolve(root, split, options)
        self.spec(opts)
        return opts

    def horizons(self, options: dict) -> tuple[int, int]:
        s = self.spec(options)
        return s.history, s.future

    def list_files(self, root: Path, split: str | None, options: dict) -> list[Path]:
        return _list_tables(root, split, "trajectory table", split_folder=False)

    def load(self, path: Path, options: dict) -> list[Scene]:
        spec = self.spec(options)
        return table_scenes(read_table(path, spec), spec)


#: the fixed settings of the ETH/UCY protocol (see the module docstring)
ETHUCY = TableSpec(dt=0.4, history=8, future=12, stride=1, delimiter="whitespace", agent_type="pedestrian",
                   source="ethucy")


class EthUcySource(Source):
    name = "ethucy"
    description = "ETH/UCY pedestrians, <fold>/{train,val,test}/*.txt (frame id x y), the standard 8 + 12 protocol"
    options = ()

    def horizons(self, options: dict) -> tuple[int, int]:
        return ETHUCY.history, ETHUCY.future

    def list_files(self, root: Path, split: str | None, options: dict) -> list[Path]:
        return _list_tables(root, split, "ETH/UCY", split_folder=True)

    def load(self, path: Path, options: dict) -> list[Scene]:
        return table_scenes(read_table(path, ETHUCY), ETHUCY)

    def detect(self, path: Path) -> list[Path] | None:
        files = [path] if path.is_file() else sorted(p for pat in ("*.txt", "*/*.txt") for p in path.glob(pat))
        files = [p for p in files if p.suffix == ".txt" and _looks_like_ethucy(p)]
        return files or None

    def summary_extra(self, options: dict) -> dict:
        return {"protocol": {"dt": ETHUCY.dt, "history": ETHUCY.history, "future": ETHUCY.future,
                             "stride": ETHUCY.stride, "scored": "present in all 20 frames",
                             "focal": "first scored pedestrian by id"}}


def _looks_like_ethucy(p: Path) -> bool:
    try:
        with p.open("rb") as f:
            first = f.readline(256).decode("ascii", "replace").split()
    except OSError:
        return False
    return len(first) == 4 and all(_is_number(x) for x in first)
