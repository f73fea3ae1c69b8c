"""Would int8 weights make a faster CPU backend? ONNX Runtime dynamic quantisation, measured.

    python benchmarks/quantize.py                       # paper preset 30 / 400 + sim-av1 on sim scenes
    python benchmarks/quantize.py --data DIR --scenes 50

Two measurements, one thread, batch 1, process CPU time per forward (median):

* speed: the paper preset (C = 128, random weights) on the synthetic 30-agent / 400-lane scene of
  the latency targets: torch (fast path), ONNX Runtime fp32, ONNX Runtime with int8 weights
  (``onnxruntime.quantization.quantize_dynamic``, QInt8: every MatMul / Gemm weight quantised,
  activations quantised on the fly);
* accuracy: the shipped ``sim-av1`` on real SUMO scenes of ``--data`` (a version-4 sim test
  cache by default, if present): the same three timings, the largest change of any predicted
  position (m) per scene and the share of agents whose most probable mode stays the same.

Writes ``benchmarks/results/quantize.{json,md}``. Nothing here is chosen on test data: the
numbers decide only whether fimp offers an int8 backend.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def _cpu_ms(fn, batch, runs: int) -> float:
    """Median process CPU ms of ``fn(batch)`` after one untimed call."""
    fn(batch)
    out = []
    for _ in range(runs):
        c0 = time.process_time()
        fn(batch)
        out.append((time.process_time() - c0) * 1000.0)
    return float(np.median(out))


def _backends(model, tmp: Path):
    """(torch, ONNX Runtime fp32, ONNX Runtime int8) callables of one model."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from fimp.export import DEFAULT_OPSET, OnnxRuntimeModel, _trace

    fp32, int8 = tmp / "fp32.onnx", tmp / "int8.onnx"
    fp32.write_bytes(_trace(model, "onnx", DEFAULT_OPSET))
    quantize_dynamic(str(fp32), str(int8), weight_type=QuantType.QInt8)
    sizes = {"fp32_mb": fp32.stat().st_size / 1e6, "int8_mb": int8.stat().st_size / 1e6}
    return model, OnnxRuntimeModel(fp32, model.cfg, 1), OnnxRuntimeModel(int8, model.cfg, 1), sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=15, help="timed calls per backend on the synthetic scene")
    ap.add_argument("--ckpt", default="sim-av1", help="trained model for the accuracy part (name or path)")
    ap.add_argument("--data", default="data/sim-bench-v4/test", help="scene cache for the accuracy part")
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import onnxruntime

    from fimp.commands.bench import machine_description
    from fimp.data.cache import SceneCache
    from fimp.data.features import collate, scene_to_features
    from fimp.data.synthetic import make_synthetic_scene
    from fimp.model import FIMP, FIMPConfig
    from fimp.predict import Predictor

    res: dict = {"machine": machine_description(), "torch": torch.__version__, "onnxruntime": onnxruntime.__version__}
    with tempfile.TemporaryDirectory() as d, torch.no_grad():
        cfg = FIMPConfig.preset("paper")
        torch.manual_seed(0)
        model = FIMP(cfg, fast_path=True).eval().set_fold_cache(True)
        scene = make_synthetic_scene(num_agents=30, num_lanes=400, num_history=cfg.num_history,
                                     num_future=cfg.num_future, seed=0)
        batch = collate([scene_to_features(scene)])
        tm, f32, i8, sizes = _backends(model, Path(d))
        res["synthetic_paper_30x400"] = {
            "cpu_ms": {name: _cpu_ms(fn, batch, args.runs) for name, fn in (("torch", tm), ("ort_fp32", f32), ("ort_int8", i8))},
            "max_abs_dloc_m_int8": float((i8(batch).loc - tm(batch).loc).abs().max()), **sizes,
        }
        print(json.dumps(res["synthetic_paper_30x400"]), flush=True)
        data = Path(args.data)
        if not (data / "manifest.json").exists():
            print(f"quantize: no scene cache at {data}; the accuracy part is skipped")
        else:
            sub = Path(d) / "trained"
            sub.mkdir()
            trained = Predictor.from_checkpoint(args.ckpt).model.eval()
            tm, f32, i8, sizes = _backends(trained, sub)
            cache = SceneCache(data)
            cpu = {"torch": [], "ort_fp32": [], "ort_int8": []}
            dloc, agree = [], []
            for i in range(min(args.scenes, len(cache))):
                b = collate([scene_to_features(cache[i])])
                for name, fn in (("torch", tm), ("ort_fp32", f32), ("ort_int8", i8)):
                    cpu[name].append(_cpu_ms(fn, b, 1))
                ref, q = tm(b), i8(b)
                am = b.agent_mask
                dloc.append(float((q.loc - ref.loc).abs()[am].max()))
                agree.append(float((q.prob.argmax(-1) == ref.prob.argmax(-1))[am].float().mean()))
            res["trained"] = {
                "ckpt": args.ckpt, "data": str(data), "scenes": len(dloc),
                "cpu_ms_median": {k: float(np.median(v)) for k, v in cpu.items()},
                "max_abs_dloc_m_int8": {"median": float(np.median(dloc)), "max": float(np.max(dloc))},
                "top_mode_agreement_int8": float(np.mean(agree)), **sizes,
            }
            print(json.dumps(res["trained"]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "quantize.json").write_text(json.dumps(res, indent=2) + "\n")
    s = res["synthetic_paper_30x400"]
    lines = [
        "# int8 weights (ONNX Runtime dynamic quantisation): speed and accuracy",
        "",
        f"`python benchmarks/quantize.py` on {res['machine']} (torch {res['torch']}, onnxruntime {res['onnxruntime']});",
        "1 thread, batch 1, median process CPU ms per forward.",
        "",
        "| scenes | model | torch | ORT fp32 | ORT int8 | int8 vs torch | max abs change of a position (int8) | top mode unchanged |",
        "|---|---|---|---|---|---|---|---|",
        f"| synthetic 30 agents / 400 lanes | paper preset, random weights | {s['cpu_ms']['torch']:.1f} | "
        f"{s['cpu_ms']['ort_fp32']:.1f} | {s['cpu_ms']['ort_int8']:.1f} | {s['cpu_ms']['ort_int8'] / s['cpu_ms']['torch']:.2f}x | "
        f"{s['max_abs_dloc_m_int8']:.2f} m | - |",
    ]
    if "trained" in res:
        t = res["trained"]
        c = t["cpu_ms_median"]
        lines.append(
            f"| {t['scenes']} scenes of `{t['data']}` | `{t['ckpt']}` (trained) | {c['torch']:.1f} | {c['ort_fp32']:.1f} | "
            f"{c['ort_int8']:.1f} | {c['ort_int8'] / c['torch']:.2f}x | median {t['max_abs_dloc_m_int8']['median']:.2f} m, "
            f"max {t['max_abs_dloc_m_int8']['max']:.2f} m per scene | {t['top_mode_agreement_int8']:.1%} of agents |"
        )
    (args.out / "quantize.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
