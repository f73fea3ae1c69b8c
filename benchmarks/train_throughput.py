"""CPU training throughput of FIMP: forward + backward + AdamW step, this code vs a baseline.

The optimizer is the one each code's ``fimp train`` builds (AdamW over its parameter groups, lr
5e-4, weight decay 1e-4; this code's is the fused AdamW, ``fimp.train.module.make_optimizer``).

Measures ms per step, scenes/s and agents/s at C = 32 and C = 64 on two kinds of batches:

* ``sim``: random batches of 16 scenes of a SUMO cache (``fimp data sim --preset demo``;
  pass its ``train`` folder with ``--sim``), the same scenes for both codes;
* ``synthetic``: 16 synthetic scenes of 40 agents and 800 lane segments, the shape of
  ``fimp bench --preset small --set hidden=C --agents 40 --lanes 800 --train-batch 16``.

Each configuration starts two waiting worker processes, the baseline (``--baseline SRC``, the
``src`` folder of another checkout, e.g. ``git worktree add /tmp/base75 75cbeaf``) and this
code, and runs the same training steps in both, one step at a time, alternately (ABBA): on a
shared machine whose load drifts over minutes, a step of one code and the same step of the
other see about the same load, so the reported speed-up is the median of the per-step ratios
(with their quartiles), not a ratio of two medians taken minutes apart. Writes
``benchmarks/results/train_throughput.{json,md}``::

    python benchmarks/train_throughput.py --sim /tmp/model-sim/train --baseline /tmp/base75/src
    python benchmarks/train_throughput.py --sim ... --baseline ... --breakdown-only   # only the module table

With two cores, the ``2 x 1 (DDP)`` rows run the same global batches as two DDP processes of one
thread each (torch.distributed with gloo, as ``fimp train --devices 2`` on CPU; each rank trains on
its contiguous half of every batch's scenes, the gradients averaged), to compare with the rows of
one process of two threads (``--no-2threads`` / ``--no-ddp`` skip them).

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
import tempfile
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"
HERE_SRC = Path(__file__).resolve().parents[1] / "src"


# ------------------------------------------------------------------------------ worker
def _batches(kind: str, sim: str | None, n_batches: int, batch_size: int, seed: int, rank: int = 0,
             world: int = 1) -> list[Any]:
    """The benchmark's batches; with ``world`` > 1 only rank ``rank``'s contiguous share of the scenes
    of every batch (the same global batches, split as DDP splits them)."""
    import numpy as np

    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene

    lo, hi = rank * batch_size // world, (rank + 1) * batch_size // world
    if kind == "synthetic":
        return [
            collate([scene_to_features(make_synthetic_scene(num_agents=40, num_lanes=800, seed=seed + b * batch_size + k))
                     for k in range(lo, hi)])
            for b in range(n_batches)
        ]
    from fimp.train.datamodule import SceneDataset

    ds = SceneDataset(sim)
    rng = np.random.default_rng(seed)
    picks = [rng.choice(len(ds), batch_size, replace=False) for _ in range(n_batches)]
    return [collate([ds[int(i)] for i in idx[lo:hi]]) for idx in picks]


class _Trainer:
    """One configuration's model, optimizer and batches in this process (the code on ``sys.path``
    is the one measured); with ``WORLD_SIZE`` > 1 in the environment one rank of a DDP group
    (gloo, as Lightning on CPU) that trains on its share of every batch."""

    def __init__(self, args: argparse.Namespace) -> None:
        import torch

        torch.set_num_threads(args.threads)
        self.world, self.rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
        if self.world > 1:
            import torch.distributed as dist

            dist.init_process_group("gloo", rank=self.rank, world_size=self.world)
        try:
            from fimp._malloc import tune_glibc_malloc
        except ImportError:  # the baseline's code (75cbeaf) kept it in the bench command
            from fimp.commands.bench import tune_glibc_malloc
        from fimp.model import FIMP, FIMPConfig

        self.tuned = tune_glibc_malloc()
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

        self.model, self.loss_fn = model, loss_fn
        self.batches = _batches(args.batches, args.sim, args.n_batches, args.batch_size, args.seed, self.rank, self.world)
        model.train()
        self.net = model
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(model)  # Lightning's "ddp" defaults (every parameter gets a gradient)
        try:  # the optimizer `fimp train` builds (this code: fused AdamW over the parameter groups)
            from fimp.train.module import make_optimizer

            self.opt = make_optimizer(model, 5e-4, 1e-4)
        except ImportError:  # the baseline's code: its `fimp train` ran AdamW over the same groups, per tensor
            from fimp.train.module import param_groups

            self.opt = torch.optim.AdamW(param_groups(model, 1e-4), lr=5e-4)

    def step(self, step: int) -> tuple[float, float]:
        """One training step on batch ``step`` (mod the batches): wall ms (of the group) and CPU ms
        (this process; with DDP every rank's together)."""
        import torch

        batch = self.batches[step % len(self.batches)]
        torch.manual_seed(step)
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()  # every rank starts the step together: the wall time is the group's
        t0, c0 = time.perf_counter(), time.process_time()
        loss = self.loss_fn(self.net(batch), batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()  # with DDP: gradients all-reduced (averaged over the ranks) here
        self.opt.step()
        if self.world > 1:
            dist.barrier()
        wall, cpu = (time.perf_counter() - t0) * 1000.0, (time.process_time() - c0) * 1000.0
        if self.world > 1:
            total = torch.tensor([cpu], dtype=torch.float64)
            dist.all_reduce(total)
            cpu = float(total)
        return wall, cpu

    def shape(self) -> dict:
        """Scenes, agents, padded agent slots and lanes per (global) batch."""
        import torch

        counts = torch.tensor([[b.num_scenes, int(b.agent_mask.sum()), b.agent_mask.numel(), int(b.lane_mask.sum())]
                               for b in self.batches], dtype=torch.float64)
        if self.world > 1:
            import torch.distributed as dist

            dist.all_reduce(counts)
        scenes, agents, padded, lanes = counts.mean(0).tolist()
        return {"scenes_per_batch": scenes, "agents_per_batch": agents, "padded_slots_per_batch": padded,
                "lanes_per_batch": lanes, "processes": self.world, "malloc_tuned": self.tuned,
                "torch": torch.__version__}

    def close(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()


def worker(args: argparse.Namespace) -> dict:
    """One configuration timed alone in this process: median of ``args.steps`` steps (the per-module
    breakdown uses this mode)."""
    tr = _Trainer(args)
    times, cpu = [], []
    for step in range(args.warmup + args.steps):
        wall, c = tr.step(step)
        if step >= args.warmup:
            times.append(wall)
            cpu.append(c)
    extra = _breakdown(tr.model, tr.loss_fn, tr.opt, tr.batches) if args.breakdown else None
    res = _summary(times, cpu, tr.shape())
    tr.close()
    return {**res, **({"breakdown": extra} if extra else {})}


def serve(args: argparse.Namespace) -> None:
    """Lockstep mode: print one ``ready`` line, then for every line ``STEP`` on stdin run that
    training step and print its times (``quit`` ends). With DDP rank 0 reads stdin and passes
    each command on to the other ranks; only rank 0 prints."""
    import torch

    import fimp

    tr = _Trainer(args)
    shape = tr.shape()
    if tr.rank == 0:
        print(json.dumps({"ready": True, "fimp": str(Path(fimp.__file__).resolve().parent), **shape}), flush=True)
    while True:
        cmd = -1
        if tr.rank == 0:
            line = sys.stdin.readline().strip()
            cmd = int(line) if line and line != "quit" else -1
        if tr.world > 1:
            import torch.distributed as dist

            t = torch.tensor([cmd])
            dist.broadcast(t, 0)
            cmd = int(t)
        if cmd < 0:
            break
        wall, cpu = tr.step(cmd)
        if tr.rank == 0:
            print(json.dumps({"wall": wall, "cpu": cpu}), flush=True)
    tr.close()


def _summary(times: list[float], cpu: list[float], shape: dict) -> dict:
    ms = statistics.median(times)
    return {
        "ms_per_step": ms,
        "ms_per_step_min": min(times),
        "cpu_ms_per_step": statistics.median(cpu),
        "scenes_per_s": shape["scenes_per_batch"] / ms * 1000.0,
        "agents_per_s": shape["agents_per_batch"] / ms * 1000.0,
        "steps": len(times),
        **shape,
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
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker_command(mode: str, src: Path, width: int, threads: int, kind: str,
                    args: argparse.Namespace) -> tuple[list[str], dict[str, str]]:
    """Command line and environment of a ``--worker`` / ``--serve`` process of the code in ``src``."""
    env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    cmd = [sys.executable, __file__, mode, "--width", str(width), "--threads", str(threads), "--batches", kind,
           "--n-batches", str(args.n_batches), "--batch-size", str(args.batch_size), "--seed", str(args.seed)]
    return cmd + (["--sim", args.sim] if args.sim else []), env


def _run_worker(src: Path, width: int, threads: int, kind: str, args: argparse.Namespace, steps: int,
                breakdown: bool = False) -> dict:
    """One configuration timed alone in a fresh subprocess (:func:`worker`; the breakdown uses it)."""
    cmd, env = _worker_command("--worker", src, width, threads, kind, args)
    cmd += ["--steps", str(steps), "--warmup", str(args.warmup)] + (["--breakdown"] if breakdown else [])
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"worker failed ({src}, C={width}, {threads} thr, {kind}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _start_server(src: Path, width: int, threads: int, kind: str, args: argparse.Namespace,
                  processes: int) -> list[subprocess.Popen]:
    """A lockstep worker (:func:`serve`) of the code in ``src``: one process, or ``processes`` DDP ranks."""
    cmd, env = _worker_command("--serve", src, width, threads, kind, args)
    if processes > 1:
        env.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(_free_port()), WORLD_SIZE=str(processes))
    procs = []
    for r in range(processes):
        # stderr into an unnamed temporary file, not a pipe: a worker that warns a lot must not
        # block on a full pipe that nobody reads while the driver waits for its stdout
        err = tempfile.TemporaryFile(mode="w+")
        p = subprocess.Popen(cmd, env=dict(env, RANK=str(r)), stdin=subprocess.PIPE if r == 0 else subprocess.DEVNULL,
                             stdout=subprocess.PIPE, stderr=err, text=True)
        p.errlog = err  # type: ignore[attr-defined]
        procs.append(p)
    return procs


def _reply(procs: list[subprocess.Popen], what: str) -> dict:
    line = procs[0].stdout.readline()
    if not line:
        for p in procs:
            p.kill()
        err = ""
        for p in procs:
            p.wait()
            p.errlog.seek(0)
            err += p.errlog.read()
        raise SystemExit(f"lockstep worker died ({what}):\n{err[-3000:]}")
    return json.loads(line)


def _lockstep(width: int, threads: int, kind: str, args: argparse.Namespace, steps: int,
              processes: int = 1) -> dict:
    """Baseline and this code as two waiting workers that run the same training steps one at a time,
    alternately (ABBA order): each step of one code lies within seconds of the same step of the
    other, so the load of a shared machine, which drifts over minutes, cancels out of the paired
    ratios. Returns the row: both codes' medians and the medians of the per-step ratios."""
    servers = {"baseline": _start_server(Path(args.baseline), width, threads, kind, args, processes),
               "current": _start_server(HERE_SRC, width, threads, kind, args, processes)}
    try:
        shapes = {k: _reply(v, f"{k} start") for k, v in servers.items()}
        for name, src in (("baseline", Path(args.baseline)), ("current", HERE_SRC)):
            # an installed fimp would otherwise be measured in place of a mistyped --baseline
            got = Path(shapes[name].pop("fimp"))
            if got != (src / "fimp").resolve():
                raise SystemExit(f"the {name} worker imported fimp from {got}, not from {src}: "
                                 "--baseline must be the src folder of a checkout (holding fimp/)")
        wall: dict[str, list[float]] = {"baseline": [], "current": []}
        cpu: dict[str, list[float]] = {"baseline": [], "current": []}
        for step in range(args.warmup + steps):
            for name in (("baseline", "current") if step % 2 == 0 else ("current", "baseline")):
                procs = servers[name]
                procs[0].stdin.write(f"{step}\n")
                procs[0].stdin.flush()
                t = _reply(procs, f"{name} step {step}")
                if step >= args.warmup:
                    wall[name].append(t["wall"])
                    cpu[name].append(t["cpu"])
    finally:
        for procs in servers.values():
            if procs[0].poll() is None:
                try:
                    procs[0].stdin.write("quit\n")
                    procs[0].stdin.flush()
                except BrokenPipeError:
                    pass
            for p in procs:
                try:
                    p.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    p.kill()
    ratio_wall = [b / c for b, c in zip(wall["baseline"], wall["current"], strict=True)]
    ratio_cpu = [b / c for b, c in zip(cpu["baseline"], cpu["current"], strict=True)]
    q = statistics.quantiles(ratio_wall, n=4) if len(ratio_wall) >= 2 else [ratio_wall[0]] * 3
    row = {k: _summary(wall[k], cpu[k], {kk: v for kk, v in shapes[k].items() if kk != "ready"}) for k in servers}
    return {**row, "speedup": statistics.median(ratio_wall), "speedup_cpu": statistics.median(ratio_cpu),
            "speedup_quartiles": [q[0], q[2]], "paired_steps": len(ratio_wall)}


def _sim_preset(sim: str | None) -> str:
    """`` (preset P, seed S)`` of a ``fimp data sim`` cache (its sim-config.json one folder up), or ""."""
    if not sim:
        return ""
    try:
        cfg = json.loads((Path(sim).parent / "sim-config.json").read_text())
        return f" (`fimp data sim --preset {cfg['preset']['name']}`, seed {cfg['seed']})"
    except (OSError, KeyError, ValueError):
        return ""


def _machine(note: str) -> str:
    from fimp.commands.bench import cpu_model

    return f"{os.cpu_count()}-core {cpu_model()}, {platform.system()} ({note})"


def _kernels() -> list[str]:
    """The C kernels (:mod:`fimp.model.kernels`) this code's workers build and use ([] without a
    compiler, with ``FIMP_KERNELS=0``, or for code of before the kernels)."""
    probe = ("import json\ntry:\n    from fimp.model.kernels import KERNELS, kernel\nexcept ImportError:\n    print('[]')\n"
             "else:\n    print(json.dumps([n for n in KERNELS if kernel(n) is not None]))")
    env = {**os.environ, "PYTHONPATH": str(HERE_SRC)}
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=600)
    return json.loads(res.stdout.strip().splitlines()[-1]) if res.returncode == 0 and res.stdout.strip() else []


def _threads_label(row: dict) -> str:
    """``1`` / ``2`` threads of one process, or ``2 x 1 (DDP)`` for DDP ranks x threads each."""
    procs = int(row.get("processes", 1))
    return f"{procs} x {row['threads']} (DDP)" if procs > 1 else str(row["threads"])


def _markdown(result: dict) -> str:
    lines = [
        "# CPU training throughput (fwd + bwd + AdamW)",
        "",
        f"Written by `benchmarks/train_throughput.py`. Machine: {result['machine']}. Baseline: "
        f"`{result['baseline_label']}`, run in lockstep with this code (two waiting worker processes, the same "
        f"training steps on the same batches one at a time in ABBA order, {result['batch_size']} scenes per batch, "
        f"{result['warmup']} warm-up steps; ms/step = median over the steps; speed-up = median of the per-step "
        f"ratios baseline / this, with their quartiles). `small` preset at width C (8 heads, k = 10, Z = 5, M = 6).",
        "",
        *([f"This code ran with its C kernels ({', '.join(result['kernels'])}; `fimp.model.kernels`, built by the "
           "system C compiler on first use; `FIMP_KERNELS=0` runs the PyTorch versions instead).", ""]
          if result.get("kernels") else ["This code ran without C kernels (its PyTorch versions).", ""]
          if "kernels" in result else []),
        "| batches | C | threads | agents / batch (padded slots) | steps | baseline ms/step | this ms/step | speed-up (wall) [quartiles] | baseline CPU ms | this CPU ms | speed-up (CPU) | scenes/s | agents/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        cur, base = r["current"], r["baseline"]
        quart = r.get("speedup_quartiles")
        spread = f" [{quart[0]:.2f}-{quart[1]:.2f}]" if quart else ""
        lines.append(
            f"| {r['batches']} | {r['width']} | {_threads_label(r)} | {cur['agents_per_batch']:.0f} ({cur['padded_slots_per_batch']:.0f}) | "
            f"{r.get('paired_steps', cur.get('steps', ''))} | {base['ms_per_step']:.0f} | {cur['ms_per_step']:.0f} | "
            f"{r['speedup']:.2f}x{spread} | {base['cpu_ms_per_step']:.0f} | {cur['cpu_ms_per_step']:.0f} | "
            f"{r['speedup_cpu']:.2f}x | {cur['scenes_per_s']:.1f} | {cur['agents_per_s']:.0f} |"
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


def write(out: Path, result: dict, summary: str | None, markdown) -> int:
    """OUT.json and OUT.md (by ``markdown``) of ``result``, with ``summary`` where given."""
    if summary:
        result["summary"] = summary
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown(result))
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


def render(out: Path, summary: str | None, markdown) -> int:
    """``--render``: rewrite OUT.md from OUT.json by ``markdown``, with ``summary`` (kept in OUT.json)."""
    result = json.loads(out.with_suffix(".json").read_text())
    if summary:
        result["summary"] = summary
        out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown(result))
    print(f"wrote {out.with_suffix('.md')}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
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
    ap.add_argument("--no-ddp", action="store_true", help="skip the rows of 2 DDP processes x 1 thread")
    ap.add_argument("--machine-note", default="shared dev machine, other jobs running",
                    help="how loaded the machine was, for the results header")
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
    if args.serve:
        serve(args)
        return 0
    out = Path(args.out)
    if args.render:
        return render(out, args.summary, _markdown)
    if not args.baseline:
        ap.error("--baseline SRC is required (the src folder of the baseline checkout)")
    if args.breakdown_only:
        result = json.loads(out.with_suffix(".json").read_text())
        _add_breakdown(result, args)
        return write(out, result, args.summary, _markdown)
    kinds = (["sim"] if args.sim else []) + ["synthetic"]
    rows = []
    widths = [int(w) for w in args.widths.split(",")]
    plan = [(k, w, 1, args.steps, 1) for k in kinds for w in widths]
    if not args.no_2threads:
        plan += [(kinds[0], w, 2, args.steps_2threads, 1) for w in widths]
    if not args.no_ddp:
        plan += [(kinds[0], w, 1, args.steps_2threads, 2) for w in widths]
    for kind, width, threads, steps, procs in plan:
        row = _lockstep(width, threads, kind, args, steps, processes=procs)
        rows.append({"batches": kind, "width": width, "threads": threads, "processes": procs, **row})
        base, cur = row["baseline"], row["current"]
        print(f"{kind:9s} C={width:3d} {_threads_label(rows[-1])}: baseline {base['ms_per_step']:7.0f} ms  "
              f"this {cur['ms_per_step']:7.0f} ms  (paired {row['speedup']:.2f}x wall, quartiles "
              f"{row['speedup_quartiles'][0]:.2f}-{row['speedup_quartiles'][1]:.2f}; {row['speedup_cpu']:.2f}x CPU)",
              flush=True)
    result = {
        "machine": _machine(args.machine_note),
        "baseline_label": args.baseline_label,
        "batch_size": args.batch_size,
        "steps": args.steps,
        "warmup": args.warmup,
        "sim": args.sim,
        "kernels": _kernels(),
        "rows": rows,
        "note": "Wall times on a shared machine vary with the other jobs; the CPU-time columns count only the measuring "
                f"process and are the fairer comparison. sim = random batches of the SUMO scene cache `{args.sim}`"
                f"{_sim_preset(args.sim)}; synthetic = 40 agents / 800 lanes per scene. `2 x 1 (DDP)`: two processes "
                "of one thread each (torch.distributed, gloo, as `fimp train --devices 2` on CPU), each training on its "
                "contiguous half of every batch's scenes, gradients averaged over the two; wall time per step of the "
                "global batch, CPU time of both processes together.",
    }
    _add_breakdown(result, args)
    return write(out, result, args.summary, _markdown)


if __name__ == "__main__":
    raise SystemExit(main())
