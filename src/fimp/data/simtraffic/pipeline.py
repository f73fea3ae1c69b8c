"""Shard planning, the per-shard pipeline and the parallel, resumable :func:`generate`.

Output layout::

    OUT/
      sim-config.json           the settings the folder was generated with (a rerun must match)
      summary.json              counts, agents/lanes per scene, focal category shares, timings
      train/ val/ test/         one fimp scene cache each (manifest.json + shard-<key>.npz)
        stats-<key>.json        per-shard statistics (also marks a shard skipped for gridlock)

Every shard is one network and one simulation, seeded by ``(seed, split, index)`` alone, so
the result does not depend on the number of workers or on the order in which shards finish,
and the three splits never share a network or a simulation.
"""

from __future__ import annotations

import json
import math
import os
import resource
import shutil
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fimp.data.cache import CacheError, CacheWriter, atomic_write_text
from fimp.data.errors import PrepareError
from fimp.data.prepare.runner import OutputLock, check_writable, run_shards, sigterm_as_interrupt
from fimp.data.scene import ObjectType, Scene
from fimp.data.simtraffic.demand import build_demand
from fimp.data.simtraffic.lanes import extract_lanes
from fimp.data.simtraffic.network import build_network, random_net_spec
from fimp.data.simtraffic.presets import HORIZONS, Preset, get_preset
from fimp.data.simtraffic.simulate import DT, check_gridlock, read_tracks, run_sumo
from fimp.data.simtraffic.slicing import CATEGORIES, SliceConfig, slice_scenes
from fimp.data.simtraffic.sumo_env import GridlockError, NoScenarioError, SimError, sumo_version

__all__ = ["SPLITS", "ShardJob", "ShardResult", "plan_shards", "run_shard", "generate"]

SPLITS = ("train", "val", "test")
_SPLIT_CODE = {"train": 0, "val": 1, "test": 2}
_WORK = ".sim-work"
#: bump whenever a change makes the generator write other scenes for the same settings, so that
#: a folder written by an older version is never resumed (mixed) by a newer one
#: 3: agents selected from the history steps only (issue 12 item 9); 4: lanes also within each agent's reach
GENERATOR_VERSION = 4
#: summary.json reports the share of scenes with more than this many agents: the model's top-k
#: future interaction (k = 10) only has to choose when a scene holds more than k + 1 agents
TOPK_CHOICE_AGENTS = 11


@dataclass(frozen=True)
class ShardJob:
    split: str
    index: int
    seed: int
    preset: Preset
    num_history: int
    num_future: int
    max_scenes: int
    workroot: str

    @property
    def key(self) -> str:
        return f"{self.split}-{self.index:04d}"


@dataclass
class ShardResult:
    key: str
    split: str
    scenes: list[Scene] = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    skipped: str | None = None


def plan_shards(preset: Preset, num_history: int, num_future: int, seed: int, workroot: str | Path = "") -> list[ShardJob]:
    """The shards of a dataset: per split, enough networks for its share of ``preset.scenes``."""
    window = num_history + num_future
    windows = int(round(preset.record_s / DT)) // window
    if windows < 1:
        raise SimError(f"preset {preset.name}: {preset.record_s} s of recording is shorter than one scene ({window} steps)")
    nominal = max(1, int(0.9 * windows * preset.max_focal_per_window))
    jobs = []
    for split, share in zip(SPLITS, preset.split_shares, strict=False):
        target = max(1, int(round(preset.scenes * share)))
        n = math.ceil(target / nominal)
        cap = math.ceil(target / n)
        jobs += [ShardJob(split, i, int(seed), preset, num_history, num_future, cap, str(workroot)) for i in range(n)]
    return jobs


def run_shard(job: ShardJob) -> ShardResult:
    """Network -> demand -> SUMO -> tracks -> scenes for one shard (runs in a worker process).

    A gridlocked simulation is retried once with half the demand; a shard that still jams or
    yields no scenario comes back ``skipped`` with the reason. Temporary files are removed.
    """
    t0 = time.perf_counter()
    cpu0 = _cpu_s()
    pr = job.preset
    rng = np.random.default_rng(np.random.SeedSequence([job.seed, _SPLIT_CODE[job.split], job.index]))
    net_seed, demand_seed, sumo_seed, slice_seed = (int(x) for x in rng.integers(1, 2**31 - 1, 4))
    spec = random_net_spec(rng, net_seed, size=pr.net_size, peds_bikes_share=pr.peds_bikes_share)
    what = f"shard {job.key}"
    workdir = Path(job.workroot) / job.key
    shutil.rmtree(workdir, ignore_errors=True)
    workdir.mkdir(parents=True)
    workdir = workdir.resolve()
    times: dict[str, float] = {}
    stats: dict = {"key": job.key, "split": job.split, "network": spec.to_dict()}
    end_s = pr.warmup_s + pr.record_s
    try:
        t = time.perf_counter()
        net = build_network(spec, workdir, what=f"{what}: netgenerate")
        lanes = extract_lanes(net, pr.max_segment_length)
        times["network"] = time.perf_counter() - t
        sim_stats = None
        for scale in (1.0, 0.5):
            t = time.perf_counter()
            demand = build_demand(spec, net, lanes.passenger_lane_km, end_s, workdir,
                                  np.random.default_rng(demand_seed), demand_seed, demand_scale=scale,
                                  max_vehicles=pr.max_vehicles, density_scale=pr.density_scale)
            times["demand"] = times.get("demand", 0.0) + time.perf_counter() - t
            t = time.perf_counter()
            fcd, pfcd, sim_stats = run_sumo(net, demand, workdir, pr.warmup_s, end_s, sumo_seed, what=f"{what}: sumo")
            times["sim"] = times.get("sim", 0.0) + time.perf_counter() - t
            try:
                check_gridlock(sim_stats, demand.max_vehicles, what=what)
                break
            except GridlockError:
                if scale == 0.5:
                    raise
        stats["demand"] = {"max_vehicles": demand.max_vehicles, "max_persons": demand.max_persons,
                           "scale": scale, "passenger_lane_km": round(lanes.passenger_lane_km, 3)}
        stats["sim"] = asdict(sim_stats)
        t = time.perf_counter()
        tracks = read_tracks(fcd, pfcd, demand, pr.warmup_s, int(round(pr.record_s / DT)))
        cfg = SliceConfig(num_history=job.num_history, num_future=job.num_future, stride=job.num_history + job.num_future,
                          max_focal_per_window=pr.max_focal_per_window, max_scenes=job.max_scenes, radius=pr.radius,
                          max_agents=pr.max_agents)
        scenes, sl = slice_scenes(tracks, lanes, cfg, np.random.default_rng(slice_seed), f"sumo-{job.key}",
                                  f"sumo-{spec.kind}-{job.key}", what=what)
        times["slice"] = time.perf_counter() - t
    except (GridlockError, NoScenarioError) as e:
        stats["skipped"] = str(e)
        stats["time_s"] = round(time.perf_counter() - t0, 3)
        stats["cpu_s"] = round(_cpu_s() - cpu0, 3)
        return ShardResult(job.key, job.split, [], stats, skipped=str(e))
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    stats["slice"] = {"windows": sl.windows, "candidates": sl.candidates, "dropped_teleport": sl.dropped_teleport,
                      "no_av": sl.no_av, "categories": dict(sl.categories), "primary": dict(sl.primary)}
    stats["scenes"] = len(scenes)
    stats["agents_per_scene"] = [len(s.agents) for s in scenes]
    stats["lanes_per_scene"] = [len(s.lanes) for s in scenes]
    stats["object_types"] = dict(Counter(ObjectType(int(t)).name.lower()
                                         for s in scenes for t in s.agents.object_type))
    stats["times_s"] = {k: round(v, 3) for k, v in times.items()}
    stats["time_s"] = round(time.perf_counter() - t0, 3)
    stats["cpu_s"] = round(_cpu_s() - cpu0, 3)
    return ShardResult(job.key, job.split, scenes, stats)


def _cpu_s() -> float:
    """CPU seconds of this process plus its finished children (netgenerate, randomTrips, sumo)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _stats_path(out: Path, job: ShardJob) -> Path:
    return out / job.split / f"stats-{job.key}.json"


#: preset fields added after folders were written: left out of sim-config.json at these defaults,
#: so a folder of an older preset (same scenes) still resumes and keeps its data fingerprint
_LATER_PRESET_DEFAULTS = {"density_scale": 1.0, "max_agents": None}


def _config(preset: Preset, seed: int, horizon: str) -> dict:
    settings = {k: v for k, v in asdict(preset).items()
                if not (k in _LATER_PRESET_DEFAULTS and v == _LATER_PRESET_DEFAULTS[k])}
    # through JSON, so that a config read back from sim-config.json compares equal (tuples -> lists)
    return json.loads(json.dumps({"generator_version": GENERATOR_VERSION, "preset": settings, "seed": int(seed),
                                  "horizon": horizon}))


def _check_out(out: Path, config: dict) -> None:
    cfg_file = out / "sim-config.json"
    if cfg_file.exists():
        try:
            old = json.loads(cfg_file.read_text())
        except (OSError, json.JSONDecodeError):
            old = None
        if old != config:
            raise SimError(
                f"{out} holds a dataset generated with other settings ({cfg_file}); use another --out folder "
                "or delete it"
            )
    else:
        atomic_write_text(cfg_file, json.dumps(config, indent=2))


def _pct(values: list[int]) -> dict:
    if not values:
        return {"mean": 0, "p10": 0, "p50": 0, "p90": 0, "max": 0}
    a = np.asarray(values, np.float64)
    return {"mean": round(float(a.mean()), 2), "p10": float(np.percentile(a, 10)), "p50": float(np.median(a)),
            "p90": float(np.percentile(a, 90)), "max": int(a.max())}


def _agent_stats(values: list[int]) -> dict:
    """:func:`_pct` plus the share of scenes where top-k has to choose (> TOPK_CHOICE_AGENTS agents)."""
    share = float(np.mean(np.asarray(values) > TOPK_CHOICE_AGENTS)) if values else 0.0
    return {**_pct(values), f"share_more_than_{TOPK_CHOICE_AGENTS}": round(share, 4)}


_PRIMARY = ("queue", "braking", "turning", "junction", "following")


def _summary(out: Path, jobs: list[ShardJob], config: dict, wall_s: float, version: str, did_work: bool) -> dict:
    per_split = {s: 0 for s in SPLITS}
    agents, lanes, skipped = [], [], []
    agents_by_split: dict[str, list[int]] = {s: [] for s in SPLITS}
    prim_by_split: dict[str, Counter] = {s: Counter() for s in SPLITS}
    cats, prim, otypes, kinds = Counter(), Counter(), Counter(), Counter()
    teleports = dropped = no_av = peds_nets = written = 0
    done_splits: set[str] = set()
    shard_time = shard_cpu = 0.0
    stage = Counter()
    for job in jobs:
        p = _stats_path(out, job)
        if not p.exists():
            continue
        st = json.loads(p.read_text())
        shard_time += st.get("time_s", 0.0)
        shard_cpu += st.get("cpu_s", 0.0)
        if st.get("skipped"):
            skipped.append({"shard": job.key, "reason": st["skipped"]})
            continue
        written += 1
        done_splits.add(job.split)
        per_split[job.split] += st["scenes"]
        agents += st["agents_per_scene"]
        agents_by_split[job.split] += st["agents_per_scene"]
        lanes += st["lanes_per_scene"]
        cats.update(st["slice"]["categories"])
        prim.update(st["slice"]["primary"])
        prim_by_split[job.split].update(st["slice"]["primary"])
        otypes.update(st["object_types"])
        kinds[st["network"]["kind"]] += 1
        peds_nets += bool(st["network"]["peds_bikes"])
        teleports += st["sim"]["teleports"]
        dropped += st["slice"]["dropped_teleport"]
        no_av += st["slice"]["no_av"]
        stage.update(st["times_s"])
    total = sum(per_split.values())
    n_agents = sum(otypes.values())
    disk = sum(f.stat().st_size for s in SPLITS for f in (out / s).glob("shard-*.npz"))
    return {
        "source": "sumo",
        "sumo_version": version,
        "preset": config["preset"]["name"],
        "generator_version": config["generator_version"],
        "preset_settings": config["preset"],
        "seed": config["seed"],
        "horizon": config["horizon"],
        "num_history": HORIZONS[config["horizon"]][0],
        "num_future": HORIZONS[config["horizon"]][1],
        "dt": DT,
        "scenes": {**per_split, "total": total},
        "shards": {"planned": len(jobs), "written": written, "skipped": skipped},
        "splits_generated": [sp for sp in SPLITS if sp in done_splits],
        "networks": dict(kinds),
        "networks_with_peds_bikes": peds_nets,
        "agents_per_scene": _agent_stats(agents),
        "agents_per_scene_by_split": {s: _agent_stats(agents_by_split[s]) for s in SPLITS},
        "lanes_per_scene": _pct(lanes),
        "focal_categories": {c: round(cats[c] / max(total, 1), 4) for c in CATEGORIES},
        "focal_primary_category": {c: round(prim[c] / max(total, 1), 4) for c in _PRIMARY},
        "focal_primary_category_by_split": {s: {c: round(prim_by_split[s][c] / max(per_split[s], 1), 4)
                                                for c in _PRIMARY} for s in SPLITS},
        "object_types": {k: round(v / max(n_agents, 1), 4) for k, v in sorted(otypes.items())},
        "scenes_without_av": round(no_av / max(total, 1), 4),
        "teleports": teleports,
        "scenes_dropped_for_teleports": dropped,
        "generation_time_s": {"wall": round(_previous_wall(out) + (wall_s if did_work else 0.0), 2),
                              "last_run_wall": round(wall_s, 2), "sum_over_shards": round(shard_time, 2),
                              "cpu_sum_over_shards": round(shard_cpu, 2),
                              "stages_sum": {k: round(v, 2) for k, v in stage.items()}},
        "disk_mb": round(disk / 1e6, 3),
        "kb_per_scene": round(disk / 1e3 / max(total, 1), 3),
    }


def generate(
    out: str | Path,
    preset: str | Preset = "demo",
    scenes: int | None = None,
    workers: int = 2,
    seed: int = 0,
    horizon: str = "av1",
    progress: bool = True,
    splits: Sequence[str] | None = None,
) -> dict:
    """Generate a SUMO dataset into ``out`` (train/val/test caches plus summary.json); returns the summary.

    ``splits`` (default: all three) generates only those splits' shards; each shard is seeded by
    ``(seed, split, index)`` alone, so a test split generated alone holds the same scenes as the
    test split of the whole dataset, and a later run without ``splits`` adds the others.
    Resumable: shards already written (or recorded as skipped) are not redone. Raises
    :class:`SimError` with a one-line message for a missing SUMO, an unwritable folder, a
    folder generated with other settings, or a dataset in which a split got no scene.
    """
    t0 = time.perf_counter()
    if horizon not in HORIZONS:
        raise SimError(f"unknown horizon {horizon!r}; choose av1 (20+30 steps) or av2 (50+60 steps)")
    pr = get_preset(preset) if isinstance(preset, str) else preset
    pr = pr.with_scenes(scenes)
    if pr.scenes < 1:
        raise SimError(f"--scenes must be at least 1, got {pr.scenes}")
    if workers < 1:
        raise SimError(f"--workers must be at least 1, got {workers}")
    wanted = tuple(SPLITS) if splits is None else tuple(dict.fromkeys(splits))
    bad = [sp for sp in wanted if sp not in SPLITS]
    if bad or not wanted:
        raise SimError(f"unknown split(s) {', '.join(map(repr, bad)) or '(none given)'}; choose from {', '.join(SPLITS)}")
    out = Path(out)
    config = _config(pr, seed, horizon)
    check_writable(out, SimError)
    # one writer per folder: the dataset folder and each split (so that a `prepare` into a split waits too)
    locks = [OutputLock(out)] + [OutputLock(out / s) for s in wanted]
    with sigterm_as_interrupt():
        try:
            for lock in locks:
                lock.acquire()
            return _generate(out, pr, config, seed, horizon, workers, progress, t0, wanted)
        except PrepareError as e:
            raise SimError(str(e)) from None
        finally:
            for lock in reversed(locks):
                lock.release()


def _generate(out: Path, pr: Preset, config: dict, seed: int, horizon: str, workers: int, progress: bool,
              t0: float, wanted: tuple[str, ...] = SPLITS) -> dict:
    th, tf = HORIZONS[horizon]
    _check_out(out, config)
    version = sumo_version()
    work = out / _WORK
    shutil.rmtree(work, ignore_errors=True)  # leftovers of a killed run (no live writer: we hold the lock)
    # a folder of this run only, so that anything a killed earlier run left behind cannot collide with it
    workroot = work / f"run-{os.getpid()}"
    planned = plan_shards(pr, th, tf, seed, workroot.resolve())
    jobs = [j for j in planned if j.split in wanted]
    try:
        writers = {s: CacheWriter(out / s, "sumo", th, tf) for s in wanted}
    except CacheError as e:
        raise SimError(str(e)) from None
    by_key = {j.key: j for j in jobs}
    todo = [j for j in jobs if not (writers[j.split].has_shard(j.key) and _stats_path(out, j).exists())
            and not _is_skipped(out, j)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), unit="shard", desc=f"sim {pr.name}",
                   file=sys.stderr, dynamic_ncols=True)

    def finish(res: ShardResult) -> None:
        job = by_key[res.key]
        # stats first: a shard without stats is redone, stats without a shard are overwritten
        atomic_write_text(_stats_path(out, job), json.dumps(res.stats))
        if res.scenes:
            writers[res.split].write(res.key, res.scenes)
        elif bar is not None:
            bar.write(f"warning: {res.skipped}; shard skipped")
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{res.key}: {len(res.scenes)} scenes")

    try:
        if todo:
            workroot.mkdir(parents=True, exist_ok=True)
        run_shards(run_shard, todo, finish, workers=workers)
    finally:
        if bar is not None:
            bar.close()
        shutil.rmtree(work, ignore_errors=True)
    for s in wanted:
        if not any(writers[s].has_shard(j.key) for j in jobs if j.split == s):
            raise SimError(f"split {s}: every network was skipped (gridlock or no valid scenario); see "
                           f"{out / s}/stats-*.json")
        writers[s].finalize(extra={"generator": "fimp.data.simtraffic", **config, "split": s})
    summary = _summary(out, planned, config, time.perf_counter() - t0, version, did_work=bool(todo))
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def _previous_wall(out: Path) -> float:
    """Wall time of the earlier runs into ``out`` that finished (a resumed dataset adds them up)."""
    try:
        return float(json.loads((out / "summary.json").read_text())["generation_time_s"]["wall"])
    except (OSError, KeyError, TypeError, ValueError):
        return 0.0


def _is_skipped(out: Path, job: ShardJob) -> bool:
    p = _stats_path(out, job)
    if not p.exists():
        return False
    try:
        return bool(json.loads(p.read_text()).get("skipped"))
    except (OSError, json.JSONDecodeError):
        return False


def default_workers() -> int:
    """Two workers, or fewer on a one-core machine."""
    return max(1, min(2, os.cpu_count() or 1))
