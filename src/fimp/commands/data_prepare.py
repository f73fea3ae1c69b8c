"""``fimp data prepare`` (raw Argoverse 1/2 -> scene cache) and ``fimp data inspect``."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def register(dsub: argparse._SubParsersAction) -> None:
    """Add ``prepare`` and ``inspect`` to the ``fimp data`` sub-parser."""
    p = dsub.add_parser(
        "prepare",
        help="turn a released Argoverse 1/2 split into a prepared scene cache (parallel, resumable)",
        description=(
            "Read a released Argoverse split and write the fimp scene cache (manifest.json, shard-*.npz, "
            "summary.json). Rerunning the same command resumes an interrupted run. Unreadable files are "
            "skipped and listed in summary.json unless --strict."
        ),
    )
    p.add_argument("--dataset", required=True, choices=("av1", "av2"), help="av1 (CSV + map XML) or av2 (parquet + JSON)")
    p.add_argument("--root", required=True, help="dataset root holding the split folders (or the split folder)")
    p.add_argument("--split", required=True, help="train, val or test (AV1 test is read from test_obs/)")
    p.add_argument("--out", required=True, help="output cache folder")
    p.add_argument("--limit", type=int, default=None, help="prepare only the first N files of the sorted split")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: number of CPUs)")
    p.add_argument("--strict", action="store_true", help="stop at the first unreadable file instead of skipping it")
    p.add_argument("--shard-size", type=int, default=256, help="scenes per shard (keep it when resuming; default 256)")
    p.add_argument("--map-dir", default=None, help="AV1 map_files folder (default: found under --root or its parents)")
    p.add_argument(
        "--centerline",
        choices=("json", "midpoint"),
        default="json",
        help="AV2 lane centerline: the map JSON's (default, as QCNet) or av2's 10-point boundary midpoints",
    )
    p.add_argument(
        "--reader",
        choices=("fast", "av2"),
        default="fast",
        help="AV2 reader: direct pyarrow/json (default, faster) or the av2 package's official loaders (same scenes)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_prepare)

    q = dsub.add_parser(
        "inspect",
        help="summarise a raw Argoverse folder or a prepared cache",
        description="Scenes, agents and lane segments per scene, roles, object types, horizons and skipped files.",
    )
    q.add_argument("path", help="a prepared cache (manifest.json), an AV1 folder/CSV or an AV2 folder/parquet")
    q.add_argument("--json", dest="json_out", default=None, help="also write the summary as JSON to this file ('-' = stdout)")
    q.add_argument("--limit", type=int, default=None, help="look at the first N scenes/files only")
    q.add_argument("--map-dir", default=None, help="AV1 map_files folder (raw AV1 folders only)")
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
        map_dir=args.map_dir,
        centerline=args.centerline,
        progress=not args.no_progress,
        reader=args.reader,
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

    try:
        summary = inspect_path(args.path, limit=args.limit, map_dir=args.map_dir, progress=sys.stderr.isatty())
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
