"""``make demo`` / ``python -m fimp.demo``: the whole of fimp on one 2-core CPU in about 10 minutes.

1. generate the embedded SUMO dataset (``fimp data sim --preset demo``) into ``data/sim-demo``
   unless it is already there;
2. train the small config (``configs/fimp-sim-small.yaml``) on CPU for a bounded time
   (Lightning ``max_time``; a finished run is reused, an interrupted one resumed);
3. evaluate FIMP and the constant-velocity baseline on the test split, and the shipped
   checkpoint ``sim-av1`` (trained for much longer, see docs/pretrained.md) on the same scenes
   (``models.fimp_pretrained`` in the JSON);
4. write ``outputs/demo/metrics.json`` (the ``fimp eval --json`` layout), ``metrics.md`` and a
   few prediction plots ``outputs/demo/*.png`` (drawn with the shipped checkpoint when there is
   one), and print where they are.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _config_path() -> Path:
    for root in (Path.cwd(), REPO):
        p = root / "configs" / "fimp-sim-small.yaml"
        if p.is_file():
            return p
    raise SystemExit("fimp demo: configs/fimp-sim-small.yaml not found (run the demo from the fimp repository)")


def auto_threads() -> int:
    """CPU threads for the demo: the cores that are idle right now (at least 1).

    On a shared machine, more torch threads than idle cores makes every step several times
    slower (OpenMP threads wait for each other), so the demo does not ask for busy cores.
    """
    import os

    cpus = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:  # not available on this platform
        return cpus
    return max(1, min(cpus, int(cpus - load + 0.5)))


def ensure_data(data: Path, workers: int) -> None:
    """Generate the demo dataset unless its three splits exist."""
    if all((data / s / "manifest.json").is_file() for s in ("train", "val", "test")):
        print(f"[1/4] dataset: using {data}")
        return
    from fimp.data.simtraffic import SimError, generate

    print(f"[1/4] dataset: generating the SUMO demo dataset into {data} (about a minute) ...", flush=True)
    try:
        generate(data, preset="demo", workers=workers, seed=0)
    except SimError as e:
        raise SystemExit(f"fimp demo: dataset generation failed: {e}") from None


def pick_scenes(predictor, test: Path, n: int = 3, pool: int = 64) -> list[str]:
    """Scenes worth looking at: the largest constant-velocity endpoint errors of the focal agent."""
    import torch

    from fimp.baselines import constant_velocity

    scores: list[tuple[float, str]] = []
    for batch, _, _ in predictor.iter_cache(test, batch_size=32, limit=pool, progress=False):
        cv, _ = constant_velocity(batch)
        b = torch.arange(batch.num_scenes)
        f = batch.focal_index
        err = (cv[b, f, 0, -1] - batch.fut[b, f, -1]).norm(dim=-1)
        ok = batch.fut_mask[b, f, -1]
        scores += [(float(e), sid) for e, sid, k in zip(err, batch.scene_id, ok, strict=True) if bool(k)]
    return [sid for _, sid in sorted(scores, reverse=True)[:n]]


def load_pretrained(name: str):
    """The shipped checkpoint ``name`` as a Predictor, or None (``none``, or not shipped: a note says so)."""
    if name.lower() == "none":
        return None
    from fimp import pretrained
    from fimp.predict import Predictor

    if name not in pretrained.available():
        print(f"[3/4] no shipped checkpoint {name!r} in {pretrained.registry_dir()}: evaluating the demo run only")
        return None
    return Predictor.from_pretrained(name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fimp.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/sim-demo"), help="dataset folder (generated if absent)")
    ap.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    ap.add_argument("--minutes", type=float, default=None, help="training time budget (default: the config's max_time)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: the config's trainer.threads, or the idle cores when it is null)")
    ap.add_argument("--retrain", action="store_true", help="train again even if a finished run exists")
    ap.add_argument("--plots", type=int, default=3, help="number of prediction plots")
    ap.add_argument("--pretrained", default="sim-av1",
                    help="shipped checkpoint evaluated beside the demo run and used for the plots ('none': skip)")
    args = ap.parse_args(argv)
    t0 = time.time()

    import shutil

    import torch

    from fimp.evaluate import evaluate, markdown_table, write_results
    from fimp.predict import Predictor
    from fimp.train.config import load_config
    from fimp.train.runner import fit

    ensure_data(args.data, workers=2)
    run = args.out / "run"
    overrides = [f"out={run}", f"data.train={args.data / 'train'}", f"data.val={args.data / 'val'}",
                 f"data.test={args.data / 'test'}"]
    if args.minutes is not None:
        overrides.append(f"trainer.max_time={args.minutes}")
    cfg = load_config(_config_path(), overrides)
    if args.threads is not None or not cfg["trainer"].get("threads"):
        cfg["trainer"]["threads"] = args.threads or auto_threads()
    summary_file = run / "train_summary.json"
    if args.retrain and run.exists():
        shutil.rmtree(run)
    if summary_file.is_file():
        print(f"[2/4] training: reusing the finished run in {run} (pass --retrain to train again)")
    else:
        resume = (run / "checkpoints" / "last.ckpt").is_file()
        budget = cfg["trainer"].get("max_time")
        print(f"[2/4] training: {'resuming' if resume else 'training'} the small config on CPU "
              f"({cfg['trainer']['threads']} threads) for at most {budget} minutes -> {run}", flush=True)
        fit(cfg, resume=resume)
    best = run / "checkpoints" / "best.ckpt"
    ckpt = best if best.is_file() else run / "checkpoints" / "last.ckpt"

    torch.set_num_threads(int(cfg["trainer"]["threads"]))
    print(f"[3/4] evaluating {ckpt.name} and constant velocity on {args.data / 'test'}", flush=True)
    predictor = Predictor.from_checkpoint(ckpt)
    result = evaluate(predictor, args.data / "test", checkpoint=str(ckpt))
    args.out.mkdir(parents=True, exist_ok=True)
    shipped = load_pretrained(args.pretrained)
    if shipped is not None:
        print(f"[3/4] evaluating the shipped checkpoint {args.pretrained} on the same scenes", flush=True)
        try:
            pre = evaluate(shipped, args.data / "test", checkpoint=args.pretrained)
        except ValueError as e:  # e.g. a dataset generated with other horizons than the shipped model's
            print(f"[3/4] {args.pretrained} cannot be evaluated on {args.data / 'test'}: {e}")
            shipped = None
        else:
            result["models"]["fimp_pretrained"] = pre["models"]["fimp"]
            result["pretrained"] = args.pretrained
            predictor = shipped  # the plots show the good model
    write_results(result, args.out / "metrics.json", args.out / "metrics.md")

    print("[4/4] plotting" + (f" with {args.pretrained}" if shipped is not None else ""), flush=True)
    from fimp.data.cache import SceneCache
    from fimp.data.features import collate, scene_to_features
    from fimp.viz import save_scene_png

    cache = SceneCache(args.data / "test")
    plots = []
    for k, sid in enumerate(pick_scenes(predictor, args.data / "test", n=args.plots)):
        scene = cache.find(sid)
        out, preds = predictor.predict_batch(collate([scene_to_features(scene)]))
        interactions = k == 0 and getattr(out, "topk_index", None) is not None
        path = args.out / f"scene-{sid}{'-interactions' if interactions else ''}.png"
        save_scene_png(path, scene, preds[0], out, interactions=interactions, mode=int(preds[0].focal_probabilities.argmax()),
                       zone=out.topk_index.shape[2] - 1 if interactions else 0)
        plots.append(path)

    f, c = result["models"]["fimp"], result["models"]["constant_velocity"]
    print()
    print(markdown_table(result))
    gain = 100.0 * (c["minFDE_6"] - f["minFDE_6"]) / c["minFDE_6"]
    print(f"FIMP (this demo's short run) minFDE_6 {f['minFDE_6']:.3f} m vs constant velocity {c['minFDE_6']:.3f} m "
          f"({gain:.0f}% lower); minADE_6 {f['minADE_6']:.3f} vs {c['minADE_6']:.3f}; MR_6 {f['MR_6']:.3f} vs {c['MR_6']:.3f}")
    if shipped is not None:
        g = result["models"]["fimp_pretrained"]
        print(f"shipped {args.pretrained}: minFDE_6 {g['minFDE_6']:.3f} m, minFDE_1 {g['minFDE_1']:.3f} m, "
              f"MR_6 {g['MR_6']:.3f} (same scenes)")
    print(f"metrics: {args.out / 'metrics.json'}, {args.out / 'metrics.md'}")
    print("plots:   " + ", ".join(str(p) for p in plots))
    print(f"run:     {run} (TensorBoard: tensorboard --logdir {run / 'logs'})")
    print(f"demo finished in {time.time() - t0:.0f} s")
    train = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
    (args.out / "demo_summary.json").write_text(json.dumps(
        {"wall_time_s": round(time.time() - t0, 1), "train_wall_time_s": train.get("wall_time_s"),
         "train_steps": train.get("global_step"), "threads": cfg["trainer"]["threads"], "checkpoint": str(ckpt),
         "plots": [str(p) for p in plots],
         "pretrained": args.pretrained if shipped is not None else None,
         "minFDE_6": {name: m["minFDE_6"] for name, m in result["models"].items()}}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
