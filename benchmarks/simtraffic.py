"""SUMO dataset generation speed: scenes/s and MB per 1 000 scenes, 1 and 2 workers.

Runs ``fimp.data.simtraffic.generate`` for a preset (default ``demo``, about 3 000 scenes)
into a temporary folder, once per worker count, interleaved ``--reps`` times, and reports
the best and median of each. Writes benchmarks/results/simtraffic.json and simtraffic.md.

Reference (a prototype on this 2-vCPU machine kind, maps stored once per network instead of
per scene): about 26 scenes/s on 1 process, 37 on 2, 6.5 KB per scene.

The machine may be shared: the load average before and after each run is recorded, and
timings vary up to 2x on this VM (docs/sumo.md), so compare only runs of one invocation.

Usage: python benchmarks/simtraffic.py [--preset demo] [--scenes N] [--workers 1 2] [--reps 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
REFERENCE = {"scenes_per_s": {"1": 26.0, "2": 37.0}, "kb_per_scene": 6.5}


def _run(preset: str, scenes: int | None, workers: int, seed: int) -> dict:
    from fimp.data.simtraffic import generate

    with tempfile.TemporaryDirectory(prefix="fimp-simbench-") as tmp:
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        s = generate(Path(tmp) / "out", preset=preset, scenes=scenes, workers=workers, seed=seed, progress=False)
        wall = time.perf_counter() - t0
        load1 = os.getloadavg()[0]
    n = s["scenes"]["total"]
    return {
        "workers": workers,
        "scenes": n,
        "wall_s": round(wall, 2),
        "scenes_per_s": round(n / wall, 2),
        "mb_per_1000_scenes": round(s["disk_mb"] / n * 1000, 3),
        "kb_per_scene": s["kb_per_scene"],
        "sum_over_shards_s": s["generation_time_s"]["sum_over_shards"],
        "stages_sum_s": s["generation_time_s"]["stages_sum"],
        "loadavg_before_after": [round(load0, 2), round(load1, 2)],
        "agents_per_scene_p50": s["agents_per_scene"]["p50"],
        "lanes_per_scene_p50": s["lanes_per_scene"]["p50"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--scenes", type=int, default=None, help="override the preset's scene count")
    ap.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    runs = []
    for rep in range(args.reps):
        for w in args.workers:
            r = _run(args.preset, args.scenes, w, args.seed)
            r["rep"] = rep
            runs.append(r)
            print(json.dumps(r))
    best = {}
    for w in args.workers:
        rs = [r for r in runs if r["workers"] == w]
        best[str(w)] = {
            "best_scenes_per_s": max(r["scenes_per_s"] for r in rs),
            "median_scenes_per_s": statistics.median(r["scenes_per_s"] for r in rs),
            "mb_per_1000_scenes": rs[0]["mb_per_1000_scenes"],
        }
    result = {
        "benchmark": "simtraffic",
        "preset": args.preset,
        "scenes": args.scenes,
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs ({platform.platform()})",
        "note": "shared 2-vCPU dev machine: other jobs may run at the same time (see loadavg)",
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        "runs": runs,
        "summary": best,
        "reference": REFERENCE,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "simtraffic.json").write_text(json.dumps(result, indent=2))
    lines = [
        f"# SUMO dataset generation (`{args.preset}` preset)",
        "",
        f"{result['machine']}; {result['note']}; {result['time']}.",
        "",
        "| workers | scenes | wall s | scenes/s | reference scenes/s | MB / 1000 scenes | load avg before/after |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        ref = REFERENCE["scenes_per_s"].get(str(r["workers"]), "-")
        lines.append(f"| {r['workers']} | {r['scenes']} | {r['wall_s']} | {r['scenes_per_s']} | {ref} | "
                     f"{r['mb_per_1000_scenes']} | {r['loadavg_before_after'][0]} / {r['loadavg_before_after'][1]} |")
    lines += [
        "",
        f"Reference disk use: {REFERENCE['kb_per_scene']} KB per scene for a prototype that stored each network's map "
        "once; the fimp cache stores the lane segments within 100 m in every scene (the common format of all sources), "
        "so its size per scene is larger.",
    ]
    (args.out / "simtraffic.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
