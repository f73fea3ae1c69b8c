"""``inspect``: summaries of raw inputs of any source (auto-detected or named) and of prepared caches."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from fimp.data import sources
from fimp.data.errors import DataFileError, PrepareError
from fimp.data.prepare.split import SUMMARY
from fimp.data.prepare.stats import SceneStats

__all__ = ["inspect_path", "format_summary", "detect"]


def detect(path: Path, dataset: str | None = None, options: dict | None = None) -> tuple[str, list[Path]]:
    """('cache' or a source name, inputs) for a path; ``dataset`` (with its ``options``) forces a source."""
    if path.is_file() and path.name == "manifest.json":
        return "cache", [path.parent]
    if not path.exists():
        raise PrepareError(f"{path} does not exist")
    if path.is_dir() and (path / "manifest.json").exists() and dataset is None:
        return "cache", [path]
    if path.is_dir() and dataset is None:
        # a dataset folder of caches, e.g. what `fimp data sim --out DIR` writes (train/ val/ test/)
        splits = sorted(d for d in path.iterdir() if d.is_dir() and (d / "manifest.json").exists())
        if splits:
            return "splits", splits
    candidates = [dataset] if dataset else sources.names()
    for name in candidates:
        src = sources.get(name)
        found = src.detect(path)
        if found is None and dataset and src.preparable:
            try:
                found = src.list_files(path, None, src.resolve(path, None, options or {}))
            except PrepareError as e:
                raise PrepareError(f"{path}: not readable as {dataset}: {e}") from None
        if found:
            return name, found
    if dataset:
        raise PrepareError(f"{path}: no {dataset} input found")
    raise PrepareError(
        f"{path}: neither a prepared cache (manifest.json) nor raw input of a known source "
        "(Argoverse 1 *.csv, Argoverse 2 <scenario_id>/scenario_<id>.parquet, ETH/UCY *.txt); "
        "for another table pass --dataset table and its options"
    )


def inspect_path(
    path: str | Path,
    limit: int | None = None,
    map_dir: str | None = None,
    progress: bool = False,
    dataset: str | None = None,
    options: dict | None = None,
) -> dict:
    """Summarise raw inputs (auto-detected, or of ``dataset``) or a prepared cache (any source)."""
    path = Path(path)
    kind, inputs = detect(path, dataset, options)
    stats = SceneStats()
    skipped: list[dict] = []
    info: dict = {"path": str(path), "kind": kind}
    if kind == "splits":
        info["splits"] = {}
        for d in inputs:
            part = SceneStats()
            source = _add_cache(part, d, limit)
            stats.merge(part)
            prev = _skipped_of(d)
            skipped += prev
            info["splits"][d.name] = {"num_scenes": part.num_scenes, "source": source, "num_skipped": len(prev)}
    elif kind == "cache":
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
            except (OSError, json.JSONDecodeError, AttributeError):
                info["note"] = f"{summ} is unreadable"
    else:
        src = sources.get(kind)
        given = dict(options or {})
        if map_dir is not None and any(o.name == "map_dir" for o in src.options):
            given["map_dir"] = map_dir
        opts, note = src.resolve_for_inspect(path, given)
        if note:
            info["note"] = note
        info["num_files_found"] = len(inputs)
        files = inputs[:limit] if limit else inputs
        it: Iterable = files
        if progress:
            from tqdm import tqdm

            it = tqdm(files, unit="file", desc=f"inspect {kind}")
        for f in it:
            try:
                scenes = src.load(f, opts)
            except DataFileError as e:
                skipped.append({"path": e.path, "reason": e.reason})
                continue
            for scene in scenes:
                stats.add(scene)
        info["num_files_read"] = len(files)
    return {**stats.summary(), "skipped": skipped, "num_skipped": len(skipped), **info}


def _add_cache(stats: SceneStats, folder: Path, limit: int | None) -> str:
    """Add the scenes of the cache ``folder`` (the first ``limit``) to ``stats``; returns its source."""
    from fimp.data.cache import CacheError, SceneCache

    try:
        cache = SceneCache(folder, max_shards_in_memory=1)
    except CacheError as e:
        raise PrepareError(str(e)) from None
    for k, scene in enumerate(cache):
        if limit and k >= limit:
            break
        stats.add(scene)
    return cache.source


def _skipped_of(folder: Path) -> list[dict]:
    try:
        prev = json.loads((folder / SUMMARY).read_text())
    except (OSError, ValueError):
        return []
    return prev["skipped"] if isinstance(prev, dict) and isinstance(prev.get("skipped"), list) else []


def format_summary(s: dict) -> str:
    """Human-readable lines of an :func:`inspect_path` / :func:`~fimp.data.prepare.prepare` summary."""
    a, ln = s["agents_per_scene"], s["lanes_per_scene"]
    ns = max(s["num_scenes"], 1)
    roles = s.get("roles", {})
    lines = [
        f"{s.get('path', s.get('root', ''))} ({s.get('kind', s.get('dataset', ''))}"
        + (f", source {s['source']}" if s.get("source") else "")
        + ")",
        f"  scenes: {s['num_scenes']}" + (f" (with future: {s['scenes_with_future']})" if "scenes_with_future" in s else ""),
        f"  agents per scene: mean {a['mean']:.1f}, max {a['max']}"
        + (f"; scored per scene: mean {roles['scored'] / ns:.1f}" if "scored" in roles else ""),
        f"  lane segments per scene: mean {ln['mean']:.1f}, max {ln['max']}",
        f"  history/future steps: {','.join(map(str, s['num_history']))}/{','.join(map(str, s['num_future']))}",
        "  roles: " + ", ".join(f"{k} {v}" for k, v in roles.items()),
        "  object types: " + ", ".join(f"{k} {v}" for k, v in s["object_types"].items()),
    ]
    if s.get("splits"):
        lines.insert(2, "  splits: " + ", ".join(f"{k} {v['num_scenes']}" for k, v in s["splits"].items()))
    if s.get("cities"):
        cities = list(s["cities"].items())
        lines.append("  cities: " + ", ".join(f"{k} {v}" for k, v in cities[:10]) + (" ..." if len(cities) > 10 else ""))
    lines.append(f"  skipped files: {len(s['skipped'])}")
    for item in s["skipped"][:10]:
        lines.append(f"    {item['path']}: {item['reason']}")
    if len(s["skipped"]) > 10:
        lines.append(f"    ... and {len(s['skipped']) - 10} more")
    if s.get("note"):
        lines.append(f"  note: {s['note']}")
    return "\n".join(lines)
