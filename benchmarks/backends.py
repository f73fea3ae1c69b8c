"""Forward latency of the inference backends (torch, torchscript, onnxruntime) side by side.

Batch 1, one thread, eval mode, randomly initialised models on synthetic Argoverse-sized scenes
(``fimp bench`` per backend, interleaved so that load on a shared machine hits all alike).
Writes ``benchmarks/results/backends.json`` and ``benchmarks/results/backends.md``.

    python benchmarks/backends.py [--runs 10] [--sizes 30x400 100x2000] [--presets paper small]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from fimp.commands.bench import machine_description, run_benchmark  # noqa: E402

BACKENDS = ("torch", "torchscript", "onnxruntime")
RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds per backend (the best median is kept)")
    ap.add_argument("--sizes", nargs="+", default=["30x400", "100x2000"], help="AGENTSxLANES")
    ap.add_argument("--presets", nargs="+", default=["paper", "small"])
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    rows = []
    for preset in args.presets:
        for size in args.sizes:
            agents, lanes = (int(v) for v in size.split("x"))
            best: dict[str, dict] = {}
            for _ in range(args.rounds):
                for be in BACKENDS:
                    r = run_benchmark(preset=preset, agents=agents, lanes=lanes, runs=args.runs, warmup=3, backend=be)
                    if be not in best or r["latency_cpu_ms"]["median"] < best[be]["latency_cpu_ms"]["median"]:
                        best[be] = r
            for be in BACKENDS:
                r = best[be]
                rows.append({"preset": preset, "agents": agents, "lanes": lanes, "backend": be,
                             "wall_ms": r["latency_ms"]["median"], "cpu_ms": r["latency_cpu_ms"]["median"]})
                print(json.dumps(rows[-1]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    import onnxruntime
    import torch

    meta = {"machine": machine_description(), "torch": torch.__version__, "onnxruntime": onnxruntime.__version__,
            "threads": 1, "batch": 1, "runs": args.runs, "rounds": args.rounds}
    (args.out / "backends.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    lines = [
        "# Inference backends: forward latency, batch 1, 1 thread",
        "",
        f"`python benchmarks/backends.py` on {meta['machine']} (torch {meta['torch']}, onnxruntime "
        f"{meta['onnxruntime']}); median of {args.runs} calls, best of {args.rounds} interleaved rounds. "
        "CPU = process CPU time per call, wall = wall-clock time (the machine is shared, so wall times "
        "include waiting for the core).",
        "",
        "| preset | agents | lanes | backend | CPU ms | wall ms | CPU vs torch |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = next(x for x in rows if x["preset"] == r["preset"] and x["agents"] == r["agents"] and x["backend"] == "torch")
        lines.append(f"| {r['preset']} | {r['agents']} | {r['lanes']} | {r['backend']} | {r['cpu_ms']:.1f} | "
                     f"{r['wall_ms']:.1f} | {r['cpu_ms'] / ref['cpu_ms']:.2f}x |")
    (args.out / "backends.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
