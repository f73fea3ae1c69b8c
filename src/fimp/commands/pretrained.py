"""``fimp pretrained``: list the shipped checkpoints, show a model card entry, add one (maintainers)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pretrained",
        help="shipped checkpoints (list / show / add / export)",
        description=(
            "Shipped checkpoints, usable by name wherever --ckpt is accepted (fimp eval --ckpt ethucy-eth ...). "
            "`list` shows the available ones, `show NAME` the registry entry (data, command, steps, CPU-hours, "
            "metrics), `add NAME --ckpt FILE --meta JSON [--weights raw]` exports a training checkpoint into the registry, "
            "`export --ckpt FILE --out FILE [--weights raw]` writes the same inference file without registering it "
            "(for maintainers; FIMP_PRETRAINED_DIR selects another registry folder)."
        ),
    )
    ps = p.add_subparsers(dest="action", metavar="ACTION")
    pl = ps.add_parser("list", help="available shipped models")
    pl.add_argument("--json", type=Path, metavar="PATH", help="write {name: entry} of the available models here")
    pl.set_defaults(func=run_list)
    pw = ps.add_parser("show", help="the registry entry of one model")
    pw.add_argument("name")
    pw.set_defaults(func=run_show)
    pa = ps.add_parser("add", help="export a training checkpoint into the registry")
    pa.add_argument("name")
    pa.add_argument("--ckpt", required=True, type=Path, help="training checkpoint (best.ckpt / last.ckpt)")
    pa.add_argument("--meta", type=Path, help="JSON file with the entry's metadata (data, command, steps, cpu_hours, machine, metrics)")
    pa.add_argument("--weights", choices=("saved", "raw"), default="saved",
                    help="saved: the checkpoint's state_dict (the moving average when trained with trainer.ema_decay); "
                         "raw: the optimiser's own weights of that step (EMA-trained checkpoints only)")
    pa.set_defaults(func=run_add)
    pe = ps.add_parser("export", help="write the inference part of a training checkpoint to a file (no registry entry)")
    pe.add_argument("--ckpt", required=True, type=Path, help="training checkpoint (best.ckpt / last.ckpt)")
    pe.add_argument("--out", required=True, type=Path, help="file to write (usable as --ckpt everywhere)")
    pe.add_argument("--weights", choices=("saved", "raw"), default="saved", help="as for `add`")
    pe.set_defaults(func=run_export)
    p.set_defaults(func=run_list, json=None)


def run_list(args: argparse.Namespace) -> int:
    from fimp import pretrained
    from fimp.cli import UserError

    try:
        names = pretrained.available()
        entries = {n: pretrained.info(n) for n in names}
    except pretrained.PretrainedError as e:
        raise UserError(str(e)) from None
    if not names:
        print(f"no shipped models in {pretrained.registry_dir()} (known names: {', '.join(pretrained.KNOWN_NAMES)})")
    for n in names:
        e = entries[n]
        print(f"{n:14s} {e.get('size_bytes', 0) / 1e6:5.1f} MB  {e.get('description', '')}")
    missing = [n for n in pretrained.KNOWN_NAMES if n not in names]
    if names and missing:
        print(f"not shipped yet: {', '.join(missing)}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(entries, indent=2) + "\n")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from fimp import pretrained
    from fimp.cli import UserError

    try:
        print(json.dumps(pretrained.info(args.name), indent=2))
    except pretrained.PretrainedError as e:
        raise UserError(str(e)) from None
    return 0


def run_add(args: argparse.Namespace) -> int:
    from fimp import pretrained
    from fimp.cli import UserError
    from fimp.predict import CheckpointError

    meta = {}
    if args.meta is not None:
        try:
            meta = json.loads(args.meta.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise UserError(f"--meta {args.meta}: {e}") from None
        if not isinstance(meta, dict):
            raise UserError(f"--meta {args.meta} must hold a JSON object")
    try:
        entry = pretrained.register(args.name, args.ckpt, meta, weights=args.weights)
    except (pretrained.PretrainedError, CheckpointError) as e:
        raise UserError(str(e)) from None
    print(f"{args.name}: {entry['file']} ({entry['size_bytes'] / 1e6:.2f} MB) in {pretrained.registry_dir()}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from fimp import pretrained
    from fimp.cli import UserError
    from fimp.predict import CheckpointError

    try:
        dst = pretrained.export_checkpoint(args.ckpt, args.out, weights=args.weights)
    except (pretrained.PretrainedError, CheckpointError) as e:
        raise UserError(str(e)) from None
    print(f"{dst} ({dst.stat().st_size / 1e6:.2f} MB, {args.weights} weights)")
    return 0
