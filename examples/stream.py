"""Replay a scene through fimp.StreamingPredictor in real time and print the per-tick latency.

    # the Argoverse 2 sample scenario (50 history + 60 future steps at 10 Hz) with an AV2 model
    python examples/stream.py --scene ../shared/data/argoverse2/<id> --ckpt outputs/av2/run/checkpoints/best.ckpt
    # a SUMO scene from a prepared cache (fimp data sim ...), its 5th scene
    python examples/stream.py --scene data/sim-demo/test --index 4 --ckpt outputs/demo/run/checkpoints/best.ckpt
    # no checkpoint: an untrained model of a preset (latency only; the forecasts mean nothing)
    python examples/stream.py --scene data/sim-demo/test --preset small --backend onnxruntime

Every step of the scene (history and future: the whole recording) is delivered as one tick of
observations at the scene's rate; after each tick the predictor forecasts every tracked agent.
With ``--realtime`` the replay waits for the next tick's wall-clock time, as a live sensor would,
and counts the ticks whose update + predict took longer than one tick.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch


def load_scene(path: Path, index: int):
    from fimp.data.cache import MANIFEST, SceneCache

    if (path / MANIFEST).is_file():
        cache = SceneCache(path)
        if not 0 <= index < len(cache):
            sys.exit(f"stream.py: --index {index} is outside the cache {path} ({len(cache)} scenes)")
        return cache[index]
    if path.is_dir() and any(path.glob("scenario_*.parquet")):
        from fimp.data.argoverse2 import load_scenario

        return load_scenario(path)
    sys.exit(f"stream.py: --scene {path} is neither a prepared fimp cache nor an Argoverse 2 scenario folder")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, required=True, help="a cache folder or an AV2 scenario folder")
    ap.add_argument("--index", type=int, default=0, help="scene of the cache (default 0)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--ckpt", type=Path, help="checkpoint")
    src.add_argument("--preset", help="untrained model of this preset (latency only)")
    ap.add_argument("--backend", default="torch", choices=("torch", "torchscript", "onnxruntime"))
    ap.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    ap.add_argument("--realtime", action="store_true", help="pace the ticks at the scene's rate")
    ap.add_argument("--quiet", action="store_true", help="only the summary")
    args = ap.parse_args(argv)

    from fimp import Predictor, StreamingPredictor
    from fimp.streaming import observations_from_scene

    torch.set_num_threads(args.threads)
    scene = load_scene(args.scene, args.index)
    if args.ckpt:
        predictor = Predictor.from_checkpoint(args.ckpt, backend=args.backend)
    else:
        from fimp.model import FIMP, FIMPConfig

        cfg = FIMPConfig.preset(args.preset, num_history=scene.num_history, num_future=scene.num_future)
        predictor = Predictor(FIMP(cfg), {"model_config": cfg.to_dict()}, backend=args.backend)
    a = scene.agents
    av = str(a.track_id[a.is_av][0]) if a.is_av.any() else None
    stream = StreamingPredictor(predictor, scene, av_id=av, dt=scene.dt, source=scene.source)
    print(f"scene {scene.scene_id} ({scene.source}): {len(a)} tracks, {len(scene.lanes)} lane segments, "
          f"{scene.num_steps} ticks at {1 / scene.dt:g} Hz; model window {stream.num_history} steps, "
          f"backend {args.backend}, {args.threads} thread(s)")
    lat, cpu, late = [], [], 0
    start = time.perf_counter()
    for k in range(scene.num_steps):
        if args.realtime:
            wait = start + k * scene.dt - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        t0, c0 = time.perf_counter(), time.process_time()
        stream.update(k * scene.dt, observations_from_scene(scene, k))
        t1 = time.perf_counter()
        pred = stream.predict()
        t2 = time.perf_counter()
        ms = (t2 - t0) * 1000
        lat.append(ms)
        cpu.append((time.process_time() - c0) * 1000)
        late += ms > scene.dt * 1000
        if not args.quiet:
            n_pred = int(pred.predicted.sum())
            best = pred.probabilities.argmax(-1) if len(pred.track_id) else np.zeros(0, int)
            fde = ""
            if n_pred:
                i = int(np.flatnonzero(pred.predicted)[0])
                end = pred.trajectories[i, best[i], -1]
                fde = f"  {pred.track_id[i]} -> ({end[0]:.1f}, {end[1]:.1f})"
            print(f"t={k * scene.dt:5.1f}s  tracked {len(pred.track_id):3d}  predicted {n_pred:3d}  "
                  f"update {(t1 - t0) * 1000:6.2f} ms  predict {(t2 - t1) * 1000:7.1f} ms{fde}")
    p90 = sorted(lat)[int(0.9 * (len(lat) - 1))]
    print(f"per tick (update + predict): median {statistics.median(lat):.1f} ms, p90 {p90:.1f} ms, max {max(lat):.1f} ms; "
          f"{late} of {len(lat)} ticks over the {scene.dt * 1000:.0f} ms budget; process CPU time per tick: median "
          f"{statistics.median(cpu):.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
