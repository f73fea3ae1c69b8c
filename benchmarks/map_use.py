"""How a trained FIMP uses the map (the "map is used weakly" question of the trained-models issue).

    python benchmarks/map_use.py                                   # sim-av1 on 320 val scenes
    python benchmarks/map_use.py --ckpt path/to/last.ckpt --name map_use_run --scenes 320

Measures on a validation split (never the test split: the numbers choose the next recipe):

* **lane sets**: lane segments per scene, segment lengths, how many segments each predicted agent
  gets in its history region (``lane_radius``), future region (``future_lane_radius``) and their
  union (the key set K of both attentions);
* **lane attributes**: share of segments that are intersection / traffic-controlled / turning /
  of each lane type, and whether the lanes a turning focal agent really drives on carry a turn;
* **frames**: the lane coordinates the model sees (agent frame, :func:`fimp.analysis.mapuse.
  gather_lanes`) against the agent's own ground-truth future in the same frame (distance to the
  nearest gathered lane, angle of the nearest segment against the heading), and the same
  distance computed in the scene frame by the offroad metric: they must agree;
* **lane attention** (forward hooks, the model's outputs are unchanged): per module, layer and
  head, the entropy of the softmax over the agent's lanes, the effective number of lanes
  (exp entropy), top-1 / top-10 mass, and the mass on the lane groups of
  :mod:`fimp.analysis.mapuse` (near, own lane, the ground-truth path, behind; for the future
  attention also the lanes along each mode's own prediction) against their uniform share
  (``lift`` = mass / share; 1 = no preference), for the trained weights and for an untrained
  network of the same config (what attention does without learning);
* **lane embedding**: how much the Eq. 7 embedding of a segment changes with its direction, its
  attributes and its distance, by distance from the agent (:func:`fimp.analysis.mapuse.
  embedding_sensitivity`; cosine similarity, 1 = indistinguishable), trained and untrained;
* **turn approach**: for turning focal agents, how far ahead (and how soon) their true path first
  touches a turn-marked lane piece (:func:`fimp.analysis.mapuse.turn_lane_approach`);
* **inference ablations**: no lanes, only the lanes of the history region for the future attention
  too, only lanes within 20 m, all lane attributes constant: focal minFDE_6 / minFDE_1, offroad
  rate, turning minFDE_6, against the unmodified model and constant velocity on the same scenes.

Writes ``OUT/<name>.json`` and ``OUT/<name>.md``. One torch thread. ``--from-json`` takes the
scene measurements from an earlier run's JSON (same checkpoint) and recomputes only the cheap
embedding probe and turn approach, so the report can be re-rendered without another half-hour pass.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

if str(Path(__file__).resolve().parent) not in sys.path:  # the shared helpers of benchmarks/ablation
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation.common import atomic_json, clean  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT / "data" / "sim-bench" / "val"
DEFAULT_OUT = ROOT / "benchmarks" / "results"

#: inference ablations: name -> (history region, future region, batch transform); "keep" = unchanged
ABLATIONS = ("full", "no_lanes", "history_region_only", "within_20m", "constant_attributes")


def _metrics(batch, loc, prob, accs) -> None:
    accs[0].update_batch(batch, loc, prob)
    accs[1].update_batch(batch, loc, prob)


def _summary(accs) -> dict[str, float]:
    a, p = accs[0].compute(), accs[1].compute()
    keys_a = ("minFDE_6", "minFDE_1", "minADE_6", "brierFDE_6", "all_minFDE_6", "world_minFDE_6")
    keys_p = ("offroad_rate", "gt_offroad_rate", "turning_minFDE_6", "turning_minFDE_1", "num_turning")
    return {**{k: a[k] for k in keys_a}, **{k: p[k] for k in keys_p}}


def run(ckpt: str, data: Path, scenes: int, batch_size: int, ablations: bool, untrained: bool) -> dict[str, Any]:
    from fimp.analysis.mapuse import (
        AttentionAccumulator,
        LaneAttentionRecorder,
        attention_summary,
        constant_lane_attributes,
        gather_lanes,
        lane_groups,
        lane_regions,
        mode_path_groups,
        quantiles,
        segment_distance,
        strip_lanes,
    )
    from fimp.baselines import constant_velocity
    from fimp.checkpoint import build_model
    from fimp.data.loader import SceneDataset, make_loader
    from fimp.data.scene import TurnDirection
    from fimp.metrics import (
        TURN_THRESHOLD_DEG,
        MetricAccumulator,
        ProtocolMetricAccumulator,
        distance_to_segments,
        heading_change,
    )
    from fimp.predict import Predictor

    if "test" in Path(data).parts[-1:]:
        raise SystemExit(f"map_use: {data} looks like a test split; measure on validation data (--data .../val)")
    pred = Predictor.from_pretrained(ckpt) if not Path(ckpt).exists() else Predictor.from_checkpoint(ckpt)
    model = pred.model
    cfg = model.cfg
    torch.manual_seed(0)
    fresh = build_model(cfg.to_dict()).eval() if untrained else None
    ds = SceneDataset(data, limit=scenes)
    loader = make_loader(ds, batch_size, shuffle=False, num_workers=0)

    lanes_per_scene: list[int] = []
    seg_len: list[np.ndarray] = []
    attr_rows: list[np.ndarray] = []
    k_hist: list[np.ndarray] = []
    k_fut: list[np.ndarray] = []
    k_union: list[np.ndarray] = []
    k_padded: list[int] = []
    near_dist: list[np.ndarray] = []
    near_angle: list[np.ndarray] = []
    fut_dist_agent: list[np.ndarray] = []
    fut_dist_scene: list[np.ndarray] = []
    turn_on_path: list[bool] = []
    straight_on_path_turn: list[bool] = []
    att = {"trained": AttentionAccumulator(), "untrained": AttentionAccumulator()}
    variants = ABLATIONS if ablations else ("full",)
    accs = {v: (MetricAccumulator(ks=(1, 6)), ProtocolMetricAccumulator(ks=(1, 6))) for v in (*variants, "constant_velocity")}
    n_scenes = 0
    t0 = time.perf_counter()
    with torch.no_grad():
        for batch in loader:
            n_scenes += batch.num_scenes
            lm = batch.lane_mask
            lanes_per_scene += lm.sum(1).tolist()
            seg = (batch.lane_end - batch.lane_start).norm(dim=-1)
            seg_len.append(seg[lm].numpy())
            attr_rows.append(batch.lane_attr[lm].numpy())
            g = gather_lanes(model.lanes, batch)
            if g is None:
                continue
            am = batch.agent_mask
            pm = batch.predict_mask[am]
            k_padded.append(int(g.index.shape[1]))
            k_hist.append(g.history[pm].sum(-1).numpy())
            k_fut.append(g.future[pm].sum(-1).numpy())
            k_union.append(g.valid[pm].sum(-1).numpy())
            fut, fmask = batch.fut[am], batch.fut_mask[am]
            groups = lane_groups(g, fut, fmask)
            # frames: the agent's own position and future against the lanes it is given
            origin = g.start.new_zeros(g.start.shape[0], 1, 2)
            d0 = segment_distance(origin, g.start, g.vec)[:, 0].masked_fill(~g.valid, math.inf)
            nearest = d0.argmin(-1)
            rows = torch.arange(d0.shape[0])
            vec_n = g.vec[rows, nearest]
            ang = torch.rad2deg(torch.atan2(vec_n[:, 1], vec_n[:, 0]).abs())
            moving = pm & (batch.hist_disp[am][:, -1].norm(dim=-1) > 0.5)  # > 5 m/s at 10 Hz
            near_dist.append(d0.min(-1).values[pm].numpy())
            near_angle.append(ang[moving].numpy())
            dfa = segment_distance(fut, g.start, g.vec).masked_fill(~g.valid[:, None], math.inf).min(-1).values
            fut_dist_agent.append(dfa[fmask].numpy())
            fut_scene = batch.agent_to_scene(batch.fut)  # [B, N, T, 2]
            dfs = distance_to_segments(fut_scene.reshape(batch.num_scenes, -1, 2), batch.lane_start,
                                       batch.lane_end, lm).reshape(fut_scene.shape[:3])
            fut_dist_scene.append(dfs[batch.fut_mask.numpy() & am.numpy()[..., None]])
            # do the lanes a focal agent drives on say that it turns?
            hc = heading_change(batch.fut, batch.fut_mask)  # [B, N]
            focal_rows = torch.zeros_like(am)
            focal_rows[torch.arange(batch.num_scenes), batch.focal_index] = True
            focal_rows = focal_rows[am]
            hc_a = torch.from_numpy(hc)[am]
            turns = g.attr[..., 2] != int(TurnDirection.NONE)
            path_turn = (groups["on_path"] & turns).any(-1)
            thr = math.radians(TURN_THRESHOLD_DEG)
            for r in torch.nonzero(focal_rows).flatten().tolist():
                if not math.isfinite(float(hc_a[r])):
                    continue
                if float(hc_a[r]) > thr:
                    turn_on_path.append(bool(path_turn[r]))
                elif float(hc_a[r]) < math.radians(5.0):
                    straight_on_path_turn.append(bool(path_turn[r]))
            # attention of the trained and the untrained network
            for tag, net in (("trained", model), ("untrained", fresh)):
                if net is None:
                    continue
                with LaneAttentionRecorder(net) as rec:
                    out = net(batch)
                if tag == "trained":
                    _metrics(batch, out.loc, out.prob, accs["full"])
                mode_groups = {"on_mode_path": mode_path_groups(g, out.loc[am])}
                for name, w in rec.records.items():
                    mask = rec.masks[name]
                    mine = g.history if name.startswith("history") else g.future
                    if mask.shape != mine.shape or not bool((mask == mine).all()):
                        raise SystemExit(f"map_use: the model's {name} key mask differs from gather_lanes' (batch "
                                         f"{batch.scene_id[:2]}...): the analysis would misread the lanes")
                    gr = dict(groups)
                    if name.startswith("future"):
                        gr.update(mode_groups)
                    att[tag].add(f"{name}/all", attention_summary(w, mask, gr, rows=pm))
                    att[tag].add(f"{name}/focal", attention_summary(w, mask, gr, rows=pm & focal_rows))
            _metrics(batch, *constant_velocity(batch), accs["constant_velocity"])
            if ablations:
                out = model(strip_lanes(batch))
                _metrics(batch, out.loc, out.prob, accs["no_lanes"])
                with lane_regions(model, future=(cfg.lane_radius, 0.0)):
                    out = model(batch)
                _metrics(batch, out.loc, out.prob, accs["history_region_only"])
                with lane_regions(model, history=(20.0, 0.0), future=(20.0, 0.0)):
                    out = model(batch)
                _metrics(batch, out.loc, out.prob, accs["within_20m"])
                out = model(constant_lane_attributes(batch))
                _metrics(batch, out.loc, out.prob, accs["constant_attributes"])
            print(f"\r{n_scenes} scenes, {time.perf_counter() - t0:.0f} s", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    attr = np.concatenate(attr_rows)
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    fda, fds = cat(fut_dist_agent), cat(fut_dist_scene)
    res: dict[str, Any] = {
        "checkpoint": ckpt, "data": str(data), "num_scenes": n_scenes, "seconds": time.perf_counter() - t0,
        "model_config": {k: getattr(cfg, k) for k in ("hidden", "heads", "lane_radius", "future_lane_radius",
                                                       "future_lane_shift", "history_lane_layers", "future_lane_layers")},
        "lane_sets": {
            "segments_per_scene": quantiles(lanes_per_scene),
            "segment_length_m": quantiles(cat(seg_len)),
            "history_region_per_agent": quantiles(cat(k_hist)),
            "future_region_per_agent": quantiles(cat(k_fut)),
            "union_per_agent": quantiles(cat(k_union)),
            "padded_keys_per_batch": quantiles(k_padded),
        },
        "attributes": {
            "share_is_intersection": float((attr[:, 0] == 1).mean()),
            "share_traffic_control": float((attr[:, 1] == 1).mean()),
            "share_turn_left": float((attr[:, 2] == int(TurnDirection.LEFT)).mean()),
            "share_turn_right": float((attr[:, 2] == int(TurnDirection.RIGHT)).mean()),
            "share_turn_any": float((attr[:, 2] != int(TurnDirection.NONE)).mean()),
            "lane_type_counts": np.bincount(attr[:, 3], minlength=5).tolist(),
            "turning_focal_with_turn_lane_on_path": float(np.mean(turn_on_path)) if turn_on_path else None,
            "straight_focal_with_turn_lane_on_path": float(np.mean(straight_on_path_turn)) if straight_on_path_turn else None,
            "num_turning_focal": len(turn_on_path), "num_straight_focal": len(straight_on_path_turn),
        },
        "frames": {
            "agent_to_nearest_lane_m": quantiles(cat(near_dist)),
            "moving_agent_nearest_segment_angle_deg": quantiles(cat(near_angle)),
            "gt_future_to_gathered_lanes_m_agent_frame": quantiles(fda[np.isfinite(fda)]),
            "gt_future_to_scene_lanes_m_scene_frame": quantiles(fds[np.isfinite(fds)]),
            "gt_future_share_beyond_2p5m_agent_frame": float((fda > 2.5).mean()) if fda.size else None,
            "gt_future_share_beyond_2p5m_scene_frame": float((fds > 2.5).mean()) if fds.size else None,
        },
        "attention": {tag: acc.means() for tag, acc in att.items() if acc.sums},
        "ablations": {v: _summary(a) for v, a in accs.items()},
    }
    return res


def approach_section(data: Path, scenes: int, batch_size: int) -> dict[str, Any]:
    """:func:`fimp.analysis.mapuse.turn_lane_approach` over the scenes (no model; a minute)."""
    from fimp.analysis.mapuse import quantiles, turn_lane_approach
    from fimp.data.loader import SceneDataset, make_loader

    rows: list[tuple[float, float, float]] = []
    for batch in make_loader(SceneDataset(data, limit=scenes), batch_size, shuffle=False, num_workers=0):
        rows += turn_lane_approach(batch)
    arr = np.asarray(rows, np.float64).reshape(-1, 3)
    return {"num_turning_focal_reaching_a_turn_lane": len(rows), "distance_m": quantiles(arr[:, 0]),
            "time_s": quantiles(arr[:, 1]), "speed_mps": quantiles(arr[:, 2])}


def embedding_section(ckpt: str) -> dict[str, Any]:
    """:func:`fimp.analysis.mapuse.embedding_sensitivity` of the trained and an untrained encoder."""
    from fimp.analysis.mapuse import embedding_sensitivity
    from fimp.checkpoint import build_model
    from fimp.predict import Predictor

    pred = Predictor.from_pretrained(ckpt) if not Path(ckpt).exists() else Predictor.from_checkpoint(ckpt)
    torch.manual_seed(0)
    fresh = build_model(pred.model.cfg.to_dict()).eval()
    return {"trained": embedding_sensitivity(pred.model.lanes), "untrained": embedding_sensitivity(fresh.lanes)}


def _f(v: Any, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{nd}f}"


def markdown(res: dict[str, Any], machine: str) -> str:
    """The report of one run (tables of the JSON's main figures)."""
    ls, at, fr = res["lane_sets"], res["attributes"], res["frames"]
    lines = [f"# Map use of `{res['checkpoint']}`", "",
             f"{res['num_scenes']} scenes of `{res['data']}`; {machine}; {res['seconds']:.0f} s.", "",
             "## Lane sets (per predicted agent unless noted)", "", "| quantity | mean | p10 | p50 | p90 |", "|---|---|---|---|---|"]
    for k, v in ls.items():
        lines.append(f"| {k} | {_f(v['mean'], 1)} | {_f(v['p10'], 1)} | {_f(v['p50'], 1)} | {_f(v['p90'], 1)} |")
    lines += ["", "## Lane attributes", "", "| quantity | value |", "|---|---|"]
    for k, v in at.items():
        lines.append(f"| {k} | {v if isinstance(v, list) else _f(v)} |")
    lines += ["", "## Frames", "", "| quantity | mean | p50 | p90 |", "|---|---|---|---|"]
    for k, v in fr.items():
        if isinstance(v, dict):
            lines.append(f"| {k} | {_f(v['mean'])} | {_f(v['p50'])} | {_f(v['p90'])} |")
        else:
            lines.append(f"| {k} | {_f(v)} | | |")
    for tag, mods in res["attention"].items():
        lines += ["", f"## Lane attention ({tag} weights)", "",
                  "Per head: normalised entropy (1 = uniform), effective number of lanes (exp entropy) against "
                  "the keys K, top-1 weight, and the lift (mass / uniform share) on each lane group.", "",
                  "| module | rows | K | norm. entropy | eff. lanes | top-1 | top-10 | lift near5 | lift own_lane | "
                  "lift on_path | lift behind | lift on_mode_path | mode TV |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, m in mods.items():
            def heads(key: str, nd: int = 2, m: dict[str, Any] = m) -> str:
                return " / ".join(_f(x, nd) for x in m[key]) if key in m else "-"
            lines.append(
                f"| {name} | {int(m['rows_x_queries'])} | {_f(m['keys_mean'], 0)} | {heads('norm_entropy')} | "
                f"{heads('eff_lanes', 0)} | {heads('top1')} | {heads('top10')} | {heads('lift_near5', 1)} | "
                f"{heads('lift_own_lane', 1)} | {heads('lift_on_path', 1)} | {heads('lift_behind', 1)} | "
                f"{heads('lift_on_mode_path', 1)} | {heads('mode_tv')} |")
    for tag, sens in res.get("embedding", {}).items():
        lines += ["", f"## Lane embedding ({tag}): cosine similarity of two segments' embeddings, by distance", "",
                  "| distance [m] | direction (along vs across) | attributes (plain vs junction left turn) | distance (r vs 1.25 r) |",
                  "|---|---|---|---|"]
        for r, v in sens.items():
            lines.append(f"| {r} | {_f(v['direction'])} | {_f(v['attributes'])} | {_f(v['distance'])} |")
    ap = res.get("turn_approach")
    if ap:
        lines += ["", "## Turning focal agents: the first turn-marked lane piece on the true path", "",
                  f"{ap['num_turning_focal_reaching_a_turn_lane']} turning focal agents (heading change > 30 deg) "
                  "whose path comes within 1 m of a turn-marked segment.", "",
                  "| quantity | p10 | p25 | p50 | p75 | p90 |", "|---|---|---|---|---|---|"]
        for k in ("distance_m", "time_s", "speed_mps"):
            q = ap[k]
            lines.append(f"| {k} | {_f(q['p10'], 1)} | {_f(q['p25'], 1)} | {_f(q['p50'], 1)} | {_f(q['p75'], 1)} | {_f(q['p90'], 1)} |")
    lines += ["", "## Inference ablations", "",
              "| variant | focal minFDE_6 | minFDE_1 | brier-minFDE_6 | all minFDE_6 | offroad (GT) | turning minFDE_6 (n) |",
              "|---|---|---|---|---|---|---|"]
    for v, m in res["ablations"].items():
        lines.append(f"| {v} | {_f(m['minFDE_6'])} | {_f(m['minFDE_1'])} | {_f(m['brierFDE_6'])} | {_f(m['all_minFDE_6'])} | "
                     f"{_f(m['offroad_rate'])} ({_f(m['gt_offroad_rate'])}) | {_f(m['turning_minFDE_6'])} ({m['num_turning']}) |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from fimp.commands.bench import machine_description
    from fimp.data.cache import atomic_write_text

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", default="sim-av1", help="shipped model name or checkpoint file")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="a validation cache (never the test split)")
    ap.add_argument("--scenes", type=int, default=320)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--no-ablations", action="store_true", help="skip the inference ablations")
    ap.add_argument("--no-untrained", action="store_true", help="skip the untrained network's attention")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--name", default="map_use", help="output file stem")
    ap.add_argument("--from-json", type=Path, help="reuse the scene measurements of an earlier run of the same checkpoint")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.from_json is not None:
        import json

        res = json.loads(args.from_json.read_text())
        if res.get("checkpoint") != args.ckpt:
            raise SystemExit(f"map_use: {args.from_json} measured {res.get('checkpoint')!r}, not --ckpt {args.ckpt!r}")
    else:
        if not args.data.exists():
            raise SystemExit(f"map_use: no cache at {args.data} (fimp data sim --out data/sim-bench --preset bench)")
        res = run(args.ckpt, args.data, args.scenes, args.batch_size, not args.no_ablations, not args.no_untrained)
    res["embedding"] = embedding_section(args.ckpt)
    res["turn_approach"] = approach_section(Path(res["data"]), int(res["num_scenes"]), args.batch_size)
    machine = res.get("machine") or f"{machine_description()}, 1 torch thread, shared with other jobs"
    res["machine"] = machine
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_json(args.out / f"{args.name}.json", clean(res))
    atomic_write_text(args.out / f"{args.name}.md", markdown(res, machine))
    print(f"wrote {args.out / args.name}.json and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
