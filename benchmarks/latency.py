"""Standard FIMP speed sweep on synthetic Argoverse-1-sized scenes.

Writes benchmarks/results/latency.json (every measurement, as ``fimp bench`` reports it) and
benchmarks/results/latency.md (a short table against the HiVT reference targets).

    python benchmarks/latency.py                 # full sweep (several minutes on one core)
    python benchmarks/latency.py --quick         # latency only, no training steps
    python benchmarks/latency.py --threads 1     # only the 1-thread rows
    python benchmarks/latency.py --baseline /tmp/base75/src   # this code vs another checkout
    python benchmarks/latency.py --render        # rewrite that section from latency_vs_baseline.json
    python benchmarks/latency.py --ops           # op-level profile at 30 / 400 and 200 / 2000 (latency_ops.json)
    python benchmarks/latency.py --compile       # torch.compile vs eager over changing scene sizes (latency_compile.json)

``--baseline SRC`` (the ``src`` folder of another checkout, e.g. ``git worktree add /tmp/base75
75cbeaf``) times batch-1 forward passes of the paper preset at 30 / 400, 50 / 800, 100 / 2000,
200 / 2000 and 400 / 2000 agents / lane segments, this code and the baseline back to back, plus a
per-module breakdown of the forward CPU time, into ``latency_vs_baseline.json`` and a section of
``latency.md``.

``--ops`` profiles batch-1 forwards of the paper preset (``torch.profiler``, self CPU time per op)
and counts their FLOPs (``torch.utils.flop_counter``), then times the forward's largest matrix
products alone in a loop: whether the matrix products run at the core's own speed inside the model
and how much of the forward is everything else (``latency_ops.json``, a section of ``latency.md``).

``--compile`` times ``torch.compile`` (inductor, a cold cache in a temporary folder) against eager
PyTorch at batch 1 as a driving stack would meet it: scene sizes that change from call to call
(static shapes: 30 / 400, 31 / 420, 50 / 800, then 30 / 400 again; and ``dynamic=True`` at 30 / 400),
with the compile time of every first call (``latency_compile.json``, a section of ``latency.md``).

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
HERE_SRC = Path(__file__).resolve().parents[1] / "src"
SECTION = "<!-- latency vs baseline (benchmarks/latency.py --baseline) -->"
OPS_SECTION = "<!-- op profile (benchmarks/latency.py --ops) -->"
COMPILE_SECTION = "<!-- torch.compile (benchmarks/latency.py --compile) -->"
#: the generated sections, in their order at the end of latency.md
GENERATED = (OPS_SECTION, COMPILE_SECTION, SECTION)
#: the ops that are matrix products (their FLOPs are what torch.utils.flop_counter counts)
MATRIX_OPS = ("aten::addmm", "aten::mm", "aten::bmm", "aten::_scaled_dot_product_flash_attention_for_cpu",
              "aten::baddbmm", "mkldnn::_linear_pointwise")
#: module groups of the breakdown: (label, module names in this layout, names in the flat format-1 layout)
MODULES = [
    ("lane gathering + Eq. 7 embedding", ["lanes"], ["lane_encoder"]),
    ("motion encoder", ["history.motion"], ["encoder"]),
    ("history agent-lane", ["history.lane"], ["history_lane"]),
    ("history agent-agent", ["history.agent"], ["history_agent"]),
    ("multi-head projection", ["future.projection"], ["projection"]),
    ("future agent-lane", ["future.lane"], ["future_lane"]),
    ("GRU_1", ["future.gru1"], ["gru1"]),
    ("matching (Eq. 12, top-k)", ["future.matching"], []),
    ("future agent-agent (3 layers, M*Z groups)", ["future.agent"], ["future_agent"]),
    ("temporal attention", ["future.temporal"], ["temporal"]),
    ("GRU_2", ["future.gru2"], ["gru2"]),
    ("head + confidence", ["head"], ["head", "confidence"]),
]
TARGETS = {"paper": (110.0, 13000.0), "small": (55.0, 5000.0)}  # (ms per scene, ms per train step)


def _bench(args: list[str], timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, "-m", "fimp", "bench", *args, "--json", str(out), "--quiet"]
        subprocess.run(cmd, check=True, timeout=timeout)
        return json.loads(out.read_text())


def time_modules(model, spent: dict[str, float]) -> list:
    """Forward hooks adding each :data:`MODULES` group's process CPU seconds into ``spent``
    (either module layout: the current one or 75cbeaf's); returns the hook handles."""
    import torch

    mods = dict(model.named_modules())
    started: dict[str, float] = {}
    handles = []
    for label, new, old in MODULES:
        for name in new if "history" in mods or "future" in mods else old:
            if name not in mods:
                continue
            targets = list(mods[name]) if isinstance(mods[name], torch.nn.ModuleList) else [mods[name]]
            for k, m in enumerate(targets):
                key = f"{name}.{k}"
                handles.append(m.register_forward_pre_hook(lambda *_, key=key: started.__setitem__(key, time.process_time())))
                handles.append(m.register_forward_hook(
                    lambda *_, key=key, label=label: spent.__setitem__(label, spent.get(label, 0.0) + time.process_time() - started[key])))
    return handles


def breakdown_worker(agents: int, lanes: int, runs: int) -> dict:
    """Per-module forward CPU ms at batch 1 (paper preset, no grad) of the code on sys.path."""
    import torch

    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene
    from fimp.model import FIMP, FIMPConfig

    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = FIMPConfig.preset("paper")
    try:
        model = FIMP(cfg, fast_path=True)
    except TypeError:  # code of before the fast-path switch
        model = FIMP(cfg)
    model.eval()
    if hasattr(model, "set_fold_cache"):  # as Predictor runs it (code of before 2026-12-25: always on)
        model.set_fold_cache(True)
    batch = collate([scene_to_features(make_synthetic_scene(num_agents=agents, num_lanes=lanes, seed=0))])
    spent: dict[str, float] = {}
    time_modules(model, spent)
    with torch.no_grad():
        for _ in range(2):
            model(batch)
        spent.clear()
        t0 = time.process_time()
        for _ in range(runs):
            model(batch)
        total = (time.process_time() - t0) / runs * 1000.0
    parts = {k: v / runs * 1000.0 for k, v in spent.items()}
    parts["other (GRU_1 / GRU_2 loops without autograd, glue, pair geometry, outputs)"] = total - sum(parts.values())
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model(batch)
    return {"agents": agents, "lanes": lanes, "total_cpu_ms": total, "modules_cpu_ms": parts,
            "gflop": counter.get_total_flops() / 1e9}


def _sub(src: Path, args: list[str], timeout: float, env: dict[str, str] | None = None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS="1", **(env or {}))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        subprocess.run([sys.executable, *args, "--json", str(out)], check=True, timeout=timeout, env=env)
        return json.loads(out.read_text())


def _median_of_rounds(results: list[dict]) -> dict:
    """The first round's ``fimp bench`` result with each latency median replaced by the median
    of the rounds' medians (``rounds`` keeps every round's figures)."""
    import statistics

    out = dict(results[0])
    for key in ("latency_ms", "latency_cpu_ms"):
        out[key] = dict(out[key], median=statistics.median(r[key]["median"] for r in results))
    out["rounds"] = [{k: r[k]["median"] for k in ("latency_ms", "latency_cpu_ms")} for r in results]
    return out


def compare(baseline: Path, label: str, out_dir: Path, runs: int, rounds: int = 1) -> int:
    """This code vs ``baseline``, back to back (see the module docstring); with ``rounds`` > 1
    the two alternate (which goes first too) and each figure is the median over the rounds, which
    on a shared machine evens out the slow and fast periods of the other jobs."""
    sizes = [(30, 400), (50, 800), (100, 2000), (200, 2000), (400, 2000)]
    rows = []
    for agents, lanes in sizes:
        cli = ["-m", "fimp", "bench", "--preset", "paper", "--agents", str(agents), "--lanes", str(lanes), "--batch", "1",
               "--threads", "1", "--runs", str(runs if agents < 400 else max(3, runs // 3)), "--quiet"]
        bases, curs = [], []
        for r in range(rounds):
            if r % 2 == 0:
                bases.append(_sub(baseline, cli, 3600))
                curs.append(_sub(HERE_SRC, cli, 3600))
            else:
                curs.append(_sub(HERE_SRC, cli, 3600))
                bases.append(_sub(baseline, cli, 3600))
        base, cur = _median_of_rounds(bases), _median_of_rounds(curs)
        rows.append({"agents": agents, "lanes": lanes, "baseline": base, "current": cur})
        print(f"{agents:4d} agents / {lanes:4d} lanes: baseline {base['latency_ms']['median']:8.1f} ms "
              f"(cpu {base['latency_cpu_ms']['median']:.1f}), this {cur['latency_ms']['median']:8.1f} ms "
              f"(cpu {cur['latency_cpu_ms']['median']:.1f})", flush=True)
    parts = []
    for agents, lanes in [(30, 400), (200, 2000)]:
        w = [str(Path(__file__).resolve()), "--breakdown-worker", str(agents), str(lanes), str(runs)]
        parts.append({"baseline": _sub(baseline, w, 3600), "current": _sub(HERE_SRC, w, 3600)})
    result = {"baseline": label, "machine": rows[0]["current"]["machine"], "loadavg_end": os.getloadavg(),
              "rounds": rounds, "rows": rows, "breakdown": parts}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "latency_vs_baseline.json").write_text(json.dumps(result, indent=2) + "\n")
    return render(out_dir)


#: issue 13 §3 targets, tracked against 75cbeaf: (agents, lanes) -> largest CPU-time ratio
RATIO_TARGETS = {(30, 400): 0.6, (200, 2000): 0.83}


def render(out_dir: Path) -> int:
    """(Re)write the comparison section of latency.md from latency_vs_baseline.json."""
    result = json.loads((out_dir / "latency_vs_baseline.json").read_text())
    label, rows, parts = result["baseline"], result["rows"], result["breakdown"]
    lines = [
        SECTION,
        f"## This code vs {label} (paper preset, batch 1, 1 thread, back to back)",
        "",
        f"Written by `python benchmarks/latency.py --baseline SRC`; machine: {result['machine']}; load average (1 min) at "
        f"the end {result['loadavg_end'][0]:.1f} (shared machine: the CPU-time columns are the fairer comparison).",
        "Synthetic AV1-sized scenes (20 + 30 steps, 6 modes), median of the timed calls"
        + (f"; {result['rounds']} alternating rounds per size, median over the rounds." if result.get("rounds", 1) > 1
           else "."),
        "",
        "| agents | lanes | baseline ms | this ms | ratio (wall) | baseline CPU ms | this CPU ms | ratio (CPU) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        b, c = r["baseline"], r["current"]
        lines.append(
            f"| {r['agents']} | {r['lanes']} | {b['latency_ms']['median']:.1f} | {c['latency_ms']['median']:.1f} | "
            f"{c['latency_ms']['median'] / b['latency_ms']['median']:.2f}x | {b['latency_cpu_ms']['median']:.1f} | "
            f"{c['latency_cpu_ms']['median']:.1f} | {c['latency_cpu_ms']['median'] / b['latency_cpu_ms']['median']:.2f}x |"
        )
    for p in parts:
        b, c = p["baseline"], p["current"]
        lines += ["", f"Forward CPU ms per module at {c['agents']} agents / {c['lanes']} lanes (forward hooks, no grad):", "",
                  "| module | baseline | this |", "|---|---|---|"]
        for label in [m[0] for m in MODULES] + ["other (GRU_1 / GRU_2 loops without autograd, glue, pair geometry, outputs)"]:
            lines.append(f"| {label} | {b['modules_cpu_ms'].get(label, 0.0):.1f} | {c['modules_cpu_ms'].get(label, 0.0):.1f} |")
        lines.append(f"| total | {b['total_cpu_ms']:.1f} | {c['total_cpu_ms']:.1f} |")
        if "gflop" in b and "gflop" in c:
            lines.append(f"| GFLOP per forward (torch.utils.flop_counter) | {b['gflop']:.2f} | {c['gflop']:.2f} |")
            lines.append(f"| effective GFLOP/s (GFLOP / total CPU s) | {b['gflop'] / b['total_cpu_ms'] * 1e3:.0f} | "
                         f"{c['gflop'] / c['total_cpu_ms'] * 1e3:.0f} |")
    lines += ["", "The 75cbeaf layout computes the lane frames and the matching inside `FIMP.forward`, not in a module of "
              "its own, so there they count under 'other'. Module times are from hooks on a separate run (not the "
              "median calls of the first table)."]
    cpu = {(r["agents"], r["lanes"]): r["current"]["latency_cpu_ms"]["median"] for r in rows}
    base_cpu = {(r["agents"], r["lanes"]): r["baseline"]["latency_cpu_ms"]["median"] for r in rows}
    lines += ["", "Against issue 13 §3 (CPU-time ratio to the baseline; target in brackets):"]
    for size, target in RATIO_TARGETS.items():
        if size in cpu:
            ratio = cpu[size] / base_cpu[size]
            lines.append(f"- {size[0]} agents / {size[1]} lanes: {ratio:.2f}x (<= {target}x): "
                         f"{'met' if ratio <= target else '**not met**'}")
    by_agents = sorted((a, ms) for (a, la), ms in cpu.items() if la == 2000 or a == 50)
    growth = ", ".join(f"{a1} -> {a2} agents {m2 / m1:.2f}x" for (a1, m1), (a2, m2) in zip(by_agents, by_agents[1:], strict=False))
    if growth:
        lines.append(f"- growth of this code's CPU time with the agents (50 / 800 lanes, then 2000 lanes): {growth} "
                     "(linear beyond 200 agents would be <= 2.00x for 200 -> 400)")
    if (200, 2000) in cpu and (400, 2000) in cpu:
        g = cpu[(400, 2000)] / cpu[(200, 2000)]
        gb = base_cpu[(400, 2000)] / base_cpu[(200, 2000)]
        lines.append(f"- 200 -> 400 agents (2000 lanes): {g:.2f}x (<= 2.00x, linear): "
                     f"{'met' if g <= 2.0 else '**not met**'} (baseline {gb:.2f}x)")
    md = out_dir / "latency.md"
    put_section(md, SECTION, "\n".join(lines) + "\n")
    print(f"wrote {out_dir / 'latency_vs_baseline.json'} and the section of {md}")
    return 0


def _matrix_flops(name: str, shapes: list) -> float:
    """FLOPs of one call of a matrix op from its recorded input shapes (2 per multiply-add)."""
    import math

    if name == "aten::addmm" and len(shapes) >= 3 and len(shapes[1]) == 2 and len(shapes[2]) == 2:
        return 2.0 * shapes[1][0] * shapes[1][1] * shapes[2][1]
    if name == "aten::mm" and len(shapes[0]) == 2 and len(shapes[1]) == 2:
        return 2.0 * shapes[0][0] * shapes[0][1] * shapes[1][1]
    if name == "mkldnn::_linear_pointwise" and len(shapes[0]) == 2 and len(shapes[1]) == 2:  # fimp.model.linear
        return 2.0 * shapes[0][0] * shapes[0][1] * shapes[1][0]
    if name in ("aten::bmm", "aten::baddbmm"):
        a, b = (shapes[0], shapes[1]) if name == "aten::bmm" else (shapes[1], shapes[2])
        return 2.0 * a[0] * a[1] * a[2] * b[2]
    if name == "aten::_scaled_dot_product_flash_attention_for_cpu":
        q, k = shapes[0], shapes[1]  # [B, H, L, E] and [B, H, S, E]: QK^T and PV
        return 4.0 * math.prod(q[:-1]) * k[-2] * q[-1]
    if name == "aten::_scaled_dot_product_flash_attention_for_cpu_backward":
        q, k = shapes[1], shapes[2]  # after grad_out: it recomputes QK^T, then dV, dP, dQ and dK
        return 10.0 * math.prod(q[:-1]) * k[-2] * q[-1]
    return 0.0


def _alone_ms(name: str, shapes: list, reps: int = 30) -> float:
    """CPU ms of one call of the matrix op at ``shapes``, timed alone in a loop (median of 5)."""
    import statistics

    import torch
    import torch.nn.functional as F

    ts = [torch.randn(*s) if s else None for s in shapes]
    if name == "aten::addmm":
        run = lambda: torch.addmm(ts[0], ts[1], ts[2])  # noqa: E731
    elif name == "aten::mm":
        run = lambda: torch.mm(ts[0], ts[1])  # noqa: E731
    elif name == "aten::bmm":
        run = lambda: torch.bmm(ts[0], ts[1])  # noqa: E731
    elif name == "aten::baddbmm":
        run = lambda: torch.baddbmm(ts[0], ts[1], ts[2])  # noqa: E731
    elif name == "mkldnn::_linear_pointwise":
        run = lambda: torch.ops.mkldnn._linear_pointwise(ts[0], ts[1], ts[2], "none", [], "")  # noqa: E731
    elif name == "aten::_scaled_dot_product_flash_attention_for_cpu":
        mask = ts[3] > 0 if len(ts) > 3 and ts[3] is not None else None
        run = lambda: F.scaled_dot_product_attention(ts[0], ts[1], ts[2], attn_mask=mask)  # noqa: E731
    else:
        raise ValueError(f"no stand-alone timing for {name}")
    run()
    per = []
    for _ in range(5):
        t0 = time.process_time()
        for _ in range(reps):
            run()
        per.append((time.process_time() - t0) / reps * 1000.0)
    return statistics.median(per)


def ops_worker(agents: int, lanes: int, runs: int) -> dict:
    """Op-level profile of batch-1 forwards (paper preset, no grad, 1 thread) of the code on sys.path."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from fimp._malloc import tune_glibc_malloc
    from fimp.commands.bench import machine_description
    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene
    from fimp.model import FIMP, FIMPConfig

    tune_glibc_malloc()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = FIMP(FIMPConfig.preset("paper"), fast_path=True).eval().set_fold_cache(True)
    batch = collate([scene_to_features(make_synthetic_scene(num_agents=agents, num_lanes=lanes, seed=0))])
    with torch.no_grad():
        for _ in range(3):
            model(batch)
        t0 = time.process_time()
        for _ in range(runs):
            model(batch)
        total = (time.process_time() - t0) / runs * 1000.0
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            for _ in range(runs):
                model(batch)
    by_op: dict[str, dict] = {}
    shapes: dict[tuple, dict] = {}
    calls = 0
    for e in prof.key_averages(group_by_input_shape=True):
        calls += e.count
        row = by_op.setdefault(e.key, {"self_cpu_ms": 0.0, "calls": 0, "gflop": 0.0})
        row["self_cpu_ms"] += e.self_cpu_time_total / 1000.0 / runs
        row["calls"] += e.count / runs
        if e.key in MATRIX_OPS:
            f = _matrix_flops(e.key, e.input_shapes) * e.count / runs / 1e9
            row["gflop"] += f
            key = (e.key, json.dumps(e.input_shapes))
            s = shapes.setdefault(key, {"op": e.key, "shapes": e.input_shapes, "self_cpu_ms": 0.0, "calls": 0,
                                        "gflop": 0.0})
            s["self_cpu_ms"] += e.self_cpu_time_total / 1000.0 / runs
            s["calls"] += e.count / runs
            s["gflop"] += f
    top = sorted(shapes.values(), key=lambda s: -s["self_cpu_ms"])[:6]
    for s in top:
        s["alone_ms_per_call"] = _alone_ms(s["op"], s["shapes"])
        s["in_model_ms_per_call"] = s["self_cpu_ms"] / s["calls"]
    profiled = sum(r["self_cpu_ms"] for r in by_op.values())
    return {"agents": agents, "lanes": lanes, "machine": machine_description(), "total_cpu_ms": total,
            "profiled_cpu_ms": profiled, "ops_per_forward": calls / runs, "by_op": by_op, "top_matrix_shapes": top}


def ops(out_dir: Path, runs: int) -> int:
    """``--ops``: :func:`ops_worker` at 30 / 400 and 200 / 2000 in fresh processes, then :func:`render_ops`."""
    sizes = []
    for agents, lanes in [(30, 400), (200, 2000)]:
        w = [str(Path(__file__).resolve()), "--ops-worker", str(agents), str(lanes), str(runs if agents < 200 else 3)]
        sizes.append(_sub(HERE_SRC, w, 3600))
        print(f"{agents} agents / {lanes} lanes: {sizes[-1]['total_cpu_ms']:.1f} CPU ms per forward", flush=True)
    result = {"machine": sizes[0]["machine"], "loadavg_end": os.getloadavg(), "sizes": sizes}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "latency_ops.json").write_text(json.dumps(result, indent=2) + "\n")
    return render_ops(out_dir)


def render_ops(out_dir: Path) -> int:
    """(Re)write latency.md's op-profile section (before the comparison section) from latency_ops.json."""
    result = json.loads((out_dir / "latency_ops.json").read_text())
    lines = [OPS_SECTION, "## Where a batch-1 forward's time goes, op by op (paper preset, 1 thread)", "",
             f"Written by `python benchmarks/latency.py --ops`; machine: {result['machine']}; load average (1 min) at "
             f"the end {result['loadavg_end'][0]:.1f}. Self CPU time per op (`torch.profiler`, mean per forward), "
             "FLOPs of the matrix products from their recorded shapes, synthetic AV1-sized scenes."]
    for sz in result["sizes"]:
        by_op = sz["by_op"]
        mat = {k: v for k, v in by_op.items() if k in MATRIX_OPS}
        mat_ms = sum(v["self_cpu_ms"] for v in mat.values())
        mat_gf = sum(v["gflop"] for v in mat.values())
        prof = sz["profiled_cpu_ms"]
        lines += ["", f"### {sz['agents']} agents / {sz['lanes']} lanes: {sz['total_cpu_ms']:.1f} CPU ms per forward "
                  f"(unprofiled), {sz['ops_per_forward']:.0f} op calls", "",
                  "| op | self CPU ms | share | calls | GFLOP | GFLOP/s |", "|---|---|---|---|---|---|"]
        for name, v in sorted(by_op.items(), key=lambda kv: -kv[1]["self_cpu_ms"])[:10]:
            rate = f"{v['gflop'] / v['self_cpu_ms'] * 1e3:.0f}" if v["gflop"] else "-"
            gf = f"{v['gflop']:.2f}" if v["gflop"] else "-"
            lines.append(f"| `{name}` | {v['self_cpu_ms']:.1f} | {v['self_cpu_ms'] / prof:.0%} | {v['calls']:.0f} | "
                         f"{gf} | {rate} |")
        lines.append(f"| all matrix products | {mat_ms:.1f} | {mat_ms / prof:.0%} | "
                     f"{sum(v['calls'] for v in mat.values()):.0f} | {mat_gf:.2f} | {mat_gf / mat_ms * 1e3:.0f} |")
        lines.append(f"| everything else | {prof - mat_ms:.1f} | {(prof - mat_ms) / prof:.0%} | "
                     f"{sz['ops_per_forward'] - sum(v['calls'] for v in mat.values()):.0f} | - | - |")
        lines += ["", "The largest matrix products, in the model and alone (the same op and shapes in a loop):", "",
                  "| op | input shapes | calls | ms per call in the model | alone | GFLOP/s in the model | alone |",
                  "|---|---|---|---|---|---|---|"]
        for s in sz["top_matrix_shapes"]:
            per_gf = s["gflop"] / s["calls"]
            shp = " ".join("x".join(map(str, x)) for x in s["shapes"] if x)
            lines.append(f"| `{s['op']}` | {shp} | {s['calls']:.0f} | {s['in_model_ms_per_call']:.2f} | "
                         f"{s['alone_ms_per_call']:.2f} | {per_gf / s['in_model_ms_per_call'] * 1e3:.0f} | "
                         f"{per_gf / s['alone_ms_per_call'] * 1e3:.0f} |")
    md = out_dir / "latency.md"
    put_section(md, OPS_SECTION, "\n".join(lines) + "\n")
    print(f"wrote {out_dir / 'latency_ops.json'} and the op-profile section of {md}")
    return 0


def put_section(md: Path, marker: str, section: str) -> None:
    """Write a generated ``section`` (it starts with ``marker``, one of :data:`GENERATED`) into ``md``:
    in place of its older copy, in the order of :data:`GENERATED` at the end of the file; the
    hand-written text before the generated sections and the other generated sections stay."""
    text = md.read_text() if md.is_file() else ""
    parts = {}
    for m in reversed(GENERATED):  # peel the generated sections off the end, last first
        if m in text:
            text, parts[m] = text.split(m, 1)
            parts[m] = m + parts[m]
    parts[marker] = section
    body = text.rstrip()
    for m in GENERATED:
        if m in parts:
            body = (body.rstrip() + "\n\n" if body else "") + parts[m].rstrip() + "\n"
    md.write_text(body)


def compile_worker(sizes: list[tuple[int, int]], dynamic: bool, runs: int) -> dict:
    """torch.compile vs eager on a sequence of scene sizes (paper preset, batch 1, no grad, 1 thread)."""
    import statistics

    import torch
    import torch._dynamo

    from fimp._malloc import tune_glibc_malloc
    from fimp.commands.bench import machine_description
    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene
    from fimp.model import FIMP, FIMPConfig

    tune_glibc_malloc()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    # the fast path's fold cache guards one entry per cached name: the default limit (8) would make
    # dynamo fall back to eager for it
    torch._dynamo.config.recompile_limit = 256
    model = FIMP(FIMPConfig.preset("paper"), fast_path=True).eval().set_fold_cache(True)
    compiled = torch.compile(model, dynamic=dynamic)

    def cpu_ms(f, batch) -> float:
        ts = []
        for _ in range(runs):
            t0 = time.process_time()
            f(batch)
            ts.append((time.process_time() - t0) * 1000.0)
        return statistics.median(ts)

    rows = []
    with torch.no_grad():
        for agents, lanes in sizes:
            batch = collate([scene_to_features(make_synthetic_scene(num_agents=agents, num_lanes=lanes, seed=0))])
            t0 = time.time()
            out = compiled(batch)
            first_s = time.time() - t0
            ref = model(batch)
            rows.append({"agents": agents, "lanes": lanes, "first_call_s": first_s,
                         "eager_cpu_ms": cpu_ms(model, batch), "compiled_cpu_ms": cpu_ms(compiled, batch),
                         "max_abs_diff_m": float((out.loc - ref.loc).abs().max())})
    return {"dynamic": dynamic, "machine": machine_description(), "torch": torch.__version__, "rows": rows}


def compile_bench(out_dir: Path, runs: int) -> int:
    """``--compile``: :func:`compile_worker` with static and with dynamic shapes, each in a fresh process
    with a cold inductor cache, then :func:`render_compile`."""
    plans = [(False, [(30, 400), (31, 420), (50, 800), (30, 400)]), (True, [(30, 400)])]
    results = []
    for dynamic, sizes in plans:
        with tempfile.TemporaryDirectory() as cache:
            spec = ";".join(f"{a}x{la}" for a, la in sizes)
            w = [str(Path(__file__).resolve()), "--compile-worker", spec, "1" if dynamic else "0", str(runs)]
            results.append(_sub(HERE_SRC, w, 3600, {"TORCHINDUCTOR_CACHE_DIR": cache}))
        for r in results[-1]["rows"]:
            print(f"dynamic={dynamic} {r['agents']} / {r['lanes']}: first call {r['first_call_s']:.0f} s, eager "
                  f"{r['eager_cpu_ms']:.1f} ms, compiled {r['compiled_cpu_ms']:.1f} ms", flush=True)
    result = {"loadavg_end": os.getloadavg(), "runs": results}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "latency_compile.json").write_text(json.dumps(result, indent=2) + "\n")
    return render_compile(out_dir)


def render_compile(out_dir: Path) -> int:
    """(Re)write latency.md's torch.compile section from latency_compile.json."""
    result = json.loads((out_dir / "latency_compile.json").read_text())
    runs = result["runs"]
    lines = [COMPILE_SECTION, "## torch.compile against eager PyTorch on changing scene sizes (paper preset, batch 1, 1 thread)",
             "", f"Written by `python benchmarks/latency.py --compile`; machine: {runs[0]['machine']}; torch "
             f"{runs[0]['torch']}; load average (1 min) at the end {result['loadavg_end'][0]:.1f}. One process per "
             "row group, a cold inductor cache each; the scenes in the order of the rows; CPU ms = median process "
             "CPU time per forward.", "",
             "| shapes | agents | lanes | first call s (compile) | eager CPU ms | compiled CPU ms | ratio | max abs diff m |",
             "|---|---|---|---|---|---|---|---|"]
    for run in runs:
        for r in run["rows"]:
            lines.append(f"| {'dynamic' if run['dynamic'] else 'static'} | {r['agents']} | {r['lanes']} | "
                         f"{r['first_call_s']:.1f} | {r['eager_cpu_ms']:.1f} | {r['compiled_cpu_ms']:.1f} | "
                         f"{r['compiled_cpu_ms'] / r['eager_cpu_ms']:.2f}x | {r['max_abs_diff_m']:.1e} |")
    md = out_dir / "latency.md"
    put_section(md, COMPILE_SECTION, "\n".join(lines) + "\n")
    print(f"wrote {out_dir / 'latency_compile.json'} and the torch.compile section of {md}")
    return 0


def sections_after_table(text: str) -> str:
    """What the sweep keeps of an old latency.md: everything from its first section on (hand-written
    analyses, the ``--ops`` and ``--baseline`` sections), with a blank line in front; the sweep owns
    only the title and the table above them."""
    cuts = [i for i in (text.find("\n## "), text.find("\n<!-- ")) if i >= 0]
    return "\n" + text[min(cuts) + 1:] if cuts else ""


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--breakdown-worker":
        res = breakdown_worker(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
        Path(sys.argv[sys.argv.index("--json") + 1]).write_text(json.dumps(res))
        return 0
    if len(sys.argv) > 1 and sys.argv[1] == "--compile-worker":
        sizes = [tuple(int(v) for v in s.split("x")) for s in sys.argv[2].split(";")]
        res = compile_worker(sizes, sys.argv[3] == "1", int(sys.argv[4]))
        Path(sys.argv[sys.argv.index("--json") + 1]).write_text(json.dumps(res))
        return 0
    if len(sys.argv) > 1 and sys.argv[1] == "--ops-worker":
        res = ops_worker(int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
        Path(sys.argv[sys.argv.index("--json") + 1]).write_text(json.dumps(res))
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["paper", "small"])
    ap.add_argument("--agents", nargs="+", type=int, default=[10, 30, 60])
    ap.add_argument("--threads", nargs="+", type=int, default=None, help="default: 1 and all cores")
    ap.add_argument("--train-batch", type=int, default=32)
    ap.add_argument("--train-runs", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true", help="no training steps")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--baseline", type=Path, help="src folder of a baseline checkout: run the comparison instead")
    ap.add_argument("--baseline-label", default="commit 75cbeaf")
    ap.add_argument("--runs", type=int, default=10, help="timed calls per size of the comparison")
    ap.add_argument("--rounds", type=int, default=1, help="alternating baseline / this-code rounds per size of the "
                    "comparison (figures: median over the rounds)")
    ap.add_argument("--render", action="store_true", help="only rewrite latency.md's comparison section from "
                    "latency_vs_baseline.json")
    ap.add_argument("--ops", action="store_true", help="op-level profile of batch-1 forwards at 30 / 400 and 200 / 2000 "
                    "(latency_ops.json and a section of latency.md)")
    ap.add_argument("--render-ops", action="store_true", help="only rewrite latency.md's op-profile section from "
                    "latency_ops.json")
    ap.add_argument("--compile", action="store_true", help="torch.compile vs eager over changing scene sizes "
                    "(latency_compile.json and a section of latency.md; ~10 min)")
    args = ap.parse_args()
    if args.render:
        return render(args.out)
    if args.render_ops:
        return render_ops(args.out)
    if args.compile:
        return compile_bench(args.out, args.runs)
    if args.ops:
        return ops(args.out, args.runs)
    if args.baseline:
        return compare(args.baseline, args.baseline_label, args.out, args.runs, args.rounds)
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
        "mmap/trim thresholds raised (fimp._malloc.tune_glibc_malloc), which removes the page",
        "faults of re-allocating large activations every training step.",
    ]
    md = args.out / "latency.md"
    md.write_text("\n".join(lines) + "\n" + sections_after_table(md.read_text() if md.is_file() else ""))
    print(f"wrote {args.out / 'latency.json'} and {args.out / 'latency.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
