"""``prepare``: one split of any registered source -> the scene cache; parallel, resumable and
memory-bounded.

How it works:

* The source (:mod:`fimp.data.sources`) lists the split's files, **sorted**; they are cut to the
  first ``limit`` and chunked into shards of ``shard_size`` files: shard ``i`` always holds files
  ``i*K .. (i+1)*K - 1``, so a rerun maps the same files to the same shard keys. (A file of a
  table source gives many scenes; its shard holds all of them.)
* The output folder is locked for the whole run (:class:`~fimp.data.prepare.runner.OutputLock`):
  a second writer is refused with a message naming the holder.
* A folder that already holds a cache of another source or other settings (another root, split,
  chunking or source option, or a cache written by ``fimp data sim``) is refused unless
  ``overwrite=True``, which first deletes that cache.
* Worker processes each turn one chunk into one shard (at most one chunk of scenes in memory per
  worker; the parent holds only counters), written atomically by
  :func:`fimp.data.cache.write_shard`, followed by a small ``.prepare/part-<key>.json`` record
  (files, skipped files and reasons, statistics). A shard counts as done only when its record
  lists exactly the planned files, so a rerun after Ctrl-C, SIGTERM or a kill resumes where it
  stopped.
* A file that cannot be read raises :class:`DataFileError`; by default it is skipped and listed
  in ``summary.json`` next to the cache, with ``strict=True`` the run stops with that error.
* At the end the manifest is written (:meth:`CacheWriter.finalize`) with
  ``extra={"dataset", "split", ...}``, plus ``summary.json``.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from fimp.data import sources
from fimp.data.cache import MANIFEST, CacheError, CacheWriter, atomic_write_text
from fimp.data.errors import DataFileError, PrepareError
from fimp.data.prepare.runner import OutputLock, run_shards, sigterm_as_interrupt
from fimp.data.prepare.stats import SceneStats
from fimp.data.scene import Scene

__all__ = ["PrepareOptions", "prepare", "list_files", "load_file", "STATE_DIR", "SUMMARY"]

STATE_DIR = ".prepare"
SUMMARY = "summary.json"
#: option fields of PrepareOptions kept for callers of earlier versions; they go to the source
#: options when the chosen source takes them
_LEGACY_OPTION_FIELDS = ("map_dir", "centerline", "reader")


@dataclass
class PrepareOptions:
    """Settings of one :func:`prepare` run. ``options`` holds the source's own options
    (``fimp.data.sources.get(dataset).options``); ``map_dir``, ``centerline`` and ``reader``
    are accepted here too, for the Argoverse sources."""

    dataset: str
    root: str
    split: str
    out: str
    limit: int | None = None
    workers: int = 1
    strict: bool = False
    shard_size: int = 256
    map_dir: str | None = None
    centerline: str | None = None
    progress: bool = True
    reader: str | None = None
    options: dict = field(default_factory=dict)
    overwrite: bool = False

    def source_options(self, source: sources.Source) -> dict:
        """The options given for ``source``; one it does not take is a :class:`PrepareError`."""
        known = {o.name for o in source.options}
        given = {k: v for k, v in self.options.items() if v is not None}
        every = sources.all_options()
        for k in _LEGACY_OPTION_FIELDS:
            v = getattr(self, k)
            # a legacy field left at its owner's default is no request (callers of earlier versions set them)
            if v is not None and (k in known or v != every[k][0].default):
                given.setdefault(k, v)
        unknown = sorted(set(given) - known)
        if unknown:
            flags = ", ".join("--" + k.replace("_", "-") for k in unknown)
            raise PrepareError(f"{flags} does not apply to --dataset {source.name}")
        return given


def list_files(dataset: str, root: str | Path, split: str | None, options: dict | None = None) -> list[Path]:
    """Sorted raw inputs of one split of ``dataset`` (``root``: the dataset root or the split folder)."""
    root = Path(root)
    if not root.exists():
        raise PrepareError(f"--root {root} does not exist")
    src = sources.get(dataset)
    return src.list_files(root, split, src.resolve(root, split, options or {}))


def load_file(dataset: str, path: str | Path, options: dict | None = None) -> list[Scene]:
    """The scenes of one raw input of ``dataset`` (raises :class:`DataFileError`)."""
    src = sources.get(dataset)
    return src.load(Path(path), options or src.defaults())


def _part_path(out: Path, key: str) -> Path:
    return out / STATE_DIR / f"part-{key}.json"


def _read_part(out: Path, key: str) -> dict | None:
    try:
        return json.loads(_part_path(out, key).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _rel(p: Path, root: Path) -> str:
    try:
        return str(p.relative_to(root))
    except ValueError:
        return str(p)


def _work(task: tuple) -> dict:
    """Worker: turn one chunk of files into one shard plus its part record."""
    from fimp.data.cache import write_shard

    key, files, dataset, options, root, out, strict, shard_path = task
    src = sources.get(dataset)
    scenes: list[Scene] = []
    skipped = []
    stats = SceneStats()
    for f in files:
        try:
            got = src.load(Path(f), options)
        except DataFileError as e:
            if strict:
                return {"key": key, "error": str(e)}
            skipped.append({"path": e.path, "reason": e.reason})
            continue
        except Exception as e:  # map errors and anything unexpected stop the run
            return {"key": key, "fatal": f"{type(e).__name__}: {e}", "file": str(f)}
        for scene in got:
            scenes.append(scene)
            stats.add(scene)
    if scenes:
        write_shard(shard_path, scenes)
    part = {
        "key": key,
        "files": [_rel(Path(f), Path(root)) for f in files],
        "num_scenes": len(scenes),
        "skipped": skipped,
        "stats": stats.to_state(),
    }
    atomic_write_text(_part_path(Path(out), key), json.dumps(part))
    return part


def _clear_cache(out: Path) -> None:
    """Delete the cache files fimp writes into a cache folder (nothing else)."""
    for pattern in ("shard-*.npz", "stats-*.json", MANIFEST, SUMMARY, ".shard-*.tmp"):
        for p in out.glob(pattern):
            p.unlink(missing_ok=True)
    shutil.rmtree(out / STATE_DIR, ignore_errors=True)


def _check_existing(out: Path, ident: dict, overwrite: bool) -> None:
    """Refuse a folder that holds a cache of another source or other settings (see the module doc)."""
    if (out / "sim-config.json").exists():
        raise PrepareError(f"{out} is a `fimp data sim` dataset folder (sim-config.json); use another --out")
    state_file = out / STATE_DIR / "state.json"
    problem = None
    man = out / MANIFEST
    source = None
    if man.exists():
        try:
            source = json.loads(man.read_text()).get("source")
        except (OSError, ValueError, AttributeError):
            source = "unknown"
    if source is not None and source != ident["dataset"]:
        problem = f"{out} holds a cache of source {source!r}, not {ident['dataset']!r}"
    elif state_file.exists():
        try:
            old = json.loads(state_file.read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        diff = {k: (old.get(k), v) for k, v in ident.items() if k in old and old.get(k) != v}
        if diff:
            problem = (
                f"{out} was prepared with other settings ("
                + ", ".join(f"{k}: {a!r} then, {b!r} now" for k, (a, b) in diff.items())
                + ")"
            )
    elif man.exists() or any(out.glob("shard-*.npz")):
        problem = f"{out} holds a scene cache that `fimp data prepare` did not write (no {STATE_DIR}/state.json)"
    if problem is None:
        return
    if not overwrite:
        raise PrepareError(f"{problem}; use the same settings to resume, another --out, or --overwrite to replace it")
    _clear_cache(out)


def prepare(opts: PrepareOptions, log: Callable[[str], None] | None = None) -> dict:
    """Prepare one split into ``opts.out``; returns the summary (also written as summary.json)."""
    log = log or (lambda m: print(m, file=sys.stderr))
    src = sources.get(opts.dataset)
    if opts.shard_size < 1 or opts.workers < 1:
        raise PrepareError("--shard-size and --workers must be >= 1")
    if opts.limit is not None and opts.limit < 1:
        raise PrepareError("--limit must be >= 1")
    root = Path(opts.root).resolve()
    opts.root = str(root)
    out = Path(opts.out).resolve()
    opts.out = str(out)
    if not src.preparable:
        src.list_files(root, opts.split, {})  # raises the source's own "how to get this data"
    if not root.exists():
        raise PrepareError(f"--root {root} does not exist")
    options = src.resolve(root, opts.split, opts.source_options(src))
    files = src.list_files(root, opts.split, options)
    num_available = len(files)
    if opts.limit is not None:
        files = files[: opts.limit]
    th, tf = src.horizons(options)
    # the chunking must not change between runs into the same folder
    ident = {"dataset": src.name, "split": opts.split, "root": str(root), "shard_size": opts.shard_size,
             "options": options}
    with sigterm_as_interrupt(), OutputLock(out) as lock:
        if lock.took_over:
            log(f"{out}: taking over the lock of pid {lock.took_over.get('pid')} (no longer running)")
        _check_existing(out, ident, opts.overwrite)
        try:
            writer = CacheWriter(out, source=src.name, num_history=th, num_future=tf)
        except CacheError as e:
            raise PrepareError(str(e)) from None
        state_dir = out / STATE_DIR
        state_dir.mkdir(exist_ok=True)
        for tmp in state_dir.glob(".*.tmp"):
            tmp.unlink(missing_ok=True)
        atomic_write_text(state_dir / "state.json", json.dumps(ident))
        return _run(opts, src, options, files, num_available, writer, log)


def _run(opts: PrepareOptions, src: sources.Source, options: dict, files: list[Path], num_available: int,
         writer: CacheWriter, log: Callable[[str], None]) -> dict:
    root, out, state_dir = Path(opts.root), Path(opts.out), Path(opts.out) / STATE_DIR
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
            todo.append((key, [str(f) for f in chunk], src.name, options, str(root), str(out), opts.strict,
                         str(writer.shard_path(key))))
    if done_files:
        log(f"resuming: {len(chunks) - len(todo)} of {len(chunks)} shards ({done_files} files) already prepared")
    t0 = time.perf_counter()
    new_files = sum(len(t[1]) for t in todo)
    new_scenes = 0
    bar = None
    if opts.progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=new_files, unit="file", desc=f"prepare {src.name}/{opts.split}", smoothing=0.1)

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
            bar.set_postfix(skipped=len(skipped), scenes=new_scenes, refresh=False)

    try:
        run_shards(_work, todo, consume, workers=opts.workers)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    skipped.sort(key=lambda d: d["path"])  # workers finish in any order
    summary = {
        "dataset": src.name,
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
            "files_per_s": round(new_files / elapsed, 2) if elapsed > 0 and new_files else None,
            "scenes_per_s": round(new_scenes / elapsed, 2) if elapsed > 0 and new_scenes else None,
        },
        **src.summary_extra(options),
    }
    if total.num_scenes == 0:
        atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2))
        raise PrepareError(f"no scene could be read ({len(skipped)} skipped; see {out / SUMMARY})")
    extra = {
        k: summary[k]
        for k in ("dataset", "split", "root", "num_files", "num_skipped", "shard_size", "limit")
    }
    extra.update(src.summary_extra(options))
    writer.finalize(extra=extra)
    atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2))
    return summary

