"""``fimp export``: a checkpoint -> ONNX or TorchScript file, checked against PyTorch.

The exported graph takes the batch tensors listed in docs/deploy.md (dynamic numbers of scenes,
agents and lane segments) and returns loc / scale / prob / pred_error (and topk_index). Before
the file is written, the exported model and PyTorch run on the same scenes: the real scenes of
``--check-data`` (default: the Argoverse 2 sample next to the repository for AV2-horizon models)
plus synthetic scenes at the model's horizons with 1 agent, 0 lanes and an Argoverse-sized
scene. The largest position difference is reported as ``max_abs_diff_m``; above
``--tolerance`` (default 1e-3 m) the export fails and nothing is written.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export a checkpoint to ONNX or TorchScript (checked against PyTorch)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--ckpt", required=True, type=Path, help="checkpoint")
    p.add_argument("--format", required=True, choices=("onnx", "torchscript"), help="export format")
    p.add_argument("--out", required=True, type=Path, help="output file (.onnx / .pt)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the export report (parity, inputs, outputs) as JSON")
    p.add_argument(
        "--check-data", type=Path, action="append", metavar="PATH",
        help="real scenes for the parity check: a prepared cache or an AV2 scenario folder (repeatable)",
    )  # fmt: skip
    p.add_argument("--check-limit", type=int, default=8, help="scenes per --check-data path (default 8)")
    p.add_argument("--tolerance", type=float, default=1e-3, help="largest allowed position difference in m (default 1e-3)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17, at least 14)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fimp.cli import UserError
    from fimp.commands.eval import load_predictor
    from fimp.export import ExportError, default_check_data, export_model, load_check_scenes

    if args.tolerance < 0:
        raise UserError(f"--tolerance must be >= 0, got {args.tolerance}")
    if args.check_limit < 1:
        raise UserError(f"--check-limit must be >= 1, got {args.check_limit}")
    predictor = load_predictor(args.ckpt, "cpu")
    cfg = predictor.model.cfg
    try:
        paths = args.check_data if args.check_data else default_check_data(cfg)
        scenes = load_check_scenes(paths, cfg.num_history, cfg.num_future, args.check_limit)
        report = export_model(predictor.model, args.format, args.out, scenes, tolerance_m=args.tolerance, opset=args.opset)
    except ExportError as e:
        raise UserError(str(e)) from None
    report["ckpt"] = str(args.ckpt)
    report["check_data"] = [str(p) for p in paths]
    report["real_scenes"] = len(scenes)
    print(
        f"fimp export: {args.format} -> {args.out} ({report['bytes'] / 2**20:.1f} MiB); max_abs_diff_m "
        f"{report['max_abs_diff_m']:.2e} over {report['num_scenes']} scenes ({len(scenes)} real), "
        f"max prob diff {report['max_abs_diff_prob']:.2e}"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0
