"""Run SUMO for one shard and read its floating-car data (FCD) into dense track arrays.

FCD is written as zstd-compressed parquet (x, y, angle, speed, type), starting after the
warm-up (``--device.fcd.begin``). SUMO reports the centre of the *front bumper* and a
navigational angle (degrees clockwise from north); :func:`read_tracks` converts both to the
scene convention: the vehicle centre (shifted back by half the vType length) and a yaw in
radians counter-clockwise from +x.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fimp.data.scene import ObjectType
from fimp.data.simtraffic.demand import PED_LENGTH, PED_TYPE, Demand
from fimp.data.simtraffic.sumo_env import GridlockError, SimError, binary, run

__all__ = ["SimStats", "Tracks", "run_sumo", "parse_statistics", "check_gridlock", "read_tracks", "DT"]

DT = 0.1  # simulation step and FCD sampling period (10 Hz, like Argoverse)


@dataclass(frozen=True)
class SimStats:
    loaded: int = 0
    inserted: int = 0
    running: int = 0
    waiting: int = 0
    teleports: int = 0
    teleports_jam: int = 0
    teleports_yield: int = 0
    teleports_wrong_lane: int = 0
    persons: int = 0


@dataclass(eq=False)
class Tracks:
    """Dense per-agent arrays of one simulation's recording, [V, S] with S recorded steps."""

    ids: np.ndarray  # str [V]
    object_type: np.ndarray  # int8 [V]
    position: np.ndarray  # float64 [V, S, 2], vehicle centre
    heading: np.ndarray  # float32 [V, S], radians CCW from +x
    speed: np.ndarray  # float32 [V, S]
    valid: np.ndarray  # bool [V, S]
    begin: float  # time of step 0 in seconds


def run_sumo(
    net_file: Path,
    demand: Demand,
    workdir: Path,
    warmup_s: float,
    end_s: float,
    seed: int,
    what: str = "sumo",
) -> tuple[Path, Path | None, SimStats]:
    """Simulate until ``end_s``; returns (vehicle FCD parquet, person FCD parquet or None, stats)."""
    fcd = (workdir / "fcd.parquet").resolve()
    pfcd = (workdir / "pfcd.parquet").resolve() if demand.max_persons else None
    stats = (workdir / "stats.xml").resolve()
    args: list[str | Path] = [
        binary("sumo"), "-n", net_file, "-a", demand.vtypes_file, "-r", ",".join(str(f) for f in demand.route_files),
        "--step-length", f"{DT}", "--end", f"{end_s:.1f}", "--seed", str(seed), "--no-step-log", "--no-warnings",
        "--fcd-output", fcd, "--output.compression", "zstd", "--fcd-output.attributes", "x,y,angle,speed,type",
        "--device.fcd.begin", f"{warmup_s:.1f}",
        "--max-num-vehicles", str(demand.max_vehicles), "--max-depart-delay", "10",
        "--time-to-teleport", "90", "--ignore-junction-blocker", "15", "--lanechange.duration", "3",
        "--collision.action", "warn", "--statistic-output", stats, "--duration-log.disable",
    ]
    if pfcd is not None:
        args += ["--person-fcd-output", pfcd, "--max-num-persons", str(demand.max_persons)]
    run(args, what, cwd=workdir)
    if not fcd.is_file():
        raise SimError(f"{what}: sumo wrote no FCD output {fcd}")
    return fcd, (pfcd if pfcd is not None and pfcd.is_file() else None), parse_statistics(stats)


def parse_statistics(path: Path) -> SimStats:
    """Counts from SUMO's ``--statistic-output`` file."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        raise SimError(f"cannot read SUMO statistics {path}: {e}") from None

    def get(tag: str, attr: str) -> int:
        el = root.find(tag)
        return int(float(el.get(attr, 0))) if el is not None else 0

    return SimStats(
        loaded=get("vehicles", "loaded"),
        inserted=get("vehicles", "inserted"),
        running=get("vehicles", "running"),
        waiting=get("vehicles", "waiting"),
        teleports=get("teleports", "total"),
        teleports_jam=get("teleports", "jam"),
        teleports_yield=get("teleports", "yield"),
        teleports_wrong_lane=get("teleports", "wrongLane"),
        persons=get("persons", "loaded"),
    )


def check_gridlock(stats: SimStats, max_vehicles: int, what: str = "simulation") -> None:
    """Raise :class:`GridlockError` when the run jammed.

    Criteria: more teleports than 5 % of the inserted vehicles plus 10, or fewer than 20 % of
    the vehicle cap inserted in total (traffic could not even enter the network).
    """
    if stats.teleports > 0.05 * stats.inserted + 10:
        raise GridlockError(
            f"{what}: gridlock: {stats.teleports} teleports ({stats.teleports_jam} jam, {stats.teleports_yield} yield) "
            f"for {stats.inserted} inserted vehicles; lower the demand"
        )
    if stats.inserted < 0.2 * max_vehicles:
        raise GridlockError(
            f"{what}: gridlock: only {stats.inserted} vehicles could be inserted (cap {max_vehicles}, "
            f"{stats.waiting} waiting)"
        )


def _read_fcd(path: Path, prefix: str) -> dict[str, np.ndarray] | None:
    import pyarrow.parquet as pq

    cols = ["timestep_time", f"{prefix}_id", f"{prefix}_x", f"{prefix}_y", f"{prefix}_angle", f"{prefix}_speed",
            f"{prefix}_type"]
    try:
        table = pq.read_table(path, columns=cols)
    except Exception as e:  # pyarrow raises several types for broken files
        if "No match for FieldRef" in str(e) or "not in schema" in str(e):
            return None  # no person moved during the recording
        raise SimError(f"cannot read FCD {path}: {e}") from None
    # SUMO writes a row with empty fields for every time step at which no agent of this kind exists
    # (seen in person FCD when every pedestrian has left): such rows carry no agent
    import pyarrow.compute as pc

    table = table.filter(pc.is_valid(table.column(f"{prefix}_id")))
    if table.num_rows == 0:
        return None
    out = {"time": table.column("timestep_time").to_numpy()}
    for k in ("id", "type"):
        enc = table.column(f"{prefix}_{k}").combine_chunks().dictionary_encode()
        out[k] = enc.indices.to_numpy(zero_copy_only=False)
        out[k + "_names"] = np.asarray(enc.dictionary.to_pylist(), dtype=str)
    for k in ("x", "y"):
        out[k] = table.column(f"{prefix}_{k}").to_numpy().astype(np.float64)
    for k in ("angle", "speed"):
        out[k] = table.column(f"{prefix}_{k}").to_numpy().astype(np.float32)
    return out


def read_tracks(
    fcd: Path, pfcd: Path | None, demand: Demand, begin: float, num_steps: int
) -> Tracks:
    """Dense tracks of every vehicle and person over ``num_steps`` steps from ``begin``.

    Positions are moved from the front bumper to the centre (length / 2 back along the heading).
    """
    lengths = {v.id: v.length for v in demand.vtypes}
    otypes = {v.id: v.object_type for v in demand.vtypes}
    parts = []
    for path, prefix in ((fcd, "vehicle"), (pfcd, "person")):
        if path is None:
            continue
        d = _read_fcd(path, prefix)
        if d is None:
            continue
        tnames = d["type_names"]
        if prefix == "person":
            tl = np.array([PED_LENGTH if n == PED_TYPE else lengths.get(n, PED_LENGTH) for n in tnames], np.float64)
            to = np.full(len(tnames), int(ObjectType.PEDESTRIAN), np.int8)
        else:
            missing = [n for n in tnames if n not in lengths]
            if missing:
                raise SimError(f"FCD {path}: vehicle type {missing[0]!r} is not one of the generated vTypes")
            tl = np.array([lengths[n] for n in tnames], np.float64)
            to = np.array([otypes[n] for n in tnames], np.int8)
        parts.append((d, tl, to))
    names = np.concatenate([p[0]["id_names"] for p in parts]) if parts else np.zeros(0, str)
    n_agents = len(names)
    pos = np.zeros((n_agents, num_steps, 2), np.float64)
    heading = np.zeros((n_agents, num_steps), np.float32)
    speed = np.zeros((n_agents, num_steps), np.float32)
    valid = np.zeros((n_agents, num_steps), bool)
    otype = np.full(n_agents, int(ObjectType.UNKNOWN), np.int8)
    base = 0
    for d, tl, to in parts:
        step = np.rint((d["time"] - begin) / DT).astype(np.int64)
        keep = (step >= 0) & (step < num_steps)
        row = d["id"][keep].astype(np.int64) + base
        st = step[keep]
        yaw = np.radians(90.0 - d["angle"][keep].astype(np.float64))
        half = tl[d["type"][keep]] / 2.0
        pos[row, st, 0] = d["x"][keep] - half * np.cos(yaw)
        pos[row, st, 1] = d["y"][keep] - half * np.sin(yaw)
        # wrap to (-pi, pi]
        heading[row, st] = np.angle(np.exp(1j * yaw)).astype(np.float32)
        speed[row, st] = d["speed"][keep]
        valid[row, st] = True
        # an agent keeps the type of its first record
        first = np.unique(d["id"], return_index=True)
        otype[first[0] + base] = to[d["type"][first[1]]]
        base += len(d["id_names"])
    return Tracks(ids=names, object_type=otype, position=pos, heading=heading, speed=speed, valid=valid, begin=begin)
