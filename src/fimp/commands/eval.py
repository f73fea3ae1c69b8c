"""``fimp eval``: metrics of a checkpoint and of the constant-velocity baseline on a cache."""

from __future__ import annotations

import argparse
from pathlib import Path

from fimp.commands._checks import add_map_prior_argument, check_output_file, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a checkpoint against constant velocity",
        description=(
            "Evaluate a checkpoint and the constant-velocity baseline on the same scenes: focal-agent "
            "minADE/minFDE/MR/brier-minFDE at K=6 and K=1, all scored agents, world (joint) metrics and "
            "overlap rate. Prints a table; --json / --markdown write it."
        ),
    )
    p.add_argument("--ckpt", required=True, type=Path, help="checkpoint file (OUT/checkpoints/best.ckpt) or shipped model name (fimp pretrained list)")
    p.add_argument("--data", required=True, type=Path, help="cache folder with ground truth (a val or test split)")
    p.add_argument("--json", type=Path, metavar="PATH", help='write {"models": {...}, "num_scenes": n} here')
    p.add_argument("--markdown", type=Path, metavar="PATH", help="write the markdown table here")
    p.add_argument("--limit", type=positive_int, help="evaluate only the first N scenes (with --spread: N evenly spaced ones)")
    p.add_argument("--spread", action="store_true",
                   help="with --limit: take the N scenes evenly spaced over the cache instead of the first N "
                        "(a SUMO cache is stored network by network, so its first scenes are one network)")
    p.add_argument("--batch-size", type=positive_int, default=32, help="scenes per forward pass (default 32)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    add_map_prior_argument(p)
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--sampled-cv", action=argparse.BooleanOptionalAction, default=None,
                   help="also evaluate M-sample constant velocity (default: for models with more than 6 modes)")
    p.set_defaults(func=run)


def load_predictor(ckpt: Path, device: str = "cpu", backend: str = "torch", map_prior: float | None = None):
    """Predictor.from_checkpoint with errors turned into one-line UserErrors."""
    from fimp.cli import UserError
    from fimp.export import ExportError
    from fimp.predict import CheckpointError, Predictor

    try:
        return Predictor.from_checkpoint(ckpt, device=device, backend=backend, map_prior=map_prior)
    except (CheckpointError, ExportError) as e:
        raise UserError(str(e)) from None


def run(args: argparse.Namespace) -> int:
    from fimp.cli import UserError
    from fimp.data.cache import CacheError
    from fimp.evaluate import evaluate, markdown_table, write_results

    if args.spread and args.limit is None:
        raise UserError("--spread chooses which --limit scenes are evaluated; give --limit N as well")
    check_output_file(args.json, "--json")
    check_output_file(args.markdown, "--markdown")
    predictor = load_predictor(args.ckpt, args.device, map_prior=args.map_prior)
    if str(args.device).startswith("cpu"):
        from fimp._malloc import tune_glibc_malloc

        tune_glibc_malloc()  # batches of 32 scenes: keep their large activations mapped between batches
    try:
        result = evaluate(predictor, args.data, limit=args.limit, batch_size=args.batch_size,
                          num_workers=args.workers, checkpoint=str(args.ckpt), sampled_cv=args.sampled_cv,
                          spread=args.spread)
    except (CacheError, ValueError) as e:
        raise UserError(str(e)) from None
    print(markdown_table(result))
    write_results(result, args.json, args.markdown)
    if args.json:
        print(f"metrics written to {args.json}")
    return 0

