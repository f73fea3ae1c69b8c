"""CPU training throughput of FIMP: forward + backward + AdamW step, this code vs a baseline.

Measures ms per step, scenes/s and agents/s at C = 32 and C = 64 on two kinds of batches:

* ``sim``: random batches of 16 scenes of a SUMO cache (``fimp data sim --preset demo``;
  pass its ``train`` folder with ``--sim``), the same scenes for both codes;
* ``synthetic``: 16 synthetic scenes of 40 agents and 800 lane segments, the shape of
  ``fimp bench --preset small --set hidden=C --agents 40 --lanes 800 --train-batch 16``.

Each configuration runs in a fresh subprocess, the baseline (``--baseline SRC``, the ``src``
folder of another checkout, e.g. ``git worktree add /tmp/base75 75cbeaf``) and this code back
to back, alternating, so both see the same machine load. Writes
``benchmarks/results/train_throughput.{json,md}``::

    python benchmarks/train_throughput.py --sim /tmp/model-sim/train --baseline /tmp/base75/src
    python benchmarks/train_throughput.py --sim ... --baseline ... --breakdown-only   # only the module table

Each run ends with a per-module CPU breakdown of one training step (forward per module,
backward, optimizer) of both codes at every width.

Only the training step is timed (the batches are built before). The same torch seed is used
for both codes before every step; the codes draw their dropout masks differently, so the
numbers are times of the same computation, not of bit-identical runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"
HERE_SRC = Path(__file__).resolve().parents[1] / "src"


# ------------------------------------------------------------------------------ worker
def _batches(kind: str, sim: str | None, n_batches: int, batch_size: int, seed: int) -> list[Any]:
    import numpy as np

    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene

    if kind == "synthetic":
        return [
            collate([scene_to_features(make_synthetic_scene(num_agents=40, num_lanes=800, seed=seed + b * batch_size + k))
                     for k in range(batch_size)])
            for b in range(n_batches)
        ]
    from fimp.train.datamodule import SceneDataset

    ds = SceneDataset(sim)
    rng = np.random.default_rng(seed)
    return [collate([ds[int(i)] for i in rng.choice(len(ds), batch_size, replace=False)]) for _ in range(n_batches)]


def worker(args: argparse.Namespace) -> dict:
    """One configuration, timed in this process (the code on ``sys.path`` is the one measured)."""
    import torch

    torch.set_num_threads(args.threads)
    try:
        from fimp._malloc import tune_glibc_malloc
    except ImportError:  # the baseline's code (75cbeaf) kept it in the bench command
        from fimp.commands.bench import tune_glibc_malloc
    from fimp.model import FIMP, FIMPConfig

    tuned = tune_glibc_malloc()
    cfg = FIMPConfig.preset("small", hidden=args.width)
    torch.manual_seed(0)
    try:  # this code: the fast path is chosen explicitly (as `fimp train` does)
        model = FIMP(cfg, fast_path=True)
    except TypeError:  # code of before the fast-path switch (always fast)
        model = FIMP(cfg)
    try:
        from fimp.train.loss import model_loss

        def loss_fn(out, batch):
            return model_loss(out, batch, cfg)["loss"]
    except ImportError:  # code of before the loss moved into training

        def loss_fn(out, batch):
            return model.loss(out, batch)["loss"]

    batches = _batches(args.batches, args.sim, args.n_batches, args.batch_size, args.seed)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)
    times, cpu = [], []
    for step in range(args.warmup + args.steps):
        batch = batches[step % len(batches)]
        torch.manual_seed(step)
        t0, c0 = time.perf_counter(), time.process_time()
        loss = loss_fn(model(batch), batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step >= args.warmup:
            times.append((time.perf_counter() - t0) * 1000.0)
            cpu.append((time.process_time() - c0) * 1000.0)
    extra = _breakdown(model, loss_fn, opt, batches) if args.breakdown else None
    scenes = [b.num_scenes for b in batches]
    agents = [int(b.agent_mask.sum()) for b in batches]
    padded = [int(b.agent_mask.numel()) for b in batches]
    ms = statistics.median(times)
    return {
        "ms_per_step": ms,
        "ms_per_step_min": min(times),
        "cpu_ms_per_step": statistics.median(cpu),
        "scenes_per_s": statistics.mean(scenes) / ms * 1000.0,
        "agents_per_s": statistics.mean(agents) / ms * 1000.0,
        "agents_per_batch": statistics.mean(agents),
        "padded_slots_per_batch": statistics.mean(padded),
        "lanes_per_batch": statistics.mean(int(b.lane_mask.sum()) for b in batches),
        "steps": args.steps,
        "malloc_tuned": tuned,
        "torch": torch.__version__,
        **({"breakdown": extra} if extra else {}),
    }


def _breakdown(model: Any, loss_fn: Any, opt: Any, batches: list[Any]) -> dict:
    """CPU ms per training step: forward per module (forward hooks, autograd on), the whole
    forward, backward and optimizer step, averaged over one pass through ``batches``."""

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from latency import time_modules  # the module groups of the latency breakdown

    spent: dict[str, float] = {}
    handles = time_modules(model, spent)
    fwd = bwd = step = 0.0
    for batch in batches:
        c0 = time.process_time()
        loss = loss_fn(model(batch), batch)
        c1 = time.process_time()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        c2 = time.process_time()
        opt.step()
        c3 = time.process_time()
        fwd, bwd, step = fwd + c1 - c0, bwd + c2 - c1, step + c3 - c2
    for h in handles:
        h.remove()
    n = len(batches)
    parts = {k: v / n * 1000.0 for k, v in spent.items()}
    parts["other (glue, pair geometry, loss)"] = fwd / n * 1000.0 - sum(parts.values())
    return {"forward_modules_cpu_ms": parts, "forward_cpu_ms": fwd / n * 1000.0, "backward_cpu_ms": bwd / n * 1000.0,
            "optimizer_cpu_ms": step / n * 1000.0}


# ------------------------------------------------------------------------------ driver
def _run_worker(src: Path, width: int, threads: int, kind: str, args: argparse.Namespace, steps: int,
                breakdown: bool = False) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    cmd = [sys.executable, __file__, "--worker", "--width", str(width), "--threads", str(threads), "--batches", kind,
           "--steps", str(steps), "--warmup", str(args.warmup), "--n-batches", str(args.n_batches),
           "--batch-size", str(args.batch_size), "--seed", str(args.seed)] + (["--breakdown"] if breakdown else [])
    if args.sim:
        cmd += ["--sim", args.sim]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"worker failed ({src}, C={width}, {threads} thr, {kind}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _sim_preset(sim: str | None) -> str:
    """`` (preset P, seed S)`` of a ``fimp data sim`` cache (its sim-config.json one folder up), or ""."""
    if not sim:
        return ""
    try:
        cfg = json.loads((Path(sim).parent / "sim-config.json").read_text())
        return f" (`fimp data sim --preset {cfg['preset']['name']}`, seed {cfg['seed']})"
    except (OSError, KeyError, ValueError):
        return ""


def _machine() -> str:
    from fimp.commands.bench import cpu_model

    return f"{os.cpu_count()}-core {cpu_model()}, {platform.system()} (shared dev machine, other jobs running)"


def _markdown(result: dict) -> str:
    lines = [
        "# CPU training throughput (fwd + bwd + AdamW)",
        "",
        f"Written by `benchmarks/train_throughput.py`. Machine: {result['machine']}. Baseline: "
        f"`{result['baseline_label']}`, measured back to back with this code (alternating subprocesses, "
        f"same batches, {result['batch_size']} scenes per batch, median of {result['steps']} steps after "
        f"{result['warmup']} warm-up). `small` preset at width C (8 heads, k = 10, Z = 5, M = 6).",
        "",
        "| batches | C | threads | agents / batch (padded slots) | baseline ms/step | this ms/step | speed-up (wall) | baseline CPU ms | this CPU ms | speed-up (CPU) | scenes/s | agents/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        cur, base = r["current"], r["baseline"]
        lines.append(
            f"| {r['batches']} | {r['width']} | {r['threads']} | {cur['agents_per_batch']:.0f} ({cur['padded_slots_per_batch']:.0f}) | "
            f"{base['ms_per_step']:.0f} | {cur['ms_per_step']:.0f} | {base['ms_per_step'] / cur['ms_per_step']:.2f}x | "
            f"{base['cpu_ms_per_step']:.0f} | {cur['cpu_ms_per_step']:.0f} | {base['cpu_ms_per_step'] / cur['cpu_ms_per_step']:.2f}x | "
            f"{cur['scenes_per_s']:.1f} | {cur['agents_per_s']:.0f} |"
        )
    lines += ["", result.get("note", ""), ""]
    for bd in result.get("breakdown", []):
        b, c = bd["baseline"], bd["current"]
        lines += [f"CPU ms per training step by module, {bd['batches']} batches, C = {bd['width']}, 1 thread (forward "
                  "hooks under autograd; backward and optimizer as a whole; one pass over the batches, separate from "
                  "the timed steps above):", "", "| part | baseline | this |", "|---|---|---|"]
        labels = list(dict.fromkeys([*c["forward_modules_cpu_ms"], *b["forward_modules_cpu_ms"]]))
        for label in labels:
            lines.append(f"| forward: {label} | {b['forward_modules_cpu_ms'].get(label, 0.0):.1f} | "
                         f"{c['forward_modules_cpu_ms'].get(label, 0.0):.1f} |")
        for key, label in (("forward_cpu_ms", "forward total"), ("backward_cpu_ms", "backward"),
                           ("optimizer_cpu_ms", "AdamW step")):
            lines.append(f"| {label} | {b[key]:.1f} | {c[key]:.1f} |")
        lines.append("")
    if result.get("summary"):
        lines += [result["summary"], ""]
    return "\n".join(lines)


def _add_breakdown(result: dict, args: argparse.Namespace) -> None:
    """Per-module CPU breakdown (C = each width, the first batch kind) of both codes into ``result``."""
    kind = "sim" if args.sim else "synthetic"
    result["breakdown"] = []
    for w in args.widths.split(","):
        base = _run_worker(Path(args.baseline), int(w), 1, kind, args, 1, breakdown=True)["breakdown"]
        cur = _run_worker(HERE_SRC, int(w), 1, kind, args, 1, breakdown=True)["breakdown"]
        result["breakdown"].append({"batches": kind, "width": int(w), "baseline": base, "current": cur})
        print(f"breakdown C={w}: baseline fwd {base['forward_cpu_ms']:.0f} bwd {base['backward_cpu_ms']:.0f} ms, "
              f"this fwd {cur['forward_cpu_ms']:.0f} bwd {cur['backward_cpu_ms']:.0f} ms", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--width", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batches", choices=("sim", "synthetic"), default="synthetic")
    ap.add_argument("--sim", help="a SUMO scene cache folder (e.g. OUT/train of `fimp data sim`)")
    ap.add_argument("--baseline", help="src folder of the baseline checkout (e.g. /tmp/base75/src)")
    ap.add_argument("--baseline-label", default="commit 75cbeaf")
    ap.add_argument("--widths", default="32,64")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--steps-2threads", type=int, default=3, help="steps of the (brief) 2-thread rows")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--n-batches", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-2threads", action="store_true")
    ap.add_argument("--out", default=str(RESULTS / "train_throughput"))
    ap.add_argument("--breakdown", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--breakdown-only", action="store_true",
                    help="only (re)measure the per-module breakdown into the existing OUT.json and rewrite OUT.md")
    ap.add_argument("--summary", help="a closing paragraph for OUT.md (kept in OUT.json)")
    ap.add_argument("--render", action="store_true", help="only rewrite OUT.md from OUT.json (with --summary)")
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    out = Path(args.out)
    if args.render:
        result = json.loads(out.with_suffix(".json").read_text())
        if args.summary:
            result["summary"] = args.summary
            out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
        out.with_suffix(".md").write_text(_markdown(result))
        print(f"wrote {out.with_suffix('.md')}")
        return 0
    if not args.baseline:
        ap.error("--baseline SRC is required (the src folder of the baseline checkout)")
    if args.breakdown_only:
        result = json.loads(out.with_suffix(".json").read_text())
        _add_breakdown(result, args)
        if args.summary:
            result["summary"] = args.summary
        out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
        out.with_suffix(".md").write_text(_markdown(result))
        print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
        return 0
    kinds = (["sim"] if args.sim else []) + ["synthetic"]
    rows = []
    plan = [(k, int(w), 1, args.steps) for k in kinds for w in args.widths.split(",")]
    if not args.no_2threads:
        plan += [(kinds[0], int(w), 2, args.steps_2threads) for w in args.widths.split(",")]
    for kind, width, threads, steps in plan:
        base = _run_worker(Path(args.baseline), width, threads, kind, args, steps)
        cur = _run_worker(HERE_SRC, width, threads, kind, args, steps)
        rows.append({"batches": kind, "width": width, "threads": threads, "baseline": base, "current": cur,
                     "speedup": base["ms_per_step"] / cur["ms_per_step"],
                     "speedup_cpu": base["cpu_ms_per_step"] / cur["cpu_ms_per_step"]})
        print(f"{kind:9s} C={width:3d} {threads} thr: baseline {base['ms_per_step']:7.0f} ms  this {cur['ms_per_step']:7.0f} ms"
              f"  ({rows[-1]['speedup']:.2f}x wall, {rows[-1]['speedup_cpu']:.2f}x CPU)", flush=True)
    result = {
        "machine": _machine(),
        "baseline_label": args.baseline_label,
        "batch_size": args.batch_size,
        "steps": args.steps,
        "warmup": args.warmup,
        "sim": args.sim,
        "rows": rows,
        "note": "Wall times on a shared machine vary with the other jobs; the CPU-time columns count only the measuring "
                f"process and are the fairer comparison. sim = random batches of the SUMO scene cache `{args.sim}`"
                f"{_sim_preset(args.sim)}; synthetic = 40 agents / 800 lanes per scene.",
    }
    _add_breakdown(result, args)
    if args.summary:
        result["summary"] = args.summary
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(_markdown(result))
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
