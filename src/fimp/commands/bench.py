"""``fimp bench``: forward latency and training-step time of FIMP on synthetic scenes.

Scenes are Argoverse-1 sized (:func:`fimp.data.synthetic.make_synthetic_scene`: 20 history and
30 future steps, ``--agents`` agents, ``--lanes`` lane segments; 6 modes). Forward latency is
measured at ``--batch`` scenes per call (eval mode, no grad): median and p90 over ``--runs``
calls after ``--warmup`` calls. The training step (forward + backward + AdamW step, train
mode) is timed at ``--train-batch`` scenes when that is > 0. The standard sweep that writes
benchmarks/results/latency.{json,md} is ``python benchmarks/latency.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path
from typing import Any

from fimp._malloc import tune_glibc_malloc

__all__ = ["register", "run_benchmark", "machine_description"]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; the platform's processor name elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_description() -> str:
    """CPU model and core count (and the GPU when CUDA is used), in words."""
    return f"{cpu_model()}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}"


def _percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    k = (len(xs) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def run_benchmark(
    preset: str = "paper",
    agents: int = 30,
    lanes: int = 400,
    batch: int = 1,
    threads: int = 1,
    train_batch: int = 0,
    runs: int = 20,
    warmup: int = 3,
    train_runs: int = 3,
    device: str = "cpu",
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
    malloc_tune: bool = True,
    backend: str = "torch",
) -> dict[str, Any]:
    """Measure one configuration; returns the JSON-able result dict (see the module docstring).

    ``backend``: ``torch``, ``torchscript`` or ``onnxruntime`` (the same model traced by
    :func:`fimp.export.compile_backend`; the timed call is the whole ``Batch -> FIMPOutput``
    path, input conversion included). The training step always runs in torch.

    Times are wall-clock; ``*_cpu_ms`` are this process's CPU time for the same calls (on a
    shared machine wall time also counts the time other processes held the core).
    """
    import torch

    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene
    from fimp.model import FIMP, FIMPConfig
    from fimp.train.loss import model_loss

    cfg = FIMPConfig.preset(preset, **(overrides or {}))  # validate before any process-wide setting
    tuned = tune_glibc_malloc() if malloc_tune and not device.startswith("cuda") else False
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    dev = torch.device(device)
    cuda = dev.type == "cuda"

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize(dev)

    def scenes(n: int):
        feats = [
            scene_to_features(
                make_synthetic_scene(
                    num_agents=agents, num_lanes=lanes, num_history=cfg.num_history, num_future=cfg.num_future, seed=seed + k
                )
            )
            for k in range(n)
        ]
        return collate(feats).to(dev)

    model = FIMP(cfg, fast_path=True).to(dev).eval().set_fold_cache(True)  # as Predictor runs it
    params = sum(p.numel() for p in model.parameters())
    forward = model
    if backend != "torch":
        from fimp.export import compile_backend

        forward = compile_backend(model, backend, dev, threads)
    data = scenes(batch)
    times: list[float] = []
    cpu: list[float] = []
    with torch.no_grad():
        for _ in range(warmup):
            forward(data)
        sync()
        for _ in range(runs):
            t0, c0 = time.perf_counter(), time.process_time()
            forward(data)
            sync()
            times.append((time.perf_counter() - t0) * 1000.0)
            cpu.append((time.process_time() - c0) * 1000.0)
    result: dict[str, Any] = {
        "preset": preset,
        "overrides": overrides or {},
        "agents": agents,
        "lanes": lanes,
        "batch": batch,
        "threads": threads,
        "device": str(dev),
        "backend": backend,
        "params": params,
        "latency_ms": {
            "median": statistics.median(times),
            "p90": _percentile(times, 0.9),
            "min": min(times),
            "runs": runs,
        },
        "latency_cpu_ms": {"median": statistics.median(cpu), "p90": _percentile(cpu, 0.9)},
        "latency_ms_per_scene": statistics.median(times) / batch,
        "malloc_tuned": tuned,
    }
    if train_batch > 0:
        tdata = scenes(train_batch)
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-4)
        steps: list[float] = []
        steps_cpu: list[float] = []
        for k in range(1 + train_runs):
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            losses = model_loss(model(tdata), tdata, cfg)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            sync()
            if k > 0:  # the first step warms up allocators and AdamW state
                steps.append((time.perf_counter() - t0) * 1000.0)
                steps_cpu.append((time.process_time() - c0) * 1000.0)
        result["train_batch"] = train_batch
        result["train_step_ms"] = {"median": statistics.median(steps), "min": min(steps), "runs": train_runs}
        result["train_step_cpu_ms"] = {"median": statistics.median(steps_cpu), "min": min(steps_cpu)}
    result["peak_memory_mb"] = (
        torch.cuda.max_memory_allocated(dev) / 2**20 if cuda else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    )
    result["peak_memory_kind"] = "cuda max_memory_allocated" if cuda else "process max RSS"
    result["torch_version"] = torch.__version__
    result["machine"] = machine_description() + (f"; {torch.cuda.get_device_name(dev)}" if cuda else "")
    return result


def _handler(args: argparse.Namespace) -> int:
    from fimp.cli import UserError
    from fimp.export import ExportError
    from fimp.model import PRESETS

    if args.preset not in PRESETS:
        raise UserError(f"unknown preset {args.preset!r}; choose one of {', '.join(PRESETS)}")
    for name in ("agents", "lanes", "batch", "threads", "runs"):
        if getattr(args, name) < 1:
            raise UserError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UserError("--device cuda requested but torch has no CUDA device here")
    overrides = {}
    for item in args.set or []:
        if "=" not in item:
            raise UserError(f"--set expects FIELD=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    try:
        res = run_benchmark(
            preset=args.preset,
            agents=args.agents,
            lanes=args.lanes,
            batch=args.batch,
            threads=args.threads,
            train_batch=args.train_batch,
            runs=args.runs,
            warmup=args.warmup,
            train_runs=args.train_runs,
            device=args.device,
            overrides=overrides,
            malloc_tune=not args.no_malloc_tune,
            backend=args.backend,
        )
    except (ValueError, TypeError, ExportError) as e:
        raise UserError(str(e)) from None
    text = json.dumps(res, indent=2)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    if not args.quiet:
        print(text)
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="forward latency / training-step time on synthetic Argoverse-sized scenes",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", default="paper", help="model preset: paper, small, paper-av2, small-av2 (default paper)")
    p.add_argument("--agents", type=int, default=30, help="agents per scene (default 30)")
    p.add_argument("--lanes", type=int, default=400, help="lane segments per scene (default 400)")
    p.add_argument("--batch", type=int, default=1, help="scenes per forward call for the latency (default 1)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--train-batch", type=int, default=0, help="also time a training step at this batch size (0 = no)")
    p.add_argument("--runs", type=int, default=20, help="timed forward calls (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed forward calls first (default 3)")
    p.add_argument("--train-runs", type=int, default=3, help="timed training steps (after one warm-up step)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    p.add_argument(
        "--backend", default="torch", choices=("torch", "torchscript", "onnxruntime"),
        help="what runs the forward pass (default torch); onnxruntime: CPU, pip install 'fimp[export]'",
    )  # fmt: skip
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a FIMPConfig field (repeatable)")
    p.add_argument(
        "--no-malloc-tune", action="store_true", help="keep glibc's default mmap/trim thresholds (see tune_glibc_malloc)"
    )
    p.add_argument("--json", metavar="PATH", help="also write the result to this JSON file")
    p.add_argument("--quiet", action="store_true", help="do not print the JSON result")
    p.set_defaults(func=_handler)
