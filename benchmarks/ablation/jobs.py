"""Jobs of the ablation benchmark: configs, the shared budget, resume, one job, the job pool, the code pin.

A job is one (variant, seed): ``fimp.train.runner.fit`` (the ``fimp train`` code) with the
recipe, the variant's model switch and ``trainer.max_steps`` = the budget, then
:func:`fimp.evaluate.evaluate` of the final weights on the test split; its result file
``OUT/ablations/<variant>-s<seed>.json`` marks it done. A killed job resumes from the run's
``last.ckpt``; one killed after its training (``train.json`` in the run folder) only evaluates.

Which final weights (``--weights``, recorded in the budget): ``saved`` (the checkpoint's
``state_dict``, the EMA average with ``trainer.ema_decay``), ``raw`` (the optimiser's own weights
beside the average) or ``select`` (the default with an EMA): both are evaluated on the first
``--select-scenes`` scenes of the data's val split, the one with the lower focal brier-minFDE_6
is evaluated on test (the protocol of ``fimp pretrained export --weights``). The run folder holds
both candidates (``final-saved.ckpt``, ``final-raw.ckpt``) and ``final.ckpt``, a copy of the
evaluated ones (what the latency and the analysis read).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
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
           "pending_jobs", "train_job", "evaluate_checkpoint", "select_weights", "run_job", "run_pool", "pin_code",
           "missing_fimp_api", "driver_fimp_imports",
           "machine", "data_info", "train_loss_tail", "recipe_ema", "weights_mode", "val_split",
           "SELECT_METRIC", "SELECT_KEYS", "SELECT_SCENES"]

#: the val selection (--weights select): the metric it minimises, the metrics recorded per candidate
SELECT_METRIC = "brierFDE_6"
SELECT_KEYS = ("minADE_6", "minFDE_6", "MR_6", "brierFDE_6", "minFDE_1", "all_minFDE_6", "overlap_rate")
#: default --select-scenes: the first N scenes of the val split (the shipping protocol's 1 000)
SELECT_SCENES = 1000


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


def recipe_ema(cfg: dict) -> float | None:
    """The recipe's ``trainer.ema_decay`` (None without weight averaging; 0 means none, as in ``fit``)."""
    ema = (cfg.get("trainer") or {}).get("ema_decay")
    if isinstance(ema, bool) or not isinstance(ema, int | float) or ema == 0:
        return None
    return float(ema)


def weights_mode(args: argparse.Namespace, base: dict) -> str:
    """``--weights`` resolved against the recipe: ``select`` by default with ``trainer.ema_decay``,
    ``saved`` (the only weights there are) without it; ``raw`` without an EMA is refused."""
    asked = getattr(args, "weights", None)
    if recipe_ema(base) is None:
        if asked == "raw":
            raise AblationError("--weights raw needs a recipe with trainer.ema_decay (the raw weights are kept beside "
                                "the moving average); this recipe has none, so its runs have only their saved weights: "
                                "drop --weights, or add --set trainer.ema_decay=0.999")
        return "saved"  # a selection between one candidate: the saved weights
    return asked or "select"


def make_budget(args: argparse.Namespace, base: dict, data_sha: str | None = None) -> dict:
    """The shared training budget (recorded in every result file and in ablations.json), with the
    weights evaluated on test (``weights``: saved / raw / select; ``select``: the val subset the
    choice is made on).

    ``data_sha`` replaces the fingerprint of ``args.data`` (a report rebuilt without the data).

    Raises:
        AblationError: ``--weights raw`` on a recipe without ``trainer.ema_decay``.
    """
    if args.budget_minutes is not None:
        mode = {"mode": "minutes", "minutes": float(args.budget_minutes), "steps": None}
    else:
        mode = {"mode": "steps", "steps": int(args.budget_steps), "minutes": None}
    config = Path(args.config).resolve()
    overrides = list(getattr(args, "set", None) or [])
    weights = weights_mode(args, base)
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
        # which final weights are evaluated on test (fimp pretrained export --weights, plus the val selection)
        "ema_decay": recipe_ema(base),
        "weights": weights,
        "select": ({"split": "val", "scenes": int(getattr(args, "select_scenes", None) or SELECT_SCENES),
                    "metric": SELECT_METRIC} if weights == "select" else None),
    }


_KEY = ("mode", "steps", "minutes", "batch_size", "config_sha", "overrides", "data", "data_sha", "test_limit")


def budget_key(budget: dict) -> dict:
    """The part of the budget that must agree for results to be comparable (a budget recorded
    before ``--weights`` existed evaluated the saved weights, without a selection)."""
    return {**{k: budget.get(k) for k in _KEY}, "weights": budget.get("weights") or "saved",
            "select": budget.get("select")}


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


def _weights_only(src: Path, dst: Path, weights: str = "saved") -> int:
    """Copy a Lightning checkpoint without optimiser / scheduler / callback state; returns its step.

    ``weights``: ``saved`` keeps its ``state_dict`` (the EMA average with ``trainer.ema_decay``);
    ``raw`` puts the optimiser's own weights (``current_model_state``) in its place, as
    ``fimp pretrained export --weights raw`` does.
    """
    import torch

    from fimp.pretrained import PretrainedError, checkpoint_weights

    ck = torch.load(src, map_location="cpu", weights_only=True)
    try:
        ck["state_dict"], label = checkpoint_weights(ck, weights, src)  # the rule of fimp pretrained export
    except PretrainedError as e:
        raise AblationError(str(e)) from None
    if isinstance(ck.get("fimp"), dict):  # the header records which weights these are, as an exported model's does
        ck["fimp"] = {**ck["fimp"], "weights": label}
    # current_model_state: the raw weights next to the EMA average (trainer.ema_decay), only needed to resume
    for key in ("optimizer_states", "lr_schedulers", "callbacks", "MixedPrecision", "loops", "current_model_state",
                "averaging_state"):
        ck.pop(key, None)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save(ck, tmp)
    os.replace(tmp, dst)
    return int(ck.get("global_step", -1))


def _install(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` atomically (a killed copy leaves the old file)."""
    import shutil

    tmp = dst.with_name(dst.name + ".tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _finished_training(run_dir: Path, budget: dict) -> dict | None:
    """The train info of a run whose training finished (``train.json``, written after its final
    weights), or None: a job killed during its evaluation does not train again."""
    marker = run_dir / "train.json"
    if not marker.is_file():
        return None
    try:
        info = json.loads(marker.read_text())
    except json.JSONDecodeError:
        return None
    if budget["mode"] == "steps" and info.get("steps") != int(budget["steps"]):
        return None
    files = [run_dir / "final.ckpt", *(run_dir / f for f in (info.get("candidates") or {}).values())]
    if not all(f.is_file() for f in files):
        return None
    return {**info, "checkpoint": str(run_dir / "final.ckpt"), "training_reused": True}


def train_job(cfg: dict, budget: dict, run_dir: Path) -> dict:
    """Train one variant for the budget's steps with ``fimp.train.runner.fit`` (resuming a killed
    run), then write its final weights to ``run_dir/final.ckpt`` (the saved ones) and, when the run
    averages its weights (``trainer.ema_decay``), both candidates ``final-saved.ckpt`` /
    ``final-raw.ckpt``; returns the train info (also written to ``run_dir/train.json``, after which
    a rerun reuses the finished training instead of calling ``fit`` again)."""
    import yaml

    from fimp.train.runner import TrainError, fit

    done = _finished_training(run_dir, budget)
    if done is not None:
        return done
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
    candidates = {"saved": final.name}
    if recipe_ema(cfg) is not None:  # the raw weights beside the average: both are candidates for the test
        candidates = {w: f"final-{w}.ckpt" for w in ("saved", "raw")}
        for w, f in candidates.items():
            _weights_only(last, run_dir / f, w)
    from fimp.train.module import resolve_model_config
    from fimp.train.runner import make_datamodule

    dm = make_datamodule(cfg)
    info = {
        "steps": steps,
        "epochs": round(steps * dm.batch_size / max(1, len(dm.datasets["train"])), 3),
        "wall_s": round(time.time() - t0, 1),
        "resumed": resume,
        "probe_s_per_step": probe,
        "threads": int(tr.get("threads") or 1),
        "params": int(summary["num_parameters"]),
        "model_config": resolve_model_config(cfg["model"], dm.num_history, dm.num_future),
        "checkpoint": str(final),
        "candidates": candidates,
        **train_loss_tail(run_dir),
    }
    atomic_json(run_dir / "train.json", clean(info))
    return info


def evaluate_checkpoint(ckpt: Path, data: str | Path, limit: int | None, device: str = "cpu") -> dict:
    """:func:`fimp.evaluate.evaluate` (``fimp eval``) of one checkpoint on the first ``limit``
    scenes of a split: the one evaluation path of a job (the test split and the val selection)."""
    from fimp.evaluate import evaluate
    from fimp.predict import Predictor

    predictor = Predictor.from_checkpoint(ckpt, device=device)
    return evaluate(predictor, data, limit=limit, batch_size=32, progress=False, checkpoint=str(ckpt))


def select_weights(candidates: dict[str, Path], val: Path, scenes: int, device: str, cache: Path,
                   key: dict) -> dict:
    """The val selection of ``--weights select``: every candidate (``saved``, ``raw``) evaluated on
    the first ``scenes`` scenes of ``val``; ``chosen`` is the one with the lower focal
    brier-minFDE_6 (:data:`SELECT_METRIC`; a tie keeps the saved weights). Cached in ``cache``
    under ``key``, so a job killed during its test evaluation does not select again."""
    from .evaluation import cached

    def make() -> dict:
        t0 = time.time()
        metrics, n = {}, 0
        for w, ck in candidates.items():
            ev = evaluate_checkpoint(ck, val, scenes, device)
            metrics[w] = {k: ev["models"]["fimp"].get(k) for k in SELECT_KEYS}
            n = ev["num_scenes"]
        score = {w: m.get(SELECT_METRIC) for w, m in metrics.items()}
        bad = [w for w, v in score.items() if not isinstance(v, int | float) or not math.isfinite(v)]
        if bad:
            raise AblationError(f"the {', '.join(bad)} weights have no finite {SELECT_METRIC} on {val} "
                                f"(first {scenes} scenes): nothing to select by")
        chosen = min(candidates, key=lambda w: score[w])  # the first of equal ones: saved
        return {"split": "val", "scenes": n, "requested_scenes": int(scenes), "metric": SELECT_METRIC,
                "chosen": chosen, "candidates": metrics, "eval_s": round(time.time() - t0, 1)}

    return cached(cache, key, make)


def val_split(data: Path) -> Path:
    """The val split of a benchmark dataset (where ``--weights select`` chooses)."""
    return Path(data) / "val"


def run_job(name: str, seed: int, args: argparse.Namespace) -> dict:
    """Train + evaluate one (variant, seed) and write its result file (the ``--job`` entry).

    After training: the weights of ``budget["weights"]`` (``select``: the val selection of
    :func:`select_weights`) are copied to ``final.ckpt`` and only they are evaluated on test; the
    result's ``weights`` record says which, with the selection (both candidates' val metrics).
    """
    paths = Paths(Path(args.out))
    base = base_config(Path(args.config), Path(args.data), args.set)
    budget = make_budget(args, base)
    run_dir = paths.run_dir(name, seed)
    cfg = job_config(base, name, seed, run_dir, budget.get("steps") or 0)
    info = train_job(cfg, budget, run_dir)
    device = "cuda" if budget.get("accelerator") == "gpu" else "cpu"
    mode = budget.get("weights") or "saved"
    candidates = {w: run_dir / f for w, f in (info.get("candidates") or {"saved": "final.ckpt"}).items()}
    selection = None
    if mode == "select":
        sel = budget["select"]
        if "raw" not in candidates:
            raise AblationError(f"{run_dir.name}: --weights select, but the run kept no raw weights beside its saved ones")
        selection = select_weights(candidates, val_split(Path(args.data)), int(sel["scenes"]), device,
                                   run_dir / "selection.json", {"budget": budget, "steps": info["steps"]})
        chosen = selection["chosen"]
        print(f"{run_dir.name}: {selection['metric']} on {selection['scenes']} val scenes "
              f"{', '.join(f'{w} {m[SELECT_METRIC]:.3f}' for w, m in selection['candidates'].items())}: "
              f"the {chosen} weights", flush=True)
    else:
        chosen = mode
    if chosen not in candidates:
        raise AblationError(f"{run_dir.name}: the run has no {chosen} weights (only {', '.join(candidates)})")
    final = run_dir / "final.ckpt"
    if candidates[chosen] != final:  # final.ckpt: the weights evaluated on test (latency and analysis read it)
        _install(candidates[chosen], final)
    t0 = time.time()
    ev = evaluate_checkpoint(final, cfg["data"]["test"], args.test_limit, device)
    info["eval_s"] = round(time.time() - t0, 1)
    res = {
        "variant": name,
        "seed": seed,
        "metrics": clean(ev["models"]["fimp"]),
        "constant_velocity": clean(ev["models"]["constant_velocity"]),
        "num_scenes": ev["num_scenes"],
        "params": info.pop("params"),
        "train": info,
        # which weights the metrics are of: saved (the EMA average with one) / raw, and the val selection
        "weights": {"evaluated": chosen, "mode": mode, "ema_decay": budget.get("ema_decay"), "selection": selection},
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
    if getattr(args, "weights", None):
        cmd += ["--weights", args.weights]
    cmd += ["--select-scenes", str(getattr(args, "select_scenes", None) or SELECT_SCENES)]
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
    commit = (snap / "COMMIT").read_text().strip() if (snap / "COMMIT").is_file() else "unknown"
    missing = missing_fimp_api(src)
    if missing:
        # the driver itself is not pinned: it must not call fimp code newer than the pin, and finding
        # out after a job's training (an ImportError at its end) costs the whole job
        raise AblationError(
            f"the fimp code pinned at {snap} (commit {commit}) lacks {', '.join(missing)}, which this driver "
            f"uses; run the driver of that commit (git worktree add DIR {commit.split()[0]}; python "
            f"DIR/benchmarks/ablations.py ...) to go on with the pinned runs, or delete {Paths(out).runs} to "
            "start over with the current code, or pass --no-pin")
    if any(m == "fimp" or m.startswith("fimp.") for m in sys.modules):
        raise AblationError("fimp was imported before the pinned code could be put on sys.path")
    sys.path.insert(0, str(src))
    return commit


def _defined_names(path: Path) -> set[str] | None:
    """Top-level names a module file defines or imports, also inside top-level ``if`` / ``try`` blocks
    (None: it star-imports or has a module ``__getattr__``, so anything may be there)."""
    import ast

    names: set[str] = set()
    todo = list(ast.parse(path.read_text()).body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            if node.name == "__getattr__":
                return None
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            for alias in node.names:
                if alias.name == "*":
                    return None
                names.add(alias.asname or alias.name.split(".")[0])
        elif isinstance(node, (ast.If, ast.Try)):
            todo += node.body + node.orelse + getattr(node, "finalbody", [])
            for handler in getattr(node, "handlers", []):
                todo += handler.body
    return names


def driver_fimp_imports() -> dict[str, set[str]]:
    """``{module: names}`` of every ``from fimp.X import ...`` in this driver package's own source."""
    import ast

    wanted: dict[str, set[str]] = {}
    for path in sorted(Path(__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.split(".")[0] == "fimp":
                wanted.setdefault(node.module, set()).update(a.name for a in node.names)
    return wanted


def missing_fimp_api(src: Path) -> list[str]:
    """What the driver imports from fimp that the fimp source under ``src`` does not define, sorted.

    Read from the files (no import), so it can check a pinned copy from inside a process that
    already runs another fimp.
    """
    missing = []
    for module, names in sorted(driver_fimp_imports().items()):
        base = src.joinpath(*module.split("."))
        path = base / "__init__.py" if (base / "__init__.py").is_file() else base.with_suffix(".py")
        if not path.is_file():
            missing.append(module)
            continue
        defined = _defined_names(path)
        if defined is not None:
            missing += [f"{module}.{n}" for n in sorted(names - defined)]
    return missing
