"""``fimp predict``: world-frame trajectories and probabilities of every predicted agent."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fimp.commands._checks import add_map_prior_argument, check_output_file, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "predict",
        help="write predictions as parquet",
        description=(
            "Predict every scene of a cache and write one parquet row per (scene, agent, mode, future step): "
            "scene_id, track_id, mode, step (1..T after the current step), x, y (world frame), probability."
        ),
    )
    p.add_argument("--ckpt", required=True, type=Path, help="checkpoint file or shipped model name (fimp pretrained list)")
    p.add_argument("--data", required=True, type=Path, help="cache folder")
    p.add_argument("--out", required=True, type=Path, help="output .parquet file")
    p.add_argument("--limit", type=positive_int, help="only the first N scenes")
    p.add_argument("--batch-size", type=positive_int, default=32, help="scenes per forward pass (default 32)")
    p.add_argument("--device", default="cpu", help="torch device")
    add_map_prior_argument(p)
    p.add_argument(
        "--backend", default="torch", choices=("torch", "torchscript", "onnxruntime"),
        help="what runs the model: torch (default), torchscript or onnxruntime (traced at load; CPU; pip install 'fimp[export]')",
    )  # fmt: skip
    p.add_argument("--all-agents", action="store_true", help="also write rows for agents that cannot be predicted")
    p.add_argument("--json", type=Path, metavar="PATH", help="write a summary (rows, scenes, agents) as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from fimp.cli import UserError
    from fimp.commands.eval import load_predictor
    from fimp.data.cache import CacheError
    from fimp.predict import predictions_to_table

    check_output_file(args.out, "--out")
    check_output_file(args.json, "--json")
    predictor = load_predictor(args.ckpt, args.device, args.backend, map_prior=args.map_prior)
    tables, scenes, agents = [], 0, 0
    try:
        for _, _, preds in predictor.iter_cache(args.data, batch_size=args.batch_size, limit=args.limit):
            tables.append(predictions_to_table(preds, only_predicted=not args.all_agents))
            scenes += len(preds)
            agents += sum(int(p.predicted.sum()) for p in preds)
    except (CacheError, ValueError) as e:
        raise UserError(str(e)) from None
    table = pa.concat_tables(tables) if tables else predictions_to_table([])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    pq.write_table(table, tmp, compression="zstd")
    tmp.replace(args.out)
    summary = {"out": str(args.out), "rows": table.num_rows, "num_scenes": scenes, "num_predicted_agents": agents,
               "backend": args.backend}
    print(f"fimp predict: {table.num_rows} rows ({scenes} scenes, {agents} predicted agents) -> {args.out}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0
