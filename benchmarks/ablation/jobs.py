"""Jobs of the ablation benchmark: configs, the shared budget, resume, one job, the job pool, the code pin.

A job is one (variant, seed): ``fimp.train.runner.fit`` (the ``fimp train`` code) with the
recipe, the variant's model switch and ``trainer.max_steps`` = the budget, then
:func:`fimp.evaluate.evaluate` of the final weights on the test split; its result file
``OUT/ablations/<variant>-s<seed>.json`` marks it done. A killed job resumes from the run's
``last.ckpt``.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from .common import ENTRY, ROOT, AblationError, Paths, atomic_json, clean
from .variants import HEADLINE, PRIORITY, VARIANTS

__all__ = ["base_config", "job_config", "make_budget", "budget_key", "data_fingerprint", "load_result",
           "pending_jobs", "train_job", "run_job", "run_pool", "pin_code", "machine", "data_info",
           "train_loss_tail"]


# ------------------------------------------------------------------------------ configs
def base_config(config_path: Path, data: Path | None = None, overrides: list[str] | None = None) -> dict:
    """The resolved training config of the benchmark (the full FIMP): the recipe, ``key=value``
    ``overrides`` (e.g. ``optim.lr=1e-3``, any key ``fimp train`` accepts) and the data folders."""
    from fimp.train.config import ConfigError, load_config

    try:
        cfg = load_config(config_path, overrides or [])
    except ConfigError as e:
        raise AblationError(str(e)) from None
    if data is not None:
        cfg["data"]["train"] = str(Path(data) / "train")
        cfg["data"]["test"] = str(Path(data) / "test")
    cfg["data"]["val"] = None
    return cfg


def job_config(base: dict, name: str, seed: int, run_dir: Path, steps: int) -> dict:
    """Training config of one (variant, seed) job: the base with the variant's model switch, the
    seed, the run folder and the step budget (``trainer.max_steps``; the cosine schedule anneals
    over exactly these steps)."""
    cfg = copy.deepcopy(base)
    cfg["model"] = {**cfg["model"], **VARIANTS[name].overrides}
    cfg["seed"] = int(seed)
    cfg["out"] = str(run_dir)
    cfg["trainer"]["max_steps"] = int(steps)
    cfg["trainer"]["max_epochs"] = -1  # the step budget alone ends the run
    return cfg


# ------------------------------------------------------------------------------ budget / machine
def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


def data_fingerprint(data: Path) -> str:
    """A short hash of the benchmark data's identity: the generator settings (sim-config.json, with
    the generator version) and the train/test manifests. Two folders of the same name made by
    different generator versions or settings get different fingerprints, so their results are
    never mixed."""
    h = hashlib.sha256()
    for rel_path in ("sim-config.json", "train/manifest.json", "test/manifest.json"):
        f = Path(data) / rel_path
        h.update(rel_path.encode() + b"\0" + (f.read_bytes() if f.is_file() else b"-") + b"\0")
    return h.hexdigest()[:12]


def make_budget(args: argparse.Namespace, base: dict, data_sha: str | None = None) -> dict:
    """The shared training budget (recorded in every result file and in ablations.json).

    ``data_sha`` replaces the fingerprint of ``args.data`` (a report rebuilt without the data).
    """
    if args.budget_minutes is not None:
        mode = {"mode": "minutes", "minutes": float(args.budget_minutes), "steps": None}
    else:
        mode = {"mode": "steps", "steps": int(args.budget_steps), "minutes": None}
    config = Path(args.config).resolve()
    overrides = list(getattr(args, "set", None) or [])
    return {
        **mode,
        "batch_size": int(base["data"]["batch_size"]),
        "lr": float(base["optim"]["lr"]),
        "threads_per_job": int(base["trainer"].get("threads") or 1),
        "config": str(config.relative_to(ROOT)) if config.is_relative_to(ROOT) else str(args.config),
        "config_sha": _sha(Path(args.config)),
        # recipe options on top of the config file (None without any, as in results made before --set)
        "overrides": overrides or None,
        "data": Path(args.data).resolve().name,
        "data_sha": data_sha or data_fingerprint(Path(args.data)),
        "test_limit": args.test_limit,
        # where the jobs train; not part of budget_key (the same budget on a GPU is the same experiment)
        "accelerator": getattr(args, "accelerator", "cpu"),
    }


_KEY = ("mode", "steps", "minutes", "batch_size", "config_sha", "overrides", "data", "data_sha", "test_limit")


def budget_key(budget: dict) -> dict:
    """The part of the budget that must agree for results to be comparable."""
    return {k: budget.get(k) for k in _KEY}


def machine() -> str:
    """A one-line description of this machine."""
    import torch

    from fimp.commands.bench import cpu_model

    return f"{os.cpu_count()}-core CPU ({cpu_model()}), {platform.system()} {platform.release()}, Python {platform.python_version()}, torch {torch.__version__}"


def data_info(data: Path) -> dict:
    """Scene counts of the benchmark data and the generator settings ({"path"} without a summary)."""
    out: dict[str, Any] = {"path": str(data)}
    s = Path(data) / "summary.json"
    if s.is_file():
        summ = json.loads(s.read_text())
        out.update({k: summ.get(k) for k in ("preset", "seed", "scenes", "agents_per_scene", "focal_primary_category")})
        # written by newer generators only (issue 15's dense benchmark): which settings, how busy each split is
        out.update({k: summ[k] for k in ("generator_version", "preset_settings", "agents_per_scene_by_split",
                                          "focal_categories", "teleports", "scenes_dropped_for_teleports")
                    if k in summ})
        out["generation_wall_s"] = (summ.get("generation_time_s") or {}).get("last_run_wall")
    return out


# ------------------------------------------------------------------------------ results / resume
def load_result(path: Path, budget: dict) -> dict | None:
    """A finished job's result, or None when absent. A result trained under another budget,
    config or dataset is refused with a clear message (it must not be mixed in silently)."""
    if not path.is_file():
        return None
    try:
        res = json.loads(path.read_text())
    except json.JSONDecodeError:
        raise AblationError(f"{path} is not valid JSON (a truncated write?); delete it to rerun that job") from None
    if budget_key(res.get("budget", {})) != budget_key(budget):
        raise AblationError(
            f"{path} was made with budget {budget_key(res.get('budget', {}))}, this run asks for "
            f"{budget_key(budget)}; use another --out or delete {path.parent} to start over"
        )
    return res


def pending_jobs(names: list[str], seeds: list[int], paths: Paths, budget: dict) -> list[tuple[str, int]]:
    """(variant, seed) jobs without a result file: the headline variants (full FIMP, no future
    interaction, FIMP + auxiliary affinity loss) for every seed first, then the others, seed-major."""
    trained = [n for n in names if VARIANTS[n].trained]
    order = sorted(trained, key=lambda n: PRIORITY.index(n) if n in PRIORITY else len(PRIORITY))
    head = [n for n in order if n in HEADLINE]
    rest = [n for n in order if n not in HEADLINE]
    jobs = []
    for group in (head, rest):
        for seed in seeds:
            for n in group:
                if load_result(paths.result(n, seed), budget) is None:
                    jobs.append((n, seed))
    return jobs


def train_loss_tail(run_dir: Path, points: int = 4) -> dict:
    """Mean training loss (total, reg, cls) over the last ``points`` logged steps of a run's CSV
    log (single-batch values every log_every_n_steps: a noisy diagnostic); {} without a log."""
    import csv

    rows = []
    for log in sorted(run_dir.glob("logs/version_*/metrics.csv")):
        with open(log, newline="") as fh:
            rows += [r for r in csv.DictReader(fh) if r.get("train/loss_step")]
    rows.sort(key=lambda r: int(r["step"]))
    tail = rows[-points:]
    if not tail:
        return {}
    mean = {key: sum(float(r[key]) for r in tail) / len(tail)
            for key in ("train/loss_step", "train/reg", "train/cls") if key in tail[0]}
    return {"train_loss_tail": {"loss": mean.get("train/loss_step"), "reg": mean.get("train/reg"),
                                "cls": mean.get("train/cls"), "steps": [int(r["step"]) for r in tail]}}


# ------------------------------------------------------------------------------ one job
def probe_step_time(cfg: dict, steps: int = 10) -> float:
    """Median seconds per optimiser step (the module's training step + backward + AdamW) of the
    job's model on its first training batches (for ``--budget-minutes``)."""
    import warnings

    import torch

    from fimp.train.module import FimpLightningModule, resolve_model_config
    from fimp.train.runner import make_datamodule

    if cfg["trainer"].get("threads"):
        torch.set_num_threads(int(cfg["trainer"]["threads"]))
    dm = make_datamodule(cfg)
    module = FimpLightningModule(resolve_model_config(cfg["model"], dm.num_history, dm.num_future), optim=cfg["optim"])
    module.train()
    opt = torch.optim.AdamW(module.parameters(), lr=0.0)
    loader = dm.train_dataloader()
    it = iter(loader)
    times = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*self.log.*")  # no Trainer here: logging is a no-op
        for i in range(steps + 2):  # the first 2 steps warm up and are not timed
            batch = next(it, None)
            if batch is None:  # fewer batches than probe steps: start the epoch again
                it = iter(loader)
                batch = next(it)
            t0 = time.perf_counter()
            loss = module.training_step(batch, i)
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
    times = sorted(times[2:])
    return float(times[len(times) // 2])


def _weights_only(src: Path, dst: Path) -> int:
    """Copy a Lightning checkpoint without optimiser / scheduler / callback state; returns its step."""
    import torch

    ck = torch.load(src, map_location="cpu", weights_only=True)
    # current_model_state: the raw weights next to the EMA average (trainer.ema_decay), only needed to resume
    for key in ("optimizer_states", "lr_schedulers", "callbacks", "MixedPrecision", "loops", "current_model_state",
                "averaging_state"):
        ck.pop(key, None)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save(ck, tmp)
    os.replace(tmp, dst)
    return int(ck.get("global_step", -1))


def train_job(cfg: dict, budget: dict, run_dir: Path) -> dict:
    """Train one variant for the budget's steps with ``fimp.train.runner.fit`` (resuming a killed
    run), then write its final weights to ``run_dir/final.ckpt``; returns the train info."""
    import yaml

    from fimp.train.runner import TrainError, fit

    t0 = time.time()
    cfg = copy.deepcopy(cfg)
    tr = cfg["trainer"]
    gpu = budget.get("accelerator", "cpu") == "gpu"
    tr.update(accelerator="gpu" if gpu else "cpu", devices=1, num_nodes=1, progress_bar=False)
    last = run_dir / "checkpoints" / "last.ckpt"
    resume = last.is_file()
    probe = None
    if budget["mode"] == "steps":
        tr["max_steps"] = int(budget["steps"])
    elif resume and (run_dir / "config.yaml").is_file():  # keep the step count (and schedule) of the first start
        tr["max_steps"] = int(yaml.safe_load((run_dir / "config.yaml").read_text())["trainer"]["max_steps"])
    else:
        probe = probe_step_time(cfg)
        tr["max_steps"] = max(10, int(float(budget["minutes"]) * 60.0 / probe))
    try:
        summary = fit(cfg, resume=resume)
    except TrainError as e:
        raise AblationError(f"{run_dir.name}: {e}") from None
    steps = int(tr["max_steps"])
    final = run_dir / "final.ckpt"
    if summary["global_step"] != steps or not last.is_file():
        raise AblationError(f"{run_dir.name}: training stopped at step {summary['global_step']} of {steps}; rerun to resume it")
    if _weights_only(last, final) != steps:
        raise AblationError(f"{last} is not the checkpoint of step {steps}; delete {run_dir} to rerun the job")
    from fimp.train.module import resolve_model_config
    from fimp.train.runner import make_datamodule

    dm = make_datamodule(cfg)
    return {
        "steps": steps,
        "epochs": round(steps * dm.batch_size / max(1, len(dm.datasets["train"])), 3),
        "wall_s": round(time.time() - t0, 1),
        "resumed": resume,
        "probe_s_per_step": probe,
        "threads": int(tr.get("threads") or 1),
        "params": int(summary["num_parameters"]),
        "model_config": resolve_model_config(cfg["model"], dm.num_history, dm.num_future),
        "checkpoint": str(final),
        **train_loss_tail(run_dir),
    }


def run_job(name: str, seed: int, args: argparse.Namespace) -> dict:
    """Train + evaluate one (variant, seed) and write its result file (the ``--job`` entry)."""
    from fimp.evaluate import evaluate
    from fimp.predict import Predictor

    paths = Paths(Path(args.out))
    base = base_config(Path(args.config), Path(args.data), args.set)
    budget = make_budget(args, base)
    run_dir = paths.run_dir(name, seed)
    cfg = job_config(base, name, seed, run_dir, budget.get("steps") or 0)
    info = train_job(cfg, budget, run_dir)
    t0 = time.time()
    device = "cuda" if budget.get("accelerator") == "gpu" else "cpu"
    predictor = Predictor.from_checkpoint(info["checkpoint"], device=device)
    ev = evaluate(predictor, cfg["data"]["test"], limit=args.test_limit, batch_size=32, progress=False,
                  checkpoint=info["checkpoint"])
    info["eval_s"] = round(time.time() - t0, 1)
    res = {
        "variant": name,
        "seed": seed,
        "metrics": clean(ev["models"]["fimp"]),
        "constant_velocity": clean(ev["models"]["constant_velocity"]),
        "num_scenes": ev["num_scenes"],
        "params": info.pop("params"),
        "train": info,
        "budget": budget,
        "machine": machine(),
        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    atomic_json(paths.result(name, seed), res)
    return res


# ------------------------------------------------------------------------------ pool
def job_command(args: argparse.Namespace, name: str, seed: int) -> list[str]:
    """The ``--job`` command line of one job (the options that define the budget and data)."""
    cmd = [sys.executable, str(ENTRY), "--config", str(args.config), "--data", str(args.data), "--out", str(args.out)]
    if args.test_limit is not None:
        cmd += ["--test-limit", str(args.test_limit)]
    cmd += ["--budget-minutes", str(args.budget_minutes)] if args.budget_minutes is not None else ["--budget-steps", str(args.budget_steps)]
    cmd += ["--accelerator", args.accelerator]
    for item in args.set or []:
        cmd += ["--set", item]
    return cmd + ["--job", name, str(seed)]


def run_pool(jobs: list[tuple[str, int]], args: argparse.Namespace, log_dir: Path) -> list[str]:
    """Run jobs as ``--job`` subprocesses, ``--workers`` at a time; returns failure messages."""
    from tqdm import tqdm

    log_dir.mkdir(parents=True, exist_ok=True)
    todo, running, failed = list(jobs), {}, []
    bar = tqdm(total=len(jobs), desc="ablation jobs", unit="job", disable=args.no_progress)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    started = 0
    while todo or running:
        while todo and len(running) < args.workers:
            name, seed = todo.pop(0)
            log = open(log_dir / f"{name}-s{seed}.log", "a")  # noqa: SIM115 - closed when the job ends
            job_env = env
            if args.accelerator == "gpu":  # spread the jobs over the GPUs, one visible GPU per job
                job_env = dict(env, CUDA_VISIBLE_DEVICES=str(started % args.gpus))
            started += 1
            proc = subprocess.Popen(job_command(args, name, seed), stdout=log, stderr=subprocess.STDOUT, env=job_env)
            running[proc] = (name, seed, log, time.time())
            print(f"[{time.strftime('%H:%M:%S')}] started {name} seed {seed} (pid {proc.pid})", flush=True)
        time.sleep(2.0)
        for proc in [p for p in running if p.poll() is not None]:
            name, seed, log, t0 = running.pop(proc)
            log.close()
            msg = f"{name} seed {seed}: {'done' if proc.returncode == 0 else f'FAILED (exit {proc.returncode})'} in {(time.time() - t0) / 60:.1f} min"
            print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)
            if proc.returncode != 0:
                failed.append(f"{msg}; see {log_dir / f'{name}-s{seed}.log'}")
            bar.update(1)
    bar.close()
    return failed


# ------------------------------------------------------------------------------ code pin
def pin_code(out: Path, create: bool) -> str | None:
    """Run every job of a benchmark with the same fimp code, even while ``src/fimp`` changes.

    The first (non-job) run copies ``src/fimp`` to ``OUT/ablations/runs/_code/src`` and records the
    git commit; every later run and job puts that copy first on ``sys.path``. Delete
    ``OUT/ablations/runs`` to start a benchmark over with new code. Returns the recorded commit.
    """
    import shutil

    snap = Paths(out).runs / "_code"
    src = snap / "src"
    if not (src / "fimp" / "__init__.py").is_file():
        if not create:
            return None
        shutil.copytree(ROOT / "src" / "fimp", src / "fimp", ignore=shutil.ignore_patterns("__pycache__"))
        try:
            head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
            dirty = subprocess.run(["git", "status", "--porcelain", "src/fimp"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            head, dirty = "unknown", ""
        (snap / "COMMIT").write_text(head + (" + uncommitted changes in src/fimp" if dirty else "") + "\n")
    if any(m == "fimp" or m.startswith("fimp.") for m in sys.modules):
        raise AblationError("fimp was imported before the pinned code could be put on sys.path")
    if not (src / "fimp" / "analysis" / "__init__.py").is_file():
        raise AblationError(f"the fimp code pinned at {snap} predates fimp.analysis (the ablation package needs it); "
                            f"delete {Paths(out).runs} to start over with the current code, or pass --no-pin")
    sys.path.insert(0, str(src))
    return (snap / "COMMIT").read_text().strip() if (snap / "COMMIT").is_file() else "unknown"
