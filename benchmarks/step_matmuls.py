"""How much of a CPU training step is dense matrix products, this code vs a baseline.

A training step (forward + backward + AdamW, the batches and models of
``benchmarks/train_throughput.py``) spends part of its time in dense products (``mm``, ``addmm``,
``bmm``, ``baddbmm`` and PyTorch's fused attention, forward and backward) and the rest in
everything else (normalisation, elementwise ops, gathers, softmax, the C kernels, the
optimizer). The same function computes the same products, so the products' time bounds what
any rewrite that keeps the maths can reach. For each code and batch kind this measures:

* the step's CPU ms (median of timed steps, no profiler);
* the dense products' FLOPs per step (from their shapes, as ``latency.py --ops`` counts them:
  the fused attention's backward as the five products it computes) and their CPU ms (self time under
  ``torch.profiler``, which barely inflates large ops), hence their GFLOP/s;
* the rest: step minus products.

Writes ``benchmarks/results/step_matmuls.{json,md}``::

    python benchmarks/step_matmuls.py --baseline /tmp/base75/src --sim /tmp/sim-demo/train
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import train_throughput as tt  # noqa: E402  (the benchmark's batches, models and machine line)

#: the dense products (FLOPs from their recorded shapes by latency.py's ``_matrix_flops``)
PRODUCTS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::_scaled_dot_product_flash_attention_for_cpu",
            "aten::_scaled_dot_product_flash_attention_for_cpu_backward", "mkldnn::_linear_pointwise")


def product_flops(events) -> tuple[float, float, dict[str, list[float]]]:
    """FLOPs and self CPU ms of the dense products among profiler ``events`` (key averages grouped
    by input shape), in all and per op name ([FLOPs, ms])."""
    from latency import _matrix_flops

    flops = ms = 0.0
    per_op: dict[str, list[float]] = {}
    for e in events:
        if e.key not in PRODUCTS or not e.input_shapes:
            continue
        f, t = _matrix_flops(e.key, e.input_shapes) * e.count, e.self_cpu_time_total / 1000.0
        flops, ms = flops + f, ms + t
        acc = per_op.setdefault(e.key, [0.0, 0.0])
        acc[0], acc[1] = acc[0] + f, acc[1] + t
    return flops, ms, per_op


def worker(args: argparse.Namespace) -> dict:
    """In this process (the code on ``sys.path``): step CPU ms, and the products' FLOPs and CPU ms."""
    from torch.profiler import ProfilerActivity, profile

    tr = tt._Trainer(args)
    for s in range(args.warmup):
        tr.step(s)
    cpu = [tr.step(s)[1] for s in range(args.steps)]
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for s in range(args.steps):
            tr.step(s)
    flops, ms, per_op = product_flops(prof.key_averages(group_by_input_shape=True))
    n = args.steps
    return {
        "step_cpu_ms": statistics.median(cpu),
        "products_cpu_ms": ms / n,
        "products_gflop": flops / n / 1e9,
        "per_op": {k: {"gflop": f / n / 1e9, "cpu_ms": t / n} for k, (f, t) in sorted(per_op.items())},
        **tr.shape(),
    }


def _peak_gflops() -> tuple[float, str]:
    """The core's float32 FMA peak at its reported clock: 2 FMA units x 8 lanes x 2 FLOPs with AVX2,
    x 16 lanes with AVX-512 (full-width units, as on Zen 5 and Intel server cores; Zen 4 splits a
    512-bit FMA in two, so its peak is the AVX2 one). A boost clock above the reported one raises it."""
    mhz, flags = 0.0, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz") and not mhz:
                mhz = float(line.split(":")[1])
            elif line.startswith("flags") and not flags:
                flags = set(line.split(":")[1].split())
    except (OSError, ValueError):
        pass
    if "avx512f" in flags:
        return 64.0 * mhz / 1000.0, (f"64 FLOPs per cycle (2 AVX-512 FMA units x 16 floats x 2; on a core that splits "
                                     f"512-bit FMAs it is half) at the reported {mhz:.0f} MHz")
    return 32.0 * mhz / 1000.0, f"32 FLOPs per cycle (2 AVX2 FMA units x 8 floats x 2) at {mhz:.0f} MHz"


def _run(src: Path, width: int, kind: str, args: argparse.Namespace) -> dict:
    cmd, env = tt._worker_command("--worker", src, width, 1, kind, args)
    cmd[1] = __file__  # this script's worker
    cmd += ["--steps", str(args.steps), "--warmup", str(args.warmup)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"worker failed ({src}, C={width}, {kind}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _markdown(result: dict) -> str:
    lines = [
        "# Dense products in a CPU training step (fwd + bwd + AdamW)",
        "",
        f"Written by `benchmarks/step_matmuls.py`. Machine: {result['machine']}. One thread; batches of "
        f"{result['batch_size']} scenes as in `train_throughput` (sim = SUMO demo cache, synthetic = 40 agents / 800 "
        f"lanes per scene); {result['steps']} steps per code after {result['warmup']} warm-up steps. Dense products = "
        "mm / addmm / bmm / baddbmm, oneDNN's linear (`fimp.model.linear`) and the fused attention (forward and "
        "backward); FLOPs from their shapes, CPU ms "
        f"their self time under torch.profiler; the rest = step - products. Peak: {result['peak_note']} = "
        f"{result['peak_gflops']:.0f} GFLOP/s.",
        "",
        "| batches | C | code | step CPU ms | products GFLOP | products CPU ms | products GFLOP/s (% of peak) | rest CPU ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        for who in ("baseline", "current"):
            r = row[who]
            rate = r["products_gflop"] / r["products_cpu_ms"] * 1000.0 if r["products_cpu_ms"] else 0.0
            name = result["baseline_label"] if who == "baseline" else "this code"
            lines.append(
                f"| {row['batches']} | {row['width']} | {name} | {r['step_cpu_ms']:.0f} | {r['products_gflop']:.1f} | "
                f"{r['products_cpu_ms']:.0f} | {rate:.0f} ({100.0 * rate / result['peak_gflops']:.0f}%) | "
                f"{r['step_cpu_ms'] - r['products_cpu_ms']:.0f} |")
    lines += ["", "What a 2x step needs (target = baseline step / 2):", ""]
    for row in result["rows"]:
        b, c = row["baseline"], row["current"]
        target = b["step_cpu_ms"] / 2.0
        at_peak = c["products_gflop"] / result["peak_gflops"] * 1000.0
        lines.append(
            f"- {row['batches']}, C = {row['width']}: target {target:.0f} ms; this code's products take "
            f"{c['products_cpu_ms']:.0f} ms ({at_peak:.0f} ms even at the peak), leaving "
            f"{target - c['products_cpu_ms']:.0f} ms for the rest, which takes {c['step_cpu_ms'] - c['products_cpu_ms']:.0f} ms now "
            f"(now {b['step_cpu_ms'] / c['step_cpu_ms']:.2f}x).")
    if result.get("summary"):
        lines += ["", result["summary"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--batches", choices=("sim", "synthetic"), default="synthetic")
    ap.add_argument("--sim", help="a SUMO scene cache folder (e.g. OUT/train of `fimp data sim --preset demo`)")
    ap.add_argument("--baseline", help="src folder of the baseline checkout (e.g. /tmp/base75/src)")
    ap.add_argument("--baseline-label", default="commit 75cbeaf")
    ap.add_argument("--widths", default="32,64")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--n-batches", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--machine-note", default="shared dev machine, other jobs running")
    ap.add_argument("--summary", help="a closing paragraph for OUT.md (kept in OUT.json)")
    ap.add_argument("--render", action="store_true", help="only rewrite OUT.md from OUT.json (with --summary)")
    ap.add_argument("--out", default=str(tt.RESULTS / "step_matmuls"))
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    out = Path(args.out)
    if args.render:
        return tt.render(out, args.summary, _markdown)
    if not args.baseline:
        ap.error("--baseline SRC is required (the src folder of the baseline checkout)")
    peak, note = _peak_gflops()
    rows: list[dict[str, Any]] = []
    for kind in (["sim"] if args.sim else []) + ["synthetic"]:
        for w in (int(x) for x in args.widths.split(",")):
            t0 = time.perf_counter()
            row = {"batches": kind, "width": w, "baseline": _run(Path(args.baseline), w, kind, args),
                   "current": _run(tt.HERE_SRC, w, kind, args)}
            rows.append(row)
            b, c = row["baseline"], row["current"]
            print(f"{kind:9s} C={w:3d}: baseline step {b['step_cpu_ms']:.0f} ms (products {b['products_cpu_ms']:.0f}), "
                  f"this {c['step_cpu_ms']:.0f} ms (products {c['products_cpu_ms']:.0f}, {c['products_gflop']:.1f} GFLOP) "
                  f"[{time.perf_counter() - t0:.0f} s]", flush=True)
    result = {"machine": tt._machine(args.machine_note), "baseline_label": args.baseline_label,
              "batch_size": args.batch_size, "steps": args.steps, "warmup": args.warmup, "sim": args.sim,
              "kernels": tt._kernels(), "peak_gflops": peak, "peak_note": note, "rows": rows}
    return tt.write(out, result, args.summary, _markdown)


if __name__ == "__main__":
    raise SystemExit(main())
