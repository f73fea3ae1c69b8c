"""Command line of the ablation benchmark (``python benchmarks/ablations.py --help``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from .common import DEFAULT_CONFIG, DEFAULT_DATA, DEFAULT_DOCS, DEFAULT_OUT, AblationError, Paths, atomic_json, clean
from .evaluation import (
    analyse,
    cached,
    draw_figures,
    eval_constant_velocity,
    existing_figures,
    extra_hit_rates,
    latency_ms_b1,
    test_scene_sizes,
)
from .jobs import (
    SELECT_SCENES,
    base_config,
    budget_key,
    data_info,
    machine,
    make_budget,
    pending_jobs,
    pin_code,
    run_job,
    run_pool,
    val_split,
)
from .report import aggregate, change_text, headline, render_markdown, write_docs
from .variants import VARIANTS, variant_model_config, variant_names

__all__ = ["WEIGHTS", "parse_args", "finish", "main"]

#: --weights: fimp.pretrained.WEIGHT_CHOICES (saved, raw) plus the val selection between them
#: (spelled out here: the options are parsed before the pinned fimp can be imported)
WEIGHTS = ("saved", "raw", "select")

DESCRIPTION = """Reproduce the paper's ablations (Tables I-III) on the embedded SUMO benchmark.

    python benchmarks/ablations.py --tables core --seeds 5            # ~90 min on 2 CPU cores (600 steps)
    python benchmarks/ablations.py --tables all --seeds 3 --workers 4 # every row of Tables I-III
    python benchmarks/ablations.py --tables all --seeds 5 --budget-steps 20000 --accelerator gpu --workers 4 --gpus 2
    python benchmarks/ablations.py --data data/sim-dense --set optim.lr=1e-3 --budget-steps 3000 --out OUT2
    python benchmarks/ablations.py --data data/sim-dense --set trainer.ema_decay=0.999 --out OUT3  # raw or EMA, chosen on val
    python benchmarks/ablations.py --tables all --seeds 5 --only-report  # rebuild ablations.json + docs/results.md"""


def _has_data(data: Path) -> bool:
    return all((Path(data) / split / "manifest.json").is_file() for split in ("train", "test"))


def _first(seeds: list[int], ok: Any) -> int | None:
    return next((s for s in seeds if ok(s)), None)


def finish(names: list[str], seeds: list[int], args: argparse.Namespace, analysis_on: bool = True,
           trained_now: bool = False) -> dict:
    """Latency, analysis, figures, ablations.json and docs/results.md from what has finished.

    Everything computed from checkpoints or the data is cached (see :mod:`.evaluation`); without
    them (``--only-report`` in a fresh checkout: runs and data are not in git) the cached values,
    the existing figures and the previous ablations.json's data summary, fingerprint and machine
    are used, so the report is rebuilt from the result files alone.
    """
    paths = Paths(Path(args.out))
    previous = json.loads(paths.summary.read_text()) if paths.summary.is_file() else {}
    have_data = _has_data(args.data)
    base = base_config(Path(args.config), Path(args.data), args.set)
    recorded = previous.get("budget")
    data_sha = None
    if not have_data:
        if not recorded:
            raise AblationError(f"{args.data} is not a finished scene cache and {paths.summary} records no budget "
                                "to rebuild the report from")
        data_sha = recorded.get("data_sha") or "-"
        print(f"{args.data} not found: report from the result files (data fingerprint {recorded.get('data_sha')} "
              f"of {paths.summary})")
    budget = make_budget(args, base, data_sha)
    if args.only_report and recorded and budget_key(recorded) != budget_key(budget):
        # a report of the results in OUT: the budget they were made with, whatever the defaults are now
        print(f"--only-report: the budget recorded in {paths.summary} ({budget_key(recorded)}) instead of "
              f"the one of these options ({budget_key(budget)})")
        budget = recorded
    bkey = budget_key(budget)
    test = Path(base["data"]["test"])
    cv = cached(paths.jobs / "constant_velocity.json", {"data": budget["data"], "test_limit": args.test_limit},
                (lambda: eval_constant_velocity(test, args.test_limit)) if have_data else None)

    def ckpt_ok(name: str) -> Any:
        return lambda s: paths.checkpoint(name, s).is_file()

    def result_ok(name: str) -> Any:
        return lambda s: paths.result(name, s).is_file()

    latency: dict[str, float] = {}
    for name in names:
        if not VARIANTS[name].trained:
            continue
        seed0 = _first(seeds, lambda s, n=name: result_ok(n)(s) and ckpt_ok(n)(s))
        seed0 = seed0 if seed0 is not None else _first(seeds, result_ok(name))
        if seed0 is None:
            continue
        ck = paths.checkpoint(name, seed0)
        value = cached(paths.jobs / f"latency-{name}.json", {"budget": bkey, "seed": seed0},
                       (lambda ck=ck: latency_ms_b1(ck, test)) if have_data and ck.is_file() else None)
        if value is not None:
            latency[name] = value
    mach = machine() if trained_now or not previous.get("machine") else previous["machine"]
    summary = aggregate(names, seeds, paths, budget, cv, latency, mach, previous)
    summary["data"] = data_info(Path(args.data))
    if len(summary["data"]) == 1 and previous.get("data"):  # no summary.json here: keep what the runs recorded
        summary["data"] = {**previous["data"], "path": str(args.data)}
    k = int(variant_model_config("fimp", base["model"])["top_k"])
    sizes = cached(paths.jobs / "data-test.json", {"data_sha": budget.get("data_sha"), "test_limit": args.test_limit, "k": k},
                   (lambda: test_scene_sizes(test, k, args.test_limit)) if have_data else None)
    if sizes is not None:  # how many test scenes make top-k choose (issue: dense benchmark data)
        summary["data"].update(test_agents_median=sizes["p50"], test_agents_mean=sizes["mean"],
                               test_share_more_than_k_plus_1=sizes["share_scenes_with_more_than_k_plus_1"], test_k=k)
    commit = paths.runs / "_code" / "COMMIT"
    summary["code"] = commit.read_text().strip() if commit.is_file() else previous.get("code", "installed fimp (not pinned)")
    analysis, figures = None, []
    if analysis_on and "fimp" in summary["variants"]:
        def checkpoint_seed(name: str) -> int | None:
            s = _first(seeds, ckpt_ok(name))
            return s if s is not None else _first(seeds, result_ok(name))

        s0 = checkpoint_seed("fimp")
        sb = checkpoint_seed("no_future_interaction")
        before = paths.checkpoint("no_future_interaction", sb) if sb is not None else None

        def can(ck: Path) -> bool:
            return have_data and ck.is_file() and (before is None or before.is_file())

        for key, name, file in (("analysis", "fimp", "analysis.json"), ("analysis_aux", "fimp_aux", "analysis-aux.json")):
            s = s0 if name == "fimp" else checkpoint_seed(name)
            if name not in summary["variants"] or s is None:
                continue
            ck = paths.checkpoint(name, s)
            value = cached(paths.jobs / file, {"budget": bkey, "seed": s, "before": str(before) if before else None},
                           (lambda ck=ck: analyse(ck, before, test, limit=args.test_limit)) if can(ck) else None)
            if value is None:
                print(f"no {file} for {name} seed {s} and no checkpoint to compute it: left out of the report", file=sys.stderr)
                continue
            summary[key] = value
        analysis = summary.get("analysis")
        if analysis and before is not None and analysis.get("most_changed"):
            fig_dir = Path(args.docs).parent / "figures"
            ck = paths.checkpoint("fimp", s0)
            if can(ck):
                figures = draw_figures(ck, before, test, analysis["most_changed"], fig_dir)
            else:
                figures = existing_figures(fig_dir, len(analysis["most_changed"]))
        found = sorted({s for s in seeds for n in ("fimp", "fimp_aux") if paths.checkpoint(n, s).is_file()})
        if not found:  # no checkpoints here: the seeds the cached value was made from
            found = sorted({s for s in seeds for n in ("fimp", "fimp_aux") if paths.result(n, s).is_file()})
        complete = all(paths.checkpoint(n, s).is_file() for s in found for n in ("fimp", "fimp_aux")
                       if paths.result(n, s).is_file())
        extra = cached(paths.jobs / "analysis-extra.json", {"budget": bkey, "seeds": found},
                       (lambda: extra_hit_rates(paths, test, found)) if args.extra_hit_rates and have_data and complete else None)
        if extra is not None:
            summary["analysis_extra"] = extra
    summary["headline"] = headline(summary)
    summary["headline_aux"] = headline(summary, "fimp_aux")
    atomic_json(paths.summary, clean(summary))
    write_docs(Path(args.docs), render_markdown(summary, analysis, figures))
    return summary


def _overrides(text: str) -> str:
    if "=" not in text or not text.split("=", 1)[0].strip():
        raise argparse.ArgumentTypeError(f"{text!r} is not of the form key=value (e.g. optim.lr=1e-3)")
    return text


def seed_list(args: argparse.Namespace) -> list[int]:
    """The training seeds of this invocation: ``--first-seed`` .. ``--first-seed + --seeds - 1``."""
    return list(range(args.first_seed, args.first_seed + args.seeds))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The options (``--help``); bad combinations exit with a one-line usage error."""
    p = argparse.ArgumentParser(prog="benchmarks/ablations.py", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tables", default="core", choices=("core", "all"), help="core: constant velocity, no future interaction, nearest 10, full FIMP, FIMP + auxiliary affinity loss; all: every row of Tables I-III (+ the auxiliary-loss row)")
    p.add_argument("--seeds", type=int, default=2, help="training seeds per variant (default 2): K..K+N-1 with K = --first-seed")
    p.add_argument("--first-seed", type=int, default=0, metavar="K",
                   help="first training seed (default 0): --seeds 1 --first-seed 1 adds seed 1 to a study whose seed 0 "
                        "ran elsewhere or earlier; the report covers the seeds of this range that have results")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="dataset folder with train/ and test/ (fimp data sim --preset bench)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="results folder (ablations.json and ablations/)")
    p.add_argument("--docs", type=Path, default=DEFAULT_DOCS, help="markdown report to (re)write")
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="training recipe shared by every variant")
    p.add_argument("--set", action="append", type=_overrides, default=[], metavar="KEY=VALUE",
                   help="recipe override for every variant, as `fimp train key=value` (e.g. --set optim.lr=1e-3 "
                        "--set optim.warmup_steps=100); repeatable; recorded in the budget, so results of another "
                        "recipe are never mixed in")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--budget-steps", type=int, default=600, help="optimiser steps per variant (default 600, about 10 min for full FIMP with 2 jobs on an idle 2-core machine)")
    g.add_argument("--budget-minutes", type=float, default=None, help="wall-clock minutes per variant instead")
    p.add_argument("--workers", type=int, default=2, help="training processes side by side (1 thread each)")
    p.add_argument("--accelerator", default="cpu", choices=("cpu", "gpu"),
                   help="where each job trains and evaluates (gpu: one CUDA device per job, see --gpus)")
    p.add_argument("--gpus", type=int, default=1, help="with --accelerator gpu: jobs are spread round-robin over this many GPUs")
    p.add_argument("--only", type=lambda t: [x.strip() for x in t.split(",") if x.strip()], default=None,
                   metavar="V1,V2", help="train only these variants (e.g. an extra seed of the headline pair); "
                   "the report still covers every finished variant of --tables")
    p.add_argument("--only-report", action="store_true",
                   help="train nothing; rebuild the JSON and the report (works from the result files alone)")
    p.add_argument("--extra-hit-rates", action="store_true",
                   help="also the top-k hit rates of every FIMP seed and of an untrained FIMP (analysis-extra.json)")
    p.add_argument("--no-analysis", action="store_true", help="skip the top-k analysis and the figures")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--test-limit", type=int, default=None, help="evaluate only the first N test scenes (quick checks)")
    p.add_argument("--weights", choices=WEIGHTS, default=None,
                   help="which final weights are evaluated on test (as `fimp pretrained export --weights`): saved (the "
                        "checkpoint's, i.e. the EMA average with trainer.ema_decay), raw (the optimiser's own, beside "
                        "the average; needs trainer.ema_decay) or select (the default with trainer.ema_decay: both "
                        "evaluated on the first --select-scenes val scenes, the one with the lower focal "
                        "brier-minFDE_6 is evaluated on test); without an EMA the saved weights are the only ones")
    p.add_argument("--select-scenes", type=int, default=SELECT_SCENES, metavar="N",
                   help="--weights select: choose on the first N scenes of the data's val split (default 1000)")
    p.add_argument("--no-pin", action="store_true", help="use the installed fimp instead of snapshotting src/fimp")
    p.add_argument("--job", nargs=2, metavar=("VARIANT", "SEED"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.budget_minutes is not None and args.budget_minutes <= 0:
        p.error("--budget-minutes must be > 0")
    if args.budget_steps is not None and args.budget_steps < 1:
        p.error("--budget-steps must be >= 1")
    if args.seeds < 1 or args.workers < 1 or args.gpus < 1:
        p.error("--seeds, --workers and --gpus must be >= 1")
    if args.first_seed < 0:
        p.error("--first-seed must be >= 0")
    if args.select_scenes < 1:
        p.error("--select-scenes must be >= 1")
    if args.accelerator == "gpu" and not args.only_report:
        import torch

        if not torch.cuda.is_available():
            p.error("--accelerator gpu: torch sees no CUDA device on this machine (install a CUDA build of torch, or use --accelerator cpu)")
    return args


def main(argv: list[str] | None = None) -> int:
    """The benchmark: pin the code, run the pending jobs, rebuild ablations.json and the report."""
    args = parse_args(argv)
    try:
        # a report-only run trains nothing, so it pins nothing (it reads a pin a training run made)
        code = pin_code(args.out, create=not args.job and not args.no_pin and not args.only_report)
        if code:
            print(f"fimp code pinned at {Paths(args.out).runs / '_code'}: {code.splitlines()[0]}", flush=True)
        if not args.only_report and not _has_data(args.data):
            raise AblationError(f"{args.data} is not a finished scene cache (train/ and test/ with manifest.json); "
                                f"generate the benchmark first: fimp data sim --preset bench --out {args.data}")
        budget = None
        if not args.only_report:  # a bad --weights fails here, before any job starts
            budget = make_budget(args, base_config(args.config, args.data, args.set))
            val = val_split(args.data)
            if budget["weights"] == "select" and not (val / "manifest.json").is_file():
                raise AblationError(f"--weights select (the default with trainer.ema_decay) chooses on the val split, "
                                    f"but {val} is not a finished scene cache; pass --weights saved or --weights raw")
        if args.job:
            name, seed = args.job[0], int(args.job[1])
            if name not in VARIANTS or not VARIANTS[name].trained:
                raise AblationError(f"unknown trained variant {name!r}")
            res = run_job(name, seed, args)
            print(json.dumps({"variant": name, "seed": seed, "minFDE_6": res["metrics"]["minFDE_6"],
                              "train": res["train"]["wall_s"]}), flush=True)
            return 0
        names = variant_names(args.tables)
        seeds = seed_list(args)
        paths = Paths(args.out)
        run_names = names
        if args.only:
            unknown = sorted(set(args.only) - set(names))
            if unknown:
                raise AblationError(f"--only: {', '.join(unknown)} not in --tables {args.tables} ({', '.join(names)})")
            run_names = [n for n in names if n in args.only]
        jobs: list[tuple[str, int]] = []
        if budget is not None:
            jobs = pending_jobs(run_names, seeds, paths, budget)
            print(f"{len(jobs)} job(s) to run: {', '.join(f'{n}/s{s}' for n, s in jobs) or 'none'}; budget {budget}", flush=True)
        failed = run_pool(jobs, args, paths.jobs / "logs") if jobs else []
        summary = finish(names, seeds, args, analysis_on=not args.no_analysis, trained_now=bool(jobs))
        for key in ("headline", "headline_aux"):
            h = summary.get(key)
            if h:
                print(f"{key} ({h['variant']} vs no_future_interaction): minFDE_6 {change_text(h['minFDE_6']['reduction'])}, "
                      f"overlap rate {change_text(h['overlap_rate']['reduction'])}, goal {'met' if h['goal_met'] else 'not met'}")
        print(f"wrote {paths.summary} and {args.docs}")
        for f in failed:
            print(f"failed: {f}", file=sys.stderr)
        return 1 if failed else 0
    except AblationError as e:
        print(f"ablations: {e}", file=sys.stderr)
        return 2
