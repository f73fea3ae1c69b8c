"""``fimp submit``: Argoverse leaderboard files (AV1 h5, AV2 parquet)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fimp.commands._checks import add_map_prior_argument, check_output_file, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "submit",
        help="write an Argoverse 1 / 2 submission file",
        description=(
            "Predict every scene of a (test) cache and write a leaderboard file: av1-h5 (argoverse-api "
            "generate_forecasting_h5 layout, 6 forecasts per sequence sorted by probability) or av2-parquet "
            "(av2 ChallengeSubmission)."
        ),
    )
    p.add_argument("--ckpt", required=True, type=Path, help="checkpoint file or shipped model name (fimp pretrained list)")
    p.add_argument("--data", required=True, type=Path, help="cache folder (prepared with `fimp data prepare`)")
    p.add_argument("--format", required=True, choices=["av1-h5", "av2-parquet"], help="submission format")
    p.add_argument("--out", required=True, type=Path, help="output file (.h5 or .parquet)")
    p.add_argument("--tracks", choices=["focal", "scored"], default="focal",
                   help="av2-parquet: focal track only (single-agent challenge, default) or every scored track (multi-world)")
    p.add_argument("--limit", type=positive_int, help="only the first N scenes (for trying it out)")
    p.add_argument("--batch-size", type=positive_int, default=32, help="scenes per forward pass (default 32)")
    p.add_argument("--device", default="cpu", help="torch device")
    add_map_prior_argument(p)
    p.add_argument("--json", type=Path, metavar="PATH", help="write a summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fimp.cli import UserError
    from fimp.commands.eval import load_predictor
    from fimp.data.cache import CacheError
    from fimp.submit import SubmitError, submit

    check_output_file(args.out, "--out")
    check_output_file(args.json, "--json")
    predictor = load_predictor(args.ckpt, args.device, map_prior=args.map_prior)
    try:
        summary = submit(predictor, args.data, args.format, args.out, batch_size=args.batch_size,
                         tracks=args.tracks, limit=args.limit)
    except (SubmitError, CacheError, ValueError) as e:
        raise UserError(str(e)) from None
    print(f"fimp submit: {summary['num_scenes']} scenes -> {args.out} ({args.format})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0
