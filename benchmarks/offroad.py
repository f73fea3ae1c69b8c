"""Where and why the most probable endpoint leaves the map (the offroad breakdown of a model).

    python benchmarks/offroad.py --ckpt sim-av2 --data data/sim-bench-av2-v4/val --limit 1000 --name offroad_sim_av2

Loads the checkpoint as ``fimp eval --ckpt`` does (a file or a shipped model's name), runs it over
the first ``--limit`` scenes of a scene cache in cache order through the same loader as
``fimp eval`` (:meth:`fimp.predict.Predictor.iter_cache`; one torch thread, no gradients) and
breaks the metric's ``offroad_rate`` down by category with :mod:`fimp.analysis.offroad`: lane
distance of the offroad endpoints, between lanes / past the map edge / beyond the map, focal or
not, agent type, turning or straight, speed, overshoot or undershoot of the travelled distance,
whether another mode ends on the map, whether the nearest lane is an intersection lane; for each
bin the count, the share of all offroad agents and the offroad rate within the bin. The metric
itself (:class:`fimp.metrics.ProtocolMetricAccumulator`) runs alongside as a check: the two
offroad rates must agree.

Writes ``OUT/NAME.json`` (summary, metric check, machine, checkpoint, data, scene count) and
``OUT/NAME.md``. Run it on validation splits by convention: it is an analysis and chooses nothing,
but what it shows steers the next recipe, which the test split must not do.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import torch

if str(Path(__file__).resolve().parent) not in sys.path:  # the shared helpers of benchmarks/ablation
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation.common import write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results"


def run(ckpt: str, data: Path, limit: int, batch_size: int, progress: bool = True) -> dict[str, Any]:
    """Records of every scored agent of the first ``limit`` scenes, summarised; raises SystemExit on bad input."""
    from fimp.analysis.offroad import concat_records, offroad_records, summarise_offroad
    from fimp.data.cache import CacheError, SceneCache
    from fimp.metrics import ProtocolMetricAccumulator
    from fimp.predict import CheckpointError, Predictor

    if not Path(data).is_dir():
        raise SystemExit(f"offroad: no scene cache at {data} (a folder written by fimp data sim / fimp data prepare)")
    try:
        predictor = Predictor.from_checkpoint(ckpt)
        cache = SceneCache(data, max_shards_in_memory=1)
    except (CheckpointError, CacheError) as e:
        raise SystemExit(f"offroad: {e}") from None
    want = (predictor.num_history, predictor.num_future)
    if want[0] is not None and (cache.num_history, cache.num_future) != want:
        raise SystemExit(f"offroad: {data} has {cache.num_history} history / {cache.num_future} future steps, "
                         f"the model {ckpt} was trained for {want[0]} / {want[1]}")
    if not len(cache):
        raise SystemExit(f"offroad: {data} holds no scenes")
    dt = float(cache[0].dt)  # the Batch carries no step duration; one cache has one rate
    del cache
    records, acc, n = [], ProtocolMetricAccumulator(), 0
    t0 = time.perf_counter()
    with torch.no_grad():
        for batch, out, _ in predictor.iter_cache(data, batch_size=batch_size, limit=limit, progress=progress,
                                                  desc="offroad"):
            records.append(offroad_records(batch, out.loc, out.prob, dt=dt))
            acc.update_batch(batch, out.loc, out.prob)
            n += batch.num_scenes
    rec = concat_records(records)
    if not len(rec):
        raise SystemExit(f"offroad: no scored agent with ground truth in {data} (a test split?)")
    m = acc.compute()
    return {"checkpoint": str(ckpt), "data": str(data), "num_scenes": n, "dt": dt, "batch_size": batch_size,
            "seconds": time.perf_counter() - t0, "summary": summarise_offroad(rec),
            "metric": {"offroad_rate": m["offroad_rate"], "gt_offroad_rate": m["gt_offroad_rate"]}}


def _f(v: Any, nd: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and v != v) else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


#: category -> section title of the report
TITLES = {
    "distance": "Lane distance of the offroad endpoints [m]",
    "where": "Where the offroad endpoints lie",
    "focal": "Focal agent or other scored agent",
    "agent_type": "Agent type",
    "turning": "True future turns or goes straight",
    "speed": "Current speed [m/s]",
    "travel": "Travel of the top mode against the truth (displacement at the last true step)",
    "another_mode": "Which modes end on the map?",
    "nearest_lane": "Lane nearest to the top endpoint",
}


def markdown(res: dict[str, Any]) -> str:
    """The report: headline numbers, errors, then one table per category."""
    s = res["summary"]
    lines = [f"# Offroad breakdown of `{res['checkpoint']}`", "",
             f"{res['num_scenes']} scenes of `{res['data']}`; {res['machine']}; {res['seconds']:.0f} s.", "",
             "| quantity | value |", "|---|---|",
             f"| scored agents (scenes with lanes) | {s['num_agents']} |",
             f"| offroad agents (top endpoint > {s['thresholds']['offroad_m']:g} m from every lane) | {s['num_offroad']} |",
             f"| offroad rate | {_f(s['offroad_rate'])} |",
             f"| offroad rate of the metric (check) | {_f(res['metric']['offroad_rate'])} |",
             f"| ground-truth offroad rate | {_f(s['gt_offroad_rate'])} |",
             f"| offroad agents whose truth is offroad too | {s['offroad_with_gt_offroad']} |",
             f"| offroad agents with another mode on the map | {_f(s['another_mode_on_map_share'])} |",
             f"| mean probability of their on-map modes | {_f(s['on_map_prob_mean'])} |",
             f"| scored agents of scenes without lanes (left out) | {s['num_without_lanes']} |",
             "", "## Errors", "", "| agents | n | top-mode FDE [m] | minFDE [m] | median lane distance [m] | speed [m/s] |",
             "|---|---|---|---|---|---|"]
    for k, e in s["errors"].items():
        lines.append(f"| {k.replace('_', ' ')} | {e['agents']} | {_f(e['top_fde_mean'], 2)} | {_f(e['min_fde_mean'], 2)} | "
                     f"{_f(e['lane_dist_median'], 2)} | {_f(e['speed_mean'], 1)} |")
    for cat, bins in s["bins"].items():
        lines += ["", f"## {TITLES.get(cat, cat)}", "",
                  "| bin | agents | share of agents | offroad | share of offroad | rate in bin | GT rate in bin |",
                  "|---|---|---|---|---|---|---|"]
        for label, v in bins.items():
            lines.append(f"| {label} | {v['agents']} | {_f(v['agents_share'])} | {v['offroad']} | {_f(v['offroad_share'])} | "
                         f"{_f(v['rate'])} | {_f(v['gt_rate'])} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True, help="shipped model name or checkpoint file")
    ap.add_argument("--data", type=Path, required=True, help="a scene cache with ground truth (a validation split)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N scenes")
    ap.add_argument("--name", required=True, help="output file stem")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    args = ap.parse_args(argv)
    if args.limit is not None and args.limit < 1:
        raise SystemExit(f"offroad: --limit must be a positive number of scenes, got {args.limit}")
    torch.set_num_threads(1)
    if args.data.name == "test":
        print(f"offroad: note: {args.data} is a test split; by convention this is measured on validation data",
              file=sys.stderr)
    res = run(args.ckpt, args.data, args.limit, args.batch_size, progress=not args.no_progress)
    write_results(args.out, args.name, res, markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
