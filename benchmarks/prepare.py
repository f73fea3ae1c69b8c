"""Preparation speed: scenes/s per worker and peak memory for AV1 and AV2.

* AV1: a generated city-sized vector map (about 10 000 lanes of 10 centerline points on a street
  grid, written in the released XML layout) and generated 50-step sequence CSVs (5-60 tracks,
  OTHERS with partial spans), in a temporary folder.
* AV2: the real sample scenario (../shared/data/argoverse2/) copied N times under different
  scenario ids into a temporary folder (never into the repository).

Each phase runs in a fresh single-worker process (``fimp.data.prepare.prepare`` with
``workers=1``: read, build, validate, write compressed shards), so the per-worker rate and that
process's peak RSS (``resource.getrusage``) are clean. The map is parsed once per process; its
time is reported separately. Extrapolation to 8 cores assumes linear scaling over workers
(each worker is independent; disk and a shared machine can make it worse).

Usage: python benchmarks/prepare.py [--av1-files 600] [--av2-copies 300]
Writes benchmarks/results/prepare.json and prepare.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
AV2_SID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV1_TRAIN, AV2_TRAIN, CORES = 205_942, 199_908, 8


# ------------------------------------------------------------------------ generated AV1 data


def write_city_map(folder: Path, spacing: float = 60.0, extent: float = 1800.0, piece: float = 20.0) -> int:
    """A street grid: one lane per direction per street, cut into ``piece``-metre lanes of 10 points."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    coords = np.arange(0.0, extent + 1e-6, spacing)
    nodes, ways = [], []
    nid, lid = 0, 1_000_000
    steps = np.arange(0.0, extent, piece)
    for axis in (0, 1):
        for c in coords:
            for direction, offset in ((1, -1.9), (-1, 1.9)):
                for s in steps:
                    a, b = (s, s + piece) if direction > 0 else (s + piece, s)
                    t = np.linspace(a, b, 10)
                    pts = np.stack([t, np.full(10, c + offset)], 1) if axis == 0 else np.stack([np.full(10, c + offset), t], 1)
                    refs = []
                    for x, y in pts:
                        nodes.append(f'<node id="{nid}" x="{x:.3f}" y="{y:.3f}" />')
                        refs.append(nid)
                        nid += 1
                    inter = bool(rng.random() < 0.2)
                    ways.append(
                        f'<way lane_id="{lid}"><tag k="has_traffic_control" v="{inter}" />'
                        f'<tag k="turn_direction" v="{rng.choice(["NONE", "LEFT", "RIGHT"]) if inter else "NONE"}" />'
                        f'<tag k="is_intersection" v="{inter}" /><tag k="l_neighbor_id" v="None" />'
                        f'<tag k="r_neighbor_id" v="None" />' + "".join(f'<nd ref="{r}" />' for r in refs)
                        + f'<tag k="predecessor" v="{lid - 1}" /><tag k="successor" v="{lid + 1}" /></way>'
                    )
                    lid += 1
    path = folder / "pruned_argoverse_PIT_10314_vector_map.xml"
    path.write_text("<ArgoverseVectorMap>\n" + "\n".join(nodes) + "\n" + "\n".join(ways) + "\n</ArgoverseVectorMap>\n")
    return len(ways)


def write_av1_sequences(folder: Path, n: int, extent: float = 1800.0, spacing: float = 60.0) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    for k in range(n):
        t = 315969629.0 + 0.1 * np.arange(50) + rng.uniform(-0.003, 0.003, 50)
        base = rng.uniform(200, extent - 200, 2)
        street = np.round(base[1] / spacing) * spacing - 1.9
        ntr = int(rng.integers(5, 61))
        rows = []
        for i in range(ntr):
            role = "AGENT" if i == 0 else "AV" if i == 1 else "OTHERS"
            tid = "00000000-0000-0000-0000-000000000000" if role == "AV" else f"00000000-0000-0000-0000-{(k + 1) * 1000 + i:012d}"
            if role == "OTHERS":
                a = int(rng.integers(0, 45))
                b = int(rng.integers(a + 5, 51))
            else:
                a, b = 0, 50
            x0 = base[0] + rng.uniform(-60, 60)
            y0 = street + rng.uniform(-40, 40) if role == "OTHERS" else street
            v = rng.uniform(0, 15)
            for s in range(a, b):
                rows.append((s, t[s], tid, role, x0 + v * 0.1 * s, y0))
        rows.sort(key=lambda r: r[0])  # grouped by timestamp, as released
        text = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n" + "".join(
            f"{ts:.6f},{tid},{role},{x:.6f},{y:.6f},PIT\n" for _, ts, tid, role, x, y in rows
        )
        (folder / f"{k + 1}.csv").write_text(text)


def copy_av2(root: Path, n: int) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    src = SHARED / "argoverse2" / AV2_SID
    table = pq.read_table(src / f"scenario_{AV2_SID}.parquet")
    for k in range(n):
        sid = f"{k:08d}-bench-0000-0000-000000000000"
        d = root / "train" / sid
        d.mkdir(parents=True)
        col = pa.array([sid] * table.num_rows)
        pq.write_table(table.set_column(table.schema.get_field_index("scenario_id"), "scenario_id", col),
                       d / f"scenario_{sid}.parquet")
        shutil.copy(src / f"log_map_archive_{AV2_SID}.json", d / f"log_map_archive_{sid}.json")


# ---------------------------------------------------------------------------------- phases


def _phase(dataset: str, root: str, out: str, map_dir: str | None) -> dict:
    """Runs in a fresh process: map parse (AV1), then a single-worker prepare."""
    from fimp.data.prepare import PrepareOptions, prepare

    t_map = None
    if dataset == "av1":
        from fimp.data.argoverse1 import load_city_map

        t0 = time.perf_counter()
        m = load_city_map(map_dir, "PIT")
        t_map = time.perf_counter() - t0
        rss_map = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    s = prepare(PrepareOptions(dataset=dataset, root=root, split="train", out=out, workers=1, progress=False,
                               map_dir=map_dir, shard_size=256))
    dt = time.perf_counter() - t0
    res = {
        "dataset": dataset,
        "scenes": s["num_scenes"],
        "skipped": s["num_skipped"],
        "seconds": round(dt, 3),
        "scenes_per_s_per_worker": round(s["num_scenes"] / dt, 2),
        "agents_per_scene": s["agents_per_scene"],
        "lanes_per_scene": s["lanes_per_scene"],
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    if t_map is not None:
        res.update(map_lanes=len(m), map_parse_s=round(t_map, 3), rss_after_map_mib=round(rss_map, 1))
    return res


def _run(dataset: str, root: Path, out: Path, map_dir: Path | None) -> dict:
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as ex:
        return ex.submit(_phase, dataset, str(root), str(out), str(map_dir) if map_dir else None).result()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--av1-files", type=int, default=600)
    ap.add_argument("--av2-copies", type=int, default=300)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    args = ap.parse_args()
    results: dict = {
        "machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} CPUs (shared dev machine)",
        "python": sys.version.split()[0],
        "note": "single worker per phase; 8-core times assume linear scaling over independent workers",
    }
    with tempfile.TemporaryDirectory(prefix="fimp-bench-prepare-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        nl = write_city_map(tmp / "av1" / "map_files")
        write_av1_sequences(tmp / "av1" / "train" / "data", args.av1_files)
        print(f"generated AV1: {nl} lanes, {args.av1_files} sequences in {time.perf_counter() - t0:.1f} s", flush=True)
        r1 = _run("av1", tmp / "av1", tmp / "cache-av1", tmp / "av1" / "map_files")
        r1["extrapolated_train_minutes_8_cores"] = round(AV1_TRAIN / (r1["scenes_per_s_per_worker"] * CORES) / 60, 1)
        r1["target_scenes_per_s_per_worker"] = 15
        results["av1"] = r1
        print(json.dumps(r1), flush=True)
        if (SHARED / "argoverse2" / AV2_SID).exists():
            copy_av2(tmp / "av2", args.av2_copies)
            r2 = _run("av2", tmp / "av2", tmp / "cache-av2", None)
            r2["extrapolated_train_minutes_8_cores"] = round(AV2_TRAIN / (r2["scenes_per_s_per_worker"] * CORES) / 60, 1)
            r2["target_scenes_per_s_per_worker"] = round(AV2_TRAIN / 3600 / CORES, 2)
            results["av2"] = r2
            print(json.dumps(r2), flush=True)
        else:
            results["av2"] = {"skipped": f"sample not found at {SHARED / 'argoverse2'}"}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "prepare.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = [
        "# Preparation speed (benchmarks/prepare.py)",
        "",
        f"Machine: {results['machine']}. {results['note']}.",
        "",
        "| dataset | scenes | scenes/s per worker | agents/scene (mean) | lane segments/scene (mean) | peak RSS MiB | full train split on 8 cores |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, n_train in (("av1", AV1_TRAIN), ("av2", AV2_TRAIN)):
        r = results[name]
        if "scenes" in r:
            lines.append(
                f"| {name} | {r['scenes']} | {r['scenes_per_s_per_worker']} | {r['agents_per_scene']['mean']} | "
                f"{r['lanes_per_scene']['mean']} | {r['peak_rss_mib']} | {r['extrapolated_train_minutes_8_cores']} min "
                f"({n_train:,} scenes) |"
            )
    if "map_parse_s" in results["av1"]:
        r = results["av1"]
        lines += ["", f"AV1 map: {r['map_lanes']} generated lanes parsed and indexed in {r['map_parse_s']} s "
                  f"(once per worker process; RSS after the map {r['rss_after_map_mib']} MiB)."]
    lines += ["", "Targets: AV1 >= 15 scenes/s per worker (train split < 30 min on 8 cores); "
              "AV2 train split < 60 min on 8 cores (>= 6.94 scenes/s per worker).", "",
              "Caveats: the AV1 scenes and map are generated (real PIT/MIA maps and busier sequences cost more "
              "per scene); the AV2 copies of one scenario sit in the page cache, so disk reads of a real split "
              "are not measured; the 2-core machine was shared with other jobs while this ran.", ""]
    (out / "prepare.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
