"""``fimp data sim``: generate the embedded SUMO traffic dataset (train/val/test scene caches)."""

from __future__ import annotations

import argparse


def register(dsub: argparse._SubParsersAction) -> None:
    """Add ``sim`` to the ``fimp data`` sub-parser."""
    p = dsub.add_parser(
        "sim",
        help="generate interaction-rich traffic scenes with the SUMO simulator (no download needed)",
        description=(
            "Simulate random road networks with Eclipse SUMO (from the eclipse-sumo wheel) and cut Argoverse-like "
            "scenes around interacting focal agents into OUT/train, OUT/val and OUT/test (the same cache format as "
            "`fimp data prepare`), plus OUT/summary.json. Rerunning the same command resumes an interrupted run; "
            "the same --seed gives the same scenes."
        ),
    )
    p.add_argument("--out", required=True, help="output folder (train/, val/, test/ and summary.json go there)")
    p.add_argument(
        "--preset",
        choices=("demo", "bench", "bench-dense", "bench-wide", "large"),
        default="demo",
        help="demo: ~3 000 scenes in a few minutes; bench: ~20 000 (ablation benchmark); bench-dense: ~20 000 "
             "busy scenes (2-3 lane networks, more traffic, 130 m radius, at most 64 agents: most scenes hold more than 11 agents, "
             "so top-10 interaction has to choose); bench-wide: ~12 000 scenes from ~110 networks (2.4x bench's "
             "networks, fewer correlated scenes per network); large: 100 000+",
    )
    p.add_argument("--scenes", type=int, default=None, help="target number of scenes (default: the preset's)")
    p.add_argument("--workers", type=int, default=None, help="parallel simulations (default: min(2, CPUs))")
    p.add_argument("--seed", type=int, default=0, help="random seed: networks, demand and simulation (default 0)")
    p.add_argument(
        "--horizon",
        choices=("av1", "av2"),
        default="av1",
        help="av1: 20 history + 30 future steps at 10 Hz (default); av2: 50 + 60",
    )
    p.add_argument(
        "--splits",
        default="train,val,test",
        help="comma-separated splits to generate (default: all); e.g. `--splits test` simulates only the test "
             "networks, the same scenes as the test split of the whole dataset; a later run without it adds the rest",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_sim)


def run_sim(args: argparse.Namespace) -> int:
    from fimp.cli import UserError
    from fimp.data.simtraffic import SimError, generate
    from fimp.data.simtraffic.pipeline import default_workers

    workers = args.workers if args.workers is not None else default_workers()
    try:
        s = generate(
            args.out,
            preset=args.preset,
            scenes=args.scenes,
            workers=workers,
            seed=args.seed,
            horizon=args.horizon,
            progress=not args.no_progress,
            splits=[x.strip() for x in args.splits.split(",") if x.strip()],
        )
    except SimError as e:
        raise UserError(str(e)) from None
    sc, t = s["scenes"], s["generation_time_s"]
    print(
        f"{sc['total']} scenes (train {sc['train']}, val {sc['val']}, test {sc['test']}) in {args.out}; "
        f"{s['shards']['written']}/{s['shards']['planned']} networks, {len(s['shards']['skipped'])} skipped; "
        f"{t['last_run_wall']:.1f} s (dataset total {t['wall']:.1f} s); {s['disk_mb']:.1f} MB; agents/scene median {s['agents_per_scene']['p50']:.0f}, "
        f"lanes/scene median {s['lanes_per_scene']['p50']:.0f}; summary: {args.out}/summary.json"
    )
    return 0
