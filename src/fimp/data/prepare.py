"""Parallel, resumable, memory-bounded preparation of raw datasets into the scene cache, and
``inspect`` summaries of raw folders and caches.

How ``prepare`` works:

* The split's files are listed and **sorted** (AV1 by integer stem, AV2 by scenario id),
  optionally cut to the first ``limit``, and chunked into shards of ``shard_size`` files:
  shard ``i`` always holds files ``i*K .. (i+1)*K - 1``, so a rerun maps the same files to the
  same shard keys.
* Worker processes each turn one chunk into one shard (at most ``shard_size`` scenes in memory
  per worker; the parent holds only counters), written atomically by
  :func:`fimp.data.cache.write_shard`, followed by a small ``.prepare/part-<key>.json`` record
  (files, skipped files and reasons, statistics). A shard counts as done only when its record
  lists exactly the planned files, so a rerun after Ctrl-C or a kill resumes where it stopped.
* A file that cannot be read raises :class:`DataFileError`; by default it is skipped and listed
  in ``summary.json`` next to the cache, with ``strict=True`` the run stops with that error.
* At the end the manifest is written (:meth:`CacheWriter.finalize`) with
  ``extra={"dataset", "split", ...}``, plus ``summary.json``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = [
    "DataFileError",
    "PrepareError",
    "PrepareOptions",
    "SceneStats",
    "list_files",
    "load_file",
    "prepare",
    "inspect_path",
    "format_summary",
]

DATASETS = ("av1", "av2")
STATE_DIR = ".prepare"
SUMMARY = "summary.json"


class DataFileError(ValueError):
    """One raw file cannot be turned into a scene. ``str()`` names the path and the reason."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):  # picklable across worker processes
        return (DataFileError, (self.path, self.reason))


class PrepareError(RuntimeError):
    """A whole preparation run cannot go on (bad arguments, missing map, strict-mode failure)."""


# ------------------------------------------------------------------------------ statistics


class SceneStats:
    """Mergeable per-scene counters (no per-scene lists, so memory stays bounded)."""

    def __init__(self) -> None:
        self.num_scenes = 0
        self.agents_sum = 0
        self.agents_max = 0
        self.agents_min: int | None = None
        self.lanes_sum = 0
        self.lanes_max = 0
        self.polylines_sum = 0
        self.polylines_max = 0
        self.roles: Counter = Counter()
        self.object_types: Counter = Counter()
        self.cities: Counter = Counter()
        self.sources: Counter = Counter()
        self.horizons: Counter = Counter()
        self.with_future = 0

    def add(self, scene) -> None:
        from fimp.data.scene import ObjectType

        a = scene.agents
        n, nl, npl = len(a), len(scene.lanes), len(scene.lanes.polyline_id)
        self.num_scenes += 1
        self.agents_sum += n
        self.agents_max = max(self.agents_max, n)
        self.agents_min = n if self.agents_min is None else min(self.agents_min, n)
        self.lanes_sum += nl
        self.lanes_max = max(self.lanes_max, nl)
        self.polylines_sum += npl
        self.polylines_max = max(self.polylines_max, npl)
        pred = scene.predictable()
        self.roles.update(
            {
                "focal": int(a.is_focal.sum()),
                "scored": int(a.is_scored.sum()),
                "av": int(a.is_av.sum()),
                "context": int((~(a.is_focal | a.is_scored | a.is_av)).sum()),
                "predictable": int(pred.sum()),
            }
        )
        for t, k in Counter(a.object_type.tolist()).items():
            try:
                name = ObjectType(int(t)).name
            except ValueError:
                name = f"type_{int(t)}"
            self.object_types[name] += k
        self.cities[scene.city] += 1
        self.sources[scene.source] += 1
        self.horizons[f"{scene.num_history}/{scene.num_future}"] += 1
        self.with_future += int(scene.has_future)

    def merge(self, other: SceneStats) -> None:
        self.num_scenes += other.num_scenes
        self.agents_sum += other.agents_sum
        self.agents_max = max(self.agents_max, other.agents_max)
        if other.agents_min is not None:
            self.agents_min = other.agents_min if self.agents_min is None else min(self.agents_min, other.agents_min)
        self.lanes_sum += other.lanes_sum
        self.lanes_max = max(self.lanes_max, other.lanes_max)
        self.polylines_sum += other.polylines_sum
        self.polylines_max = max(self.polylines_max, other.polylines_max)
        for k in ("roles", "object_types", "cities", "sources", "horizons"):
            getattr(self, k).update(getattr(other, k))
        self.with_future += other.with_future

    def to_state(self) -> dict:
        return {k: (dict(v) if isinstance(v, Counter) else v) for k, v in vars(self).items()}

    @classmethod
    def from_state(cls, d: dict) -> SceneStats:
        s = cls()
        for k, v in d.items():
            setattr(s, k, Counter(v) if isinstance(getattr(s, k, None), Counter) else v)
        return s

    def summary(self) -> dict:
        """The public summary (keys documented in ``docs/data.md``)."""
        ns = max(self.num_scenes, 1)
        steps = sorted(self.horizons)
        return {
            "num_scenes": self.num_scenes,
            "agents_per_scene": {
                "mean": round(self.agents_sum / ns, 3),
                "max": self.agents_max,
                "min": self.agents_min or 0,
            },
            "lanes_per_scene": {"mean": round(self.lanes_sum / ns, 3), "max": self.lanes_max},
            "lane_polylines_per_scene": {"mean": round(self.polylines_sum / ns, 3), "max": self.polylines_max},
            "roles": dict(sorted(self.roles.items())),
            "object_types": dict(sorted(self.object_types.items())),
            "num_history": sorted({int(h.split("/")[0]) for h in steps}),
            "num_future": sorted({int(h.split("/")[1]) for h in steps}),
            "scenes_with_future": self.with_future,
            "cities": dict(sorted(self.cities.items())),
            "sources": dict(sorted(self.sources.items())),
        }


# ---------------------------------------------------------------------------- file listing


def _av1_sort_key(p: Path):
    return (0, int(p.stem), "") if p.stem.isdigit() else (1, 0, p.stem)


def list_files(dataset: str, root: str | Path, split: str | None) -> list[Path]:
    """Sorted raw inputs of one split: AV1 CSV files, or AV2 scenario folders.

    ``root`` is the dataset root (holding the split folders) or the split folder itself.
    """
    root = Path(root)
    if not root.is_dir():
        raise PrepareError(f"--root {root} is not a folder")
    if dataset == "av1":
        from fimp.data.argoverse1 import split_dir

        cands = []
        if split:
            cands += [root / split_dir(split) / "data", root / split / "data"]
        if not split or root.name in (split, split_dir(split)):  # --root is the split folder itself
            cands += [root / "data", root]
        for d in cands:
            if d.is_dir():
                files = [p for p in d.glob("*.csv") if p.is_file()]
                if files:
                    return sorted(files, key=_av1_sort_key)
        raise PrepareError(
            f"no Argoverse 1 CSV files for split {split!r} under {root} "
            f"(expected {root}/{split_dir(split or 'train')}/data/*.csv)"
        )
    if dataset == "av2":
        cands = ([root / split] if split else []) + ([root] if not split or root.name == split else [])
        for d in cands:
            if d.is_dir():
                # one stat per scenario (a glob per folder is slow over 200 000 folders)
                dirs = [
                    Path(e.path)
                    for e in os.scandir(d)
                    if e.is_dir()
                    and (os.path.exists(os.path.join(e.path, f"scenario_{e.name}.parquet")) or any(Path(e.path).glob("scenario_*.parquet")))
                ]
                if dirs:
                    return sorted(dirs, key=lambda p: p.name)
        raise PrepareError(
            f"no Argoverse 2 scenarios for split {split!r} under {root} "
            f"(expected {root}/{split or 'train'}/<scenario_id>/scenario_<scenario_id>.parquet)"
        )
    raise PrepareError(f"unknown dataset {dataset!r} (choose from {', '.join(DATASETS)})")


def load_file(dataset: str, path: Path, map_dir: str | None = None, centerline: str = "json", reader: str = "fast"):
    """One raw input -> validated Scene (raises :class:`DataFileError`); ``reader`` is AV2's
    (``"fast"`` pyarrow/json or ``"av2"`` through the av2 package, same scenes)."""
    if dataset == "av1":
        from fimp.data.argoverse1 import load_sequence

        return load_sequence(path, map_dir)
    from fimp.data.argoverse2 import load_scenario

    return load_scenario(path, centerline=centerline, reader=reader)


# ------------------------------------------------------------------------------- prepare


@dataclass
class PrepareOptions:
    dataset: str
    root: str
    split: str
    out: str
    limit: int | None = None
    workers: int = 1
    strict: bool = False
    shard_size: int = 256
    map_dir: str | None = None
    centerline: str = "json"
    progress: bool = True
    reader: str = "fast"


def _horizons(dataset: str) -> tuple[int, int]:
    if dataset == "av1":
        from fimp.data import argoverse1 as m
    else:
        from fimp.data import argoverse2 as m
    return m.NUM_HISTORY, m.NUM_FUTURE


def _part_path(out: Path, key: str) -> Path:
    return out / STATE_DIR / f"part-{key}.json"


def _read_part(out: Path, key: str) -> dict | None:
    p = _part_path(out, key)
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _work(task: tuple) -> dict:
    """Worker: turn one chunk of files into one shard plus its part record."""
    from fimp.data.cache import atomic_write_text, write_shard

    key, files, opts_d, shard_path = task
    opts = PrepareOptions(**opts_d)
    root = Path(opts.root)
    scenes, skipped = [], []
    stats = SceneStats()
    for f in files:
        try:
            scene = load_file(opts.dataset, Path(f), opts.map_dir, opts.centerline, opts.reader)
        except DataFileError as e:
            if opts.strict:
                return {"key": key, "error": str(e)}
            skipped.append({"path": e.path, "reason": e.reason})
            continue
        except Exception as e:  # map errors and anything unexpected stop the run
            return {"key": key, "fatal": f"{type(e).__name__}: {e}", "file": str(f)}
        scenes.append(scene)
        stats.add(scene)
    if scenes:
        write_shard(shard_path, scenes)
    part = {
        "key": key,
        "files": [_rel(Path(f), root) for f in files],
        "num_scenes": len(scenes),
        "skipped": skipped,
        "stats": stats.to_state(),
    }
    atomic_write_text(_part_path(Path(opts.out), key), json.dumps(part))
    return part


def _ignore_sigint() -> None:
    # Ctrl-C goes to the whole process group: let only the parent handle it (it terminates
    # the pool; finished shards stay, unfinished ones never got their final name)
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _rel(p: Path, root: Path) -> str:
    try:
        return str(p.relative_to(root))
    except ValueError:
        return str(p)


def prepare(opts: PrepareOptions, log: Callable[[str], None] | None = None) -> dict:
    """Prepare one split into ``opts.out``; returns the summary (also written as summary.json)."""
    from fimp.data.cache import CacheError, CacheWriter, atomic_write_text

    log = log or (lambda m: print(m, file=sys.stderr))
    if opts.dataset not in DATASETS:
        raise PrepareError(f"unknown dataset {opts.dataset!r} (choose from {', '.join(DATASETS)})")
    if opts.shard_size < 1 or opts.workers < 1:
        raise PrepareError("--shard-size and --workers must be >= 1")
    if opts.limit is not None and opts.limit < 1:
        raise PrepareError("--limit must be >= 1")
    root = Path(opts.root).resolve()
    opts.root = str(root)
    out = Path(opts.out).resolve()
    opts.out = str(out)
    if opts.dataset == "av1":
        from fimp.data.argoverse1 import MapError, find_map_dir

        try:
            opts.map_dir = str(find_map_dir(root, opts.map_dir))
        except MapError as e:
            raise PrepareError(str(e)) from None
    from fimp.data.argoverse2 import READERS

    if opts.reader not in READERS:
        raise PrepareError(f"unknown reader {opts.reader!r} (choose from {', '.join(READERS)})")
    if opts.dataset == "av1" and opts.reader != "fast":
        raise PrepareError("--reader av2 applies to --dataset av2 only")
    if opts.dataset == "av2" and (opts.centerline == "midpoint" or opts.reader == "av2"):
        from fimp.data.argoverse2 import require_av2

        try:
            require_av2()
        except ImportError as e:
            raise PrepareError(str(e)) from None
    files = list_files(opts.dataset, root, opts.split)
    num_available = len(files)
    if opts.limit is not None:
        files = files[: opts.limit]
    th, tf = _horizons(opts.dataset)
    try:
        writer = CacheWriter(out, source=opts.dataset, num_history=th, num_future=tf)
    except CacheError as e:
        raise PrepareError(str(e)) from None
    state_dir = out / STATE_DIR
    state_dir.mkdir(exist_ok=True)
    for tmp in state_dir.glob(".*.tmp"):
        tmp.unlink(missing_ok=True)
    # the chunking must not change between runs into the same folder
    ident = {"dataset": opts.dataset, "split": opts.split, "root": str(root), "shard_size": opts.shard_size}
    state_file = state_dir / "state.json"
    if state_file.exists():
        try:
            old = json.loads(state_file.read_text())
        except (OSError, json.JSONDecodeError):
            old = ident
        diff = {k: (old.get(k), v) for k, v in ident.items() if old.get(k) != v}
        if diff:
            raise PrepareError(
                f"{out} was prepared with other settings ("
                + ", ".join(f"{k}: {a!r} then, {b!r} now" for k, (a, b) in diff.items())
                + "); use the same settings to resume or another --out"
            )
    atomic_write_text(state_file, json.dumps(ident))

    k = opts.shard_size
    chunks = [(f"{i:06d}", files[s : s + k]) for i, s in enumerate(range(0, len(files), k))]
    planned = {key for key, _ in chunks}
    # shards of an earlier, longer --limit run are not part of this cache
    for p in out.glob("shard-*.npz"):
        if p.stem.removeprefix("shard-") not in planned:
            p.unlink()
    for p in state_dir.glob("part-*.json"):
        if p.stem.removeprefix("part-") not in planned:
            p.unlink()

    total = SceneStats()
    skipped: list[dict] = []
    todo = []
    done_files = 0
    for key, chunk in chunks:
        part = _read_part(out, key)
        rels = [_rel(f, root) for f in chunk]
        if part is not None and part.get("files") == rels and (part["num_scenes"] == 0 or writer.has_shard(key)):
            total.merge(SceneStats.from_state(part["stats"]))
            skipped += part["skipped"]
            done_files += len(chunk)
        else:
            todo.append((key, [str(f) for f in chunk], asdict(opts), str(writer.shard_path(key))))
    if done_files:
        log(f"resuming: {len(chunks) - len(todo)} of {len(chunks)} shards ({done_files} files) already prepared")
    t0 = time.perf_counter()
    new_files = sum(len(t[1]) for t in todo)
    new_scenes = 0
    bar = None
    if opts.progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=new_files, unit="scene", desc=f"prepare {opts.dataset}/{opts.split}", smoothing=0.1)

    def consume(res: dict) -> None:
        nonlocal new_scenes
        if "error" in res:
            raise PrepareError(f"{res['error']} (--strict)")
        if "fatal" in res:
            raise PrepareError(f"while reading {res['file']}: {res['fatal']}")
        total.merge(SceneStats.from_state(res["stats"]))
        skipped.extend(res["skipped"])
        new_scenes += res["num_scenes"]
        if bar is not None:
            bar.update(len(res["files"]))
            bar.set_postfix(skipped=len(skipped), refresh=False)

    try:
        if opts.workers == 1 or len(todo) <= 1:
            for task in todo:
                consume(_work(task))
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")  # no fork of a parent that may hold threads or torch
            with ctx.Pool(min(opts.workers, len(todo)), initializer=_ignore_sigint) as pool:
                try:
                    for res in pool.imap_unordered(_work, todo, chunksize=1):
                        consume(res)
                except BaseException:
                    pool.terminate()
                    raise
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    skipped.sort(key=lambda d: d["path"])  # workers finish in any order
    summary = {
        "dataset": opts.dataset,
        "split": opts.split,
        "root": str(root),
        "num_files_available": num_available,
        "num_files": len(files),
        "limit": opts.limit,
        "num_skipped": len(skipped),
        "skipped": skipped,
        **total.summary(),
        "num_shards": sum(1 for _ in out.glob("shard-*.npz")),
        "shard_size": opts.shard_size,
        "workers": opts.workers,
        "this_run": {
            "files": new_files,
            "scenes": new_scenes,
            "seconds": round(elapsed, 3),
            "scenes_per_s": round(new_files / elapsed, 2) if elapsed > 0 and new_files else None,
        },
    }
    if opts.dataset == "av1":
        from fimp.data import argoverse1 as a1

        summary["map_dir"] = opts.map_dir
        summary["lane_radius"] = {"agents_m": a1.AGENT_LANE_RADIUS, "focal_and_av_m": a1.FOCAL_LANE_RADIUS}
    else:
        summary["centerline"] = opts.centerline
        summary["reader"] = opts.reader
    if total.num_scenes == 0:
        atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2))
        raise PrepareError(f"no scene could be read ({len(skipped)} skipped; see {out / SUMMARY})")
    extra = {
        k: summary[k]
        for k in ("dataset", "split", "root", "num_files", "num_skipped", "shard_size", "limit")
    }
    extra.update({k: summary[k] for k in ("lane_radius", "centerline", "reader", "map_dir") if k in summary})
    writer.finalize(extra=extra)
    atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2))
    return summary


# ------------------------------------------------------------------------------- inspect


def _detect(path: Path) -> tuple[str, list[Path]]:
    """('cache' | 'av1' | 'av2', inputs) for a path."""
    if path.is_file():
        if path.name == "manifest.json":
            return "cache", [path.parent]
        if path.suffix == ".csv":
            return "av1", [path]
        if path.suffix == ".parquet":
            return "av2", [path]
        raise PrepareError(f"{path}: not a CSV, parquet or manifest.json")
    if not path.is_dir():
        raise PrepareError(f"{path} does not exist")
    if (path / "manifest.json").exists():
        return "cache", [path]
    for pattern in ("*.csv", "data/*.csv", "*/data/*.csv"):
        files = sorted(p for p in path.glob(pattern) if p.is_file())
        if files:
            return "av1", sorted(files, key=lambda p: (str(p.parent), _av1_sort_key(p)))
    for pattern in ("scenario_*.parquet", "*/scenario_*.parquet", "*/*/scenario_*.parquet"):
        files = sorted(path.glob(pattern))
        if files:
            return "av2", sorted({p.parent for p in files})
    raise PrepareError(
        f"{path}: neither a prepared cache (manifest.json) nor an Argoverse 1 (*.csv, data/*.csv) "
        "or Argoverse 2 (<scenario_id>/scenario_<id>.parquet) folder"
    )


def inspect_path(
    path: str | Path,
    limit: int | None = None,
    map_dir: str | None = None,
    progress: bool = False,
) -> dict:
    """Summarise a raw AV1/AV2 folder (auto-detected) or a prepared cache (any source)."""
    path = Path(path)
    kind, inputs = _detect(path)
    stats = SceneStats()
    skipped: list[dict] = []
    info: dict = {"path": str(path), "kind": kind}
    if kind == "cache":
        from fimp.data.cache import CacheError, SceneCache

        try:
            cache = SceneCache(inputs[0], max_shards_in_memory=1)
        except CacheError as e:
            raise PrepareError(str(e)) from None
        info["source"] = cache.source
        info["extra"] = cache.manifest.get("extra", {})
        info["num_shards"] = len(cache.shard_files)
        seen = 0
        for s in range(len(cache.shard_files)):
            for scene in cache.load_shard(s):
                stats.add(scene)
                seen += 1
                if limit and seen >= limit:
                    break
            if limit and seen >= limit:
                break
        summ = inputs[0] / SUMMARY
        if summ.exists():
            try:
                prev = json.loads(summ.read_text())
                if isinstance(prev.get("skipped"), list):
                    skipped = prev["skipped"]
            except (OSError, json.JSONDecodeError):
                info["note"] = f"{summ} is unreadable"
    else:
        info["num_files_found"] = len(inputs)
        files = inputs[:limit] if limit else inputs
        md = None
        if kind == "av1":
            from fimp.data.argoverse1 import MapError, find_map_dir

            try:
                md = str(find_map_dir(path if path.is_dir() else path.parent, map_dir))
            except MapError:
                info["note"] = "no map_files found: lane counts are 0 (pass --map-dir)"
        it: Iterable = files
        if progress:
            from tqdm import tqdm

            it = tqdm(files, unit="file", desc=f"inspect {kind}")
        for f in it:
            try:
                scene = load_file(kind, f, md)
            except DataFileError as e:
                skipped.append({"path": e.path, "reason": e.reason})
                continue
            stats.add(scene)
        info["num_files_read"] = len(files)
    out = {**stats.summary(), "skipped": skipped, "num_skipped": len(skipped), **info}
    return out


def format_summary(s: dict) -> str:
    """Human-readable lines of an :func:`inspect_path` / :func:`prepare` summary."""
    a, ln = s["agents_per_scene"], s["lanes_per_scene"]
    lines = [
        f"{s.get('path', s.get('root', ''))} ({s.get('kind', s.get('dataset', ''))}"
        + (f", source {s['source']}" if s.get("source") else "")
        + ")",
        f"  scenes: {s['num_scenes']}" + (f" (with future: {s['scenes_with_future']})" if "scenes_with_future" in s else ""),
        f"  agents per scene: mean {a['mean']:.1f}, max {a['max']}",
        f"  lane segments per scene: mean {ln['mean']:.1f}, max {ln['max']}",
        f"  history/future steps: {','.join(map(str, s['num_history']))}/{','.join(map(str, s['num_future']))}",
        "  roles: " + ", ".join(f"{k} {v}" for k, v in s.get("roles", {}).items()),
        "  object types: " + ", ".join(f"{k} {v}" for k, v in s["object_types"].items()),
    ]
    if s.get("cities"):
        lines.append("  cities: " + ", ".join(f"{k} {v}" for k, v in s["cities"].items()))
    lines.append(f"  skipped files: {len(s['skipped'])}")
    for item in s["skipped"][:10]:
        lines.append(f"    {item['path']}: {item['reason']}")
    if len(s["skipped"]) > 10:
        lines.append(f"    ... and {len(s['skipped']) - 10} more")
    if s.get("note"):
        lines.append(f"  note: {s['note']}")
    return "\n".join(lines)
