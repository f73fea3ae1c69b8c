"""What the report needs beyond the job results, computed from finished checkpoints: the
constant-velocity baseline, latency at batch 1, the top-k / comparison analysis
(:mod:`fimp.analysis`) and the before/after figures. Each value is cached in a JSON file keyed
by what it depends on, so ``--only-report`` rebuilds the report without checkpoints or data.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .common import AblationError, Paths, atomic_json, clean

__all__ = ["cached", "test_scene_sizes", "eval_constant_velocity", "latency_ms_b1", "analyse", "extra_hit_rates", "draw_figures"]


def _same_key(stored: Any, key: dict) -> bool:
    """Cache keys agree; a checkpoint path (``before``) is compared by its run folder name, so a
    cache made in another checkout of the repository stays valid, and a budget by its
    :func:`~.jobs.budget_key`."""
    if not isinstance(stored, dict) or set(stored) != set(key):
        return False
    from .jobs import budget_key

    for k, v in key.items():
        s = stored[k]
        if k == "before" and isinstance(s, str) and isinstance(v, str):
            s, v = _run_name(s), _run_name(v)
        if k == "budget" and isinstance(s, dict) and isinstance(v, dict):  # keys added later read as None
            s, v = budget_key(s), budget_key(v)
        if s != v:
            return False
    return True


def _run_name(path_or_name: str) -> str:
    p = Path(path_or_name)
    return p.parent.name if p.suffix == ".ckpt" else p.name


def cached(path: Path, key: dict, make: Callable[[], Any] | None) -> Any:
    """The value cached in ``path`` under ``key``, else ``make()`` (cached under ``key``); None
    when nothing is cached and ``make`` is None (its inputs, e.g. checkpoints, are absent)."""
    if path.is_file():
        d = json.loads(path.read_text())
        if _same_key(d.get("key"), key):
            return d["value"]
    if make is None:
        return None
    value = clean(make())
    atomic_json(path, {"key": key, "value": value})
    return value


def eval_constant_velocity(test: Path, limit: int | None = None) -> dict:
    """The constant-velocity baseline on the test split (same metrics as fimp eval)."""
    from fimp.baselines import constant_velocity
    from fimp.data.loader import SceneDataset, make_loader
    from fimp.metrics import MetricAccumulator

    acc = MetricAccumulator()
    for batch in make_loader(SceneDataset(test, limit=limit), 32):
        cv, prob = constant_velocity(batch)
        acc.update_batch(batch, cv, prob)  # the path fimp eval feeds its models through
    return clean(acc.compute())


def test_scene_sizes(test: Path, k: int, limit: int | None = None) -> dict:
    """Agents per test scene (as they enter the model) and the share of scenes with more than
    k + 1 of them (:func:`fimp.analysis.scene_size_stats`)."""
    from fimp.analysis import batch_scene_sizes
    from fimp.data.loader import SceneDataset, make_loader

    return batch_scene_sizes(make_loader(SceneDataset(test, limit=limit), 64), k)


def latency_ms_b1(ckpt: Path, test: Path, scenes: int = 30, repeats: int = 3) -> float:
    """Median wall time (ms) of one forward pass of one test scene, one thread, no grad."""
    import torch

    from fimp.data.cache import SceneCache
    from fimp.data.features import collate, scene_to_features
    from fimp.predict import Predictor

    torch.set_num_threads(1)
    p = Predictor.from_checkpoint(ckpt)
    cache = SceneCache(test)
    step = max(1, len(cache) // scenes)
    batches = [collate([scene_to_features(cache[i])]) for i in range(0, len(cache), step)][:scenes]
    times = []
    with torch.no_grad():
        p.model(batches[0])  # warm-up
        for b in batches:
            for _ in range(repeats):
                t0 = time.perf_counter()
                p.model(b)
                times.append(time.perf_counter() - t0)
    times.sort()
    return round(1000.0 * times[len(times) // 2], 2)


def analyse(ckpt_fimp: Path, ckpt_before: Path | None, test: Path, figures: int = 3, limit: int | None = None) -> dict:
    """Top-k hit rates of a FIMP checkpoint and, with ``ckpt_before`` (no future interaction), the
    scene comparison of the two (:func:`fimp.analysis.analyse_models`); a JSON-able dict."""
    import torch

    from fimp.analysis import AnalysisError, analyse_models
    from fimp.data.loader import SceneDataset, make_loader
    from fimp.predict import Predictor

    torch.set_num_threads(1)
    pf = Predictor.from_checkpoint(ckpt_fimp)
    pb = Predictor.from_checkpoint(ckpt_before) if ckpt_before else None
    k = int(pf.meta["model_config"]["top_k"])
    try:
        res = analyse_models(pf.model, pb.model if pb else None, make_loader(SceneDataset(test, limit=limit), 16), k, figures)
    except AnalysisError as e:
        raise AblationError(f"{ckpt_fimp}: {e}") from None
    return {"checkpoint": str(ckpt_fimp), **res}


def extra_hit_rates(paths: Paths, test: Path, seeds: list[int], limit: int = 1000,
                    names: tuple[str, ...] = ("fimp", "fimp_aux")) -> dict:
    """Top-k hit rates (definitions of :mod:`fimp.analysis.topk`) of every trained seed of the
    affinity variants ``names`` and of an untrained FIMP of the same config (torch seed 0): does
    training (with or without the auxiliary affinity loss) make the affinity pick the agents that
    are near in the future more often than at initialisation?"""
    import torch

    from fimp.analysis import hit_rates_of_models
    from fimp.data.loader import SceneDataset, make_loader
    from fimp.model import FIMP, FIMPConfig
    from fimp.predict import Predictor

    torch.set_num_threads(1)
    models: dict[str, Any] = {}
    cfg = None
    for name in names:
        for s in seeds:
            if paths.checkpoint(name, s).is_file():
                p = Predictor.from_checkpoint(paths.checkpoint(name, s))
                models[f"{name}_seed{s}_trained"] = p.model
                if name == "fimp" or cfg is None:
                    cfg = {**p.meta["model_config"], "affinity_aux_weight": 0.0}
    if cfg is None:
        return {}
    torch.manual_seed(0)
    models["fimp_untrained_init_seed0"] = FIMP(FIMPConfig.from_dict(cfg)).eval()
    k = int(cfg["top_k"])
    out: dict[str, Any] = {"note": f"first {limit} test scenes, k = {k}, definitions of analysis.json; "
                                   f"trained seeds {', '.join(map(str, seeds))}"}
    out.update(hit_rates_of_models(models, make_loader(SceneDataset(test, limit=limit), 16), k))
    return out


def draw_figures(ckpt_fimp: Path, ckpt_before: Path, test: Path, scenes: list[dict], fig_dir: Path) -> list[str]:
    """Before/after PNGs (fimp.viz.plot_scene) of the given scenes; returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from fimp.data.cache import SceneCache
    from fimp.data.features import collate, scene_to_features
    from fimp.predict import Predictor
    from fimp.viz import plot_scene

    torch.set_num_threads(1)
    pf, pb = Predictor.from_checkpoint(ckpt_fimp), Predictor.from_checkpoint(ckpt_before)
    cache = SceneCache(test)
    fig_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for n, info in enumerate(scenes):
        scene = cache.find(info["scene_id"])
        batch = collate([scene_to_features(scene)])
        ob, [before] = pb.predict_batch(batch)
        of, [after] = pf.predict_batch(batch)
        mode = int(after.probabilities[after.focal_index].argmax())
        zone = int(of.topk_index.shape[2]) - 1
        fig, axes = plt.subplots(1, 2, figsize=(14, 7), dpi=74)
        plot_scene(scene, before, ob, ax=axes[0], radius=40.0,
                   title=f"before: no future interaction - focal minFDE6 {info['before_minFDE_6']:.2f} m"
                         f"{', overlap' if info['before_overlap'] else ''}")
        plot_scene(scene, after, of, interactions=True, mode=mode, zone=zone, ax=axes[1], radius=40.0,
                   title=f"after: full FIMP - focal minFDE6 {info['fimp_minFDE_6']:.2f} m"
                         f"{', overlap' if info['fimp_overlap'] else ''}")
        fig.suptitle(f"scene {scene.scene_id}: predicted endpoints moved by {info['change_m']:.1f} m "
                     "(Chamfer, mean over predicted agents)", fontsize=11)
        fig.tight_layout(rect=(0, 0, 1, 0.95))
        name = f"ablation-scene-{n + 1}.png"
        fig.savefig(fig_dir / name)
        plt.close(fig)
        names.append(name)
    return names


def existing_figures(fig_dir: Path, count: int) -> list[str]:
    """The figure names a previous run drew (all ``count`` of them, else none)."""
    names = [f"ablation-scene-{n + 1}.png" for n in range(count)]
    return names if all((fig_dir / n).is_file() for n in names) else []
