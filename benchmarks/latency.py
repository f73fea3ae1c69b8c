"""Standard FIMP speed sweep on synthetic Argoverse-1-sized scenes.

Writes benchmarks/results/latency.json (every measurement, as ``fimp bench`` reports it) and
benchmarks/results/latency.md (a short table against the HiVT reference targets).

    python benchmarks/latency.py                 # full sweep (several minutes on one core)
    python benchmarks/latency.py --quick         # latency only, no training steps
    python benchmarks/latency.py --threads 1     # only the 1-thread rows

Every configuration runs in its own process, so the peak memory (max RSS) is its own.
Targets (1 thread, this machine kind, HiVT official code at the same sizes): paper preset
(C = 128) <= ~110 ms per scene and <= ~13 s per batch-32 training step; small preset
(C = 64) <= ~55 ms and <= ~5 s. On an H100: <= 10 ms per scene at batch 1.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
TARGETS = {"paper": (110.0, 13000.0), "small": (55.0, 5000.0)}  # (ms per scene, ms per train step)


def _bench(args: list[str], timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, "-m", "fimp", "bench", *args, "--json", str(out), "--quiet"]
        subprocess.run(cmd, check=True, timeout=timeout)
        return json.loads(out.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["paper", "small"])
    ap.add_argument("--agents", nargs="+", type=int, default=[10, 30, 60])
    ap.add_argument("--threads", nargs="+", type=int, default=None, help="default: 1 and all cores")
    ap.add_argument("--train-batch", type=int, default=32)
    ap.add_argument("--train-runs", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true", help="no training steps")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    threads = args.threads or sorted({1, os.cpu_count() or 1})
    rows = []
    t_start = time.time()
    load_start = os.getloadavg()
    plan = []
    for preset in args.presets:
        for th in threads:
            for n in args.agents:
                plan.append((preset, n, th, 0 if args.quick or n != 30 else args.train_batch, True))
        if not args.quick and 1 in threads:
            # the same 1-thread training row with glibc's default allocator settings
            plan.append((preset, 30, 1, args.train_batch, False))
    for preset, n, th, train, tune in plan:
        cli = [
            "--preset", preset, "--agents", str(n), "--lanes", "400", "--batch", "1",
            "--threads", str(th), "--train-batch", str(train), "--train-runs", str(args.train_runs),
            "--device", args.device,
        ]
        if not tune:
            cli.append("--no-malloc-tune")
        print(f"[{time.time() - t_start:6.0f}s] {preset} agents={n} threads={th} train_batch={train} malloc_tune={tune}", flush=True)
        rows.append(_bench(cli, timeout=3600))
        r = rows[-1]
        msg = f"    latency {r['latency_ms']['median']:.1f} ms (p90 {r['latency_ms']['p90']:.1f}, cpu {r['latency_cpu_ms']['median']:.1f})"
        if "train_step_ms" in r:
            msg += f", train step {r['train_step_ms']['median'] / 1000:.2f} s (cpu {r['train_step_cpu_ms']['median'] / 1000:.2f} s)"
        print(msg, flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": rows[0]["machine"] if rows else "",
        "torch_version": rows[0]["torch_version"] if rows else "",
        "loadavg_start": load_start,
        "loadavg_end": os.getloadavg(),
    }
    (args.out / "latency.json").write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")
    lines = [
        "# FIMP latency (synthetic AV1-sized scenes: 20 + 30 steps, 6 modes, ~400 lane segments)",
        "",
        f"Machine: {meta['machine']}; torch {meta['torch_version']}; device {args.device}.",
        f"Load average (1 min) at start / end of the sweep: {meta['loadavg_start'][0]:.1f} / {meta['loadavg_end'][0]:.1f}.",
        "Forward: batch 1, eval, median / p90 of 20 calls after 3 warm-up calls. Train step: batch 32,",
        "forward + backward + AdamW, median of the timed steps after one warm-up step.",
        "",
        "| preset | params | agents | threads | malloc tuned | forward ms (median / p90) | forward CPU ms | target ms "
        "| train step s | train step CPU s | target s | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        tgt = TARGETS.get(r["preset"], (None, None))
        one = r["threads"] == 1 and args.device == "cpu" and r["agents"] == 30
        has_train = "train_step_ms" in r
        train = f"{r['train_step_ms']['median'] / 1000:.2f}" if has_train else "-"
        train_cpu = f"{r['train_step_cpu_ms']['median'] / 1000:.2f}" if has_train else "-"
        lines.append(
            f"| {r['preset']} | {r['params'] / 1e6:.2f} M | {r['agents']} | {r['threads']} | "
            f"{'yes' if r.get('malloc_tuned') else 'no'} | "
            f"{r['latency_ms']['median']:.1f} / {r['latency_ms']['p90']:.1f} | {r['latency_cpu_ms']['median']:.1f} | "
            f"{tgt[0] if one and tgt[0] else '-'} | {train} | {train_cpu} | "
            f"{tgt[1] / 1000 if one and has_train and tgt[1] else '-'} | {r['peak_memory_mb']:.0f} |"
        )
    lines += [
        "",
        "Targets: HiVT (the paper's baseline, official code, same sizes) measured on this machine kind",
        "with 1 thread; they apply to the 30-agent, 1-thread rows. The development machine is shared",
        "with other jobs, so wall times vary by 20% or more between runs; the CPU-time columns count",
        "only this process's time (closer to what an idle machine gives). 'malloc tuned': glibc",
        "mmap/trim thresholds raised (fimp.commands.bench.tune_glibc_malloc), which removes the page",
        "faults of re-allocating large activations every training step.",
    ]
    (args.out / "latency.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'latency.json'} and {args.out / 'latency.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
