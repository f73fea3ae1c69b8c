"""``fimp data prepare`` (raw data of any source in :mod:`fimp.data.sources` -> scene cache) and ``fimp data inspect``."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from fimp.commands._checks import check_output_file, positive_int
from fimp.data import sources


def _dataset_help() -> str:
    return "; ".join(f"{n}: {sources.get(n).description}" for n in sources.names())


def _add_source_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("source options (each applies to the sources named in its help)")
    for name, (o, owners) in sources.all_options().items():
        kw = {"choices": o.choices} if o.choices else {}
        g.add_argument(o.flag, dest=f"src_{name}", type=o.type, default=None, metavar=None if o.choices else name.upper(),
                       help=f"[{', '.join(owners)}] {o.help}" + (f" (default {o.default})" if o.default is not None else ""), **kw)


def _source_options(args: argparse.Namespace) -> dict:
    """The source options given on the command line (the source refuses those it does not take)."""
    return {k.removeprefix("src_"): v for k, v in vars(args).items() if k.startswith("src_") and v is not None}


def register(dsub: argparse._SubParsersAction) -> None:
    """Add ``prepare`` and ``inspect`` to the ``fimp data`` sub-parser."""
    p = dsub.add_parser(
        "prepare",
        help="turn a raw dataset split (Argoverse 1/2, ETH/UCY, any trajectory table) into a scene cache",
        description=(
            "Read one split of a raw dataset and write the fimp scene cache (manifest.json, shard-*.npz, "
            "summary.json). Rerunning the same command resumes an interrupted run. Unreadable files are "
            "skipped and listed in summary.json unless --strict."
        ),
    )
    p.add_argument("--dataset", required=True, choices=sources.names(), help=_dataset_help())
    p.add_argument("--root", required=True, help="dataset root holding the split folders (or the split folder; a file for table)")
    p.add_argument("--split", required=True, help="train, val or test (AV1 test is read from test_obs/)")
    p.add_argument("--out", required=True, help="output cache folder")
    p.add_argument("--limit", type=positive_int, default=None, help="prepare only the first N files of the sorted split")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: number of CPUs)")
    p.add_argument("--strict", action="store_true", help="stop at the first unreadable file instead of skipping it")
    p.add_argument("--shard-size", type=int, default=256, help="files per shard (keep it when resuming; default 256)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a cache of another source or other settings in --out (default: refuse)",
    )
    _add_source_options(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_prepare)

    q = dsub.add_parser(
        "inspect",
        help="summarise raw input (any source) or a prepared cache",
        description="Scenes, agents and lane segments per scene, roles, object types, horizons and skipped files.",
    )
    q.add_argument("path", help="a prepared cache (manifest.json) or raw input: AV1 folder/CSV, AV2 folder/parquet, ETH/UCY folder/txt, a table with --dataset table")
    q.add_argument("--json", dest="json_out", default=None, help="also write the summary as JSON to this file ('-' = stdout)")
    q.add_argument("--limit", type=positive_int, default=None, help="look at the first N scenes/files only")
    q.add_argument("--dataset", default=None, choices=sources.names(), help="read raw inputs as this source (default: detect)")
    _add_source_options(q)
    q.set_defaults(func=run_inspect)


def run_prepare(args: argparse.Namespace) -> int:
    from fimp.cli import UserError
    from fimp.data.prepare import PrepareError, PrepareOptions, format_summary, prepare

    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    opts = PrepareOptions(
        dataset=args.dataset,
        root=args.root,
        split=args.split,
        out=args.out,
        limit=args.limit,
        workers=workers,
        strict=args.strict,
        shard_size=args.shard_size,
        progress=not args.no_progress,
        options=_source_options(args),
        overwrite=args.overwrite,
    )
    try:
        summary = prepare(opts)
    except PrepareError as e:
        raise UserError(str(e)) from None
    print(format_summary(summary))
    run = summary["this_run"]
    if run["files"]:
        print(f"  this run: {run['files']} files in {run['seconds']:.1f} s ({run['scenes_per_s']} scenes/s)")
    print(f"  cache: {Path(opts.out).resolve()} (summary.json lists skipped files)")
    return 0


def run_inspect(args: argparse.Namespace) -> int:
    from fimp.cli import UserError
    from fimp.data.prepare import PrepareError, format_summary, inspect_path

    check_output_file(args.json_out, "--json")  # before the work; creates a missing folder
    try:
        summary = inspect_path(args.path, limit=args.limit, progress=sys.stderr.isatty(), dataset=args.dataset,
                               options=_source_options(args))
    except PrepareError as e:
        raise UserError(str(e)) from None
    text = json.dumps(summary, indent=2)
    if args.json_out == "-":
        print(text)
        return 0
    print(format_summary(summary))
    if args.json_out:
        Path(args.json_out).write_text(text + "\n")
    return 0
