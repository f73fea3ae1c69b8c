"""``fimp train``: train FIMP with PyTorch Lightning from a YAML config."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _devices(text: str):
    return int(text) if text.isdigit() else text


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a model from a YAML config",
        description=(
            "Train FIMP (PyTorch Lightning). Checkpoints: OUT/checkpoints/best.ckpt (best val minFDE_6) and "
            "last.ckpt (every trainer.checkpoint_every_n_steps steps and every epoch); logs: OUT/logs "
            "(TensorBoard + CSV). Extra arguments key=value override config entries, e.g. optim.lr=1e-3 "
            "data.batch_size=16 model.num_zones=6."
        ),
    )
    p.add_argument("--config", type=Path, help="YAML config (configs/fimp-av1.yaml, configs/fimp-sim-small.yaml, ...)")
    p.add_argument("--data", help="training cache folder (overrides data.train)")
    p.add_argument("--val-data", help="validation cache folder (overrides data.val)")
    p.add_argument("--out", help="run folder (overrides out)")
    p.add_argument("--devices", type=_devices, help="devices per node: a number or 'auto'; >1 uses DDP")
    p.add_argument("--num-nodes", type=int, help="number of nodes (DDP)")
    p.add_argument("--accelerator", choices=["auto", "cpu", "gpu", "cuda", "mps"], help="Lightning accelerator")
    p.add_argument("--precision", choices=["32", "bf16-mixed", "16-mixed", "64"], help="numeric precision")
    p.add_argument("--max-epochs", type=int, help="number of epochs (trainer.max_epochs)")
    p.add_argument("--max-time", type=float, metavar="MIN", help="stop after this many minutes (trainer.max_time)")
    p.add_argument("--batch-size", type=int, help="training batch size (data.batch_size)")
    p.add_argument("--workers", type=int, help="DataLoader worker processes (data.num_workers)")
    p.add_argument("--threads", type=int, help="torch CPU threads (trainer.threads)")
    p.add_argument("--seed", type=int, help="random seed (model init, data order, dropout)")
    p.add_argument(
        "--init", metavar="CKPT",
        help="start from the weights of CKPT (a file or a shipped name, e.g. sim-av1) with a fresh optimiser "
        "and schedule (trainer.init_weights); the model config must match",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in OUT from OUT/checkpoints/last.ckpt")
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the run summary (best val metrics) as JSON")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides (dotted keys)")
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace) -> dict:
    """Config file + flags + overrides -> resolved config (flags win over the file)."""
    from fimp.cli import UserError
    from fimp.train.config import ConfigError, load_config

    config = args.config
    if args.resume and config is None:
        out = args.out
        if out is None:
            raise UserError("--resume needs --out RUN_FOLDER (or --config naming the run's out)")
        saved = Path(out) / "config.yaml"
        if not saved.is_file():
            raise UserError(f"--resume: {saved} does not exist (is {out} a fimp run folder?)")
        config = saved
    flags = []
    mapping = {
        "data": "data.train", "val_data": "data.val", "out": "out", "devices": "trainer.devices",
        "num_nodes": "trainer.num_nodes", "accelerator": "trainer.accelerator", "precision": "trainer.precision",
        "max_epochs": "trainer.max_epochs", "max_time": "trainer.max_time", "batch_size": "data.batch_size",
        "workers": "data.num_workers", "threads": "trainer.threads", "seed": "seed",
        "init": "trainer.init_weights",
    }
    for attr, key in mapping.items():
        v = getattr(args, attr)
        if v is not None:
            flags.append(f"{key}={json.dumps(v) if not isinstance(v, str) else json.dumps(v)}")
    try:
        return load_config(config, list(args.overrides) + flags)
    except ConfigError as e:
        raise UserError(str(e)) from None


def run(args: argparse.Namespace) -> int:
    from fimp.cli import UserError

    cfg = build_config(args)
    from fimp.commands._checks import check_output_file

    check_output_file(args.json, "--json")
    check_output_file(Path(cfg["out"]) / "config.yaml", "out")
    from fimp.train.module import NonFiniteLossError
    from fimp.train.runner import TrainError, fit

    try:
        summary = fit(cfg, resume=args.resume)
    except TrainError as e:
        raise UserError(str(e)) from None
    except NonFiniteLossError as e:
        print(f"fimp train: {e}", flush=True)
        return 1
    if not summary.get("is_global_zero", True):
        return 0  # DDP: only rank 0 reports
    best = summary.get("best_val_score")
    print(
        f"fimp train: {summary['global_step']} steps, {summary['epochs_completed']} epochs in {summary['wall_time_s']:.0f} s; "
        f"best {summary.get('monitor', 'val/minFDE_6')} = {best if best is None else round(best, 4)}; checkpoints in {Path(cfg['out']) / 'checkpoints'}"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0
