"""``fimp viz``: plot a scene with its predictions (PNG or animated GIF)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fimp.commands._checks import (
    add_map_prior_argument,
    check_output_file,
    positive_float,
    positive_int,
    safe_file_name,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "viz",
        help="plot a scene and its predictions",
        description=(
            "Plot lanes (intersection and traffic-controlled lanes marked), every agent's history, the "
            "ground-truth future, the predicted modes of the focal and other predicted agents with their "
            "probabilities, and optionally FIMP's top-k future interaction partners of one mode and zone."
        ),
    )
    p.add_argument("--ckpt", type=Path, help="checkpoint file or shipped model name (fimp pretrained list); without it only the scene is drawn")
    p.add_argument("--data", required=True, type=Path, help="cache folder")
    p.add_argument("--scene", help="scene id (default: the first scene of the cache)")
    p.add_argument("--out", type=Path, help="PNG file to write (default: <scene>.png in the current folder, the id "
                   "reduced to letters, digits, '.', '_' and '-')")
    p.add_argument("--gif", type=Path, help="write an animated GIF instead (over future steps, or zones with --interactions)")
    p.add_argument("--interactions", action="store_true", help="draw the top-k future interaction pairs")
    p.add_argument("--mode", type=int, default=0, help="mode m whose interaction pairs are drawn (default 0)")
    p.add_argument("--zone", type=int, default=0, help="zone z whose interaction pairs are drawn (default 0)")
    p.add_argument("--every", type=positive_int, default=1, help="GIF over steps: one frame every N future steps (default 1)")
    p.add_argument("--fps", type=positive_int, default=5, help="GIF frames per second (default 5)")
    p.add_argument("--radius", type=positive_float, default=60.0, help="half-width of the view in metres (default 60)")
    p.add_argument("--device", default="cpu", help="torch device")
    add_map_prior_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fimp.cli import UserError
    from fimp.data.cache import CacheError, SceneCache
    from fimp.viz import save_scene_gif, save_scene_png

    try:
        cache = SceneCache(args.data)
        scene = cache.find(args.scene) if args.scene else cache[0]
    except (CacheError, IndexError) as e:
        raise UserError(str(e)) from None
    except KeyError as e:
        raise UserError(str(e.args[0])) from None
    # the default name comes from the data (the parquet's scenario_id): never a path of its own
    out = args.gif if args.gif else (args.out or Path(safe_file_name(scene.scene_id, ".png")))
    check_output_file(out, "--gif" if args.gif else "--out")
    prediction = output = None
    if args.ckpt is not None:
        from fimp.commands.eval import load_predictor
        from fimp.data.features import collate, scene_to_features

        predictor = load_predictor(args.ckpt, args.device, map_prior=args.map_prior)
        try:
            predictor.check_scene(scene)
        except ValueError as e:
            raise UserError(str(e)) from None
        output, preds = predictor.predict_batch(collate([scene_to_features(scene)]))
        prediction = preds[0]
        if args.interactions:
            topk = getattr(output, "topk_index", None)
            if topk is None:
                raise UserError("--interactions: this model has no future interaction selection (topk_index is None)")
            _, m, z = topk.shape[:3]
            if not 0 <= args.mode < m or not 0 <= args.zone < z:
                raise UserError(f"--mode must be in 0..{m - 1} and --zone in 0..{z - 1}")
    elif args.interactions:
        raise UserError("--interactions needs --ckpt")
    kw = dict(interactions=args.interactions, mode=args.mode, zone=args.zone, radius=args.radius)
    if args.gif:
        over = "zones" if args.interactions else "steps"
        if over == "zones":  # the frames walk through the zones of the chosen mode
            kw = {k: v for k, v in kw.items() if k not in ("interactions", "zone")}
        path = save_scene_gif(args.gif, scene, prediction, output, over=over, fps=args.fps, every=args.every, **kw)
    else:
        path = save_scene_png(out, scene, prediction, output, **kw)
    print(f"fimp viz: scene {scene.scene_id} -> {path}")
    return 0
