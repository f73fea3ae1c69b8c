"""On-disk form of scenes, shared by every adapter: sharded ``.npz`` files, no pickle.

Layout of a cache folder::

    CACHE/
      manifest.json        format stamp, source, horizons, shard list (written last)
      shard-<key>.npz      concatenated per-agent / per-lane arrays plus per-scene offsets
      summary.json         optional, written by the adapter (counts, skipped files, ...)

* Strings are stored as numpy unicode arrays and every array is read back with
  ``allow_pickle=False``, so opening a cache never executes code.
* Every shard carries ``__format_version__``; a shard or manifest of another version raises
  :class:`StaleCacheError` (the ``prepare`` / ``sim`` commands then rebuild it instead of
  misreading it).
* Shards are written to a temporary name in the same folder and renamed into place, so a
  killed writer never leaves a half-written shard that looks finished. A rerun skips every
  shard that is already there (resumable preparation).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fimp.data.scene import AGENT_FIELDS, LANE_FIELDS, AgentTracks, LaneSegments, Scene, SceneError

__all__ = [
    "FORMAT_VERSION",
    "StaleCacheError",
    "CacheError",
    "write_shard",
    "read_shard",
    "CacheWriter",
    "SceneCache",
    "atomic_write_text",
    "read_manifest",
]

#: bump whenever the meaning or layout of any stored array changes
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
_FORMAT_NAME = "fimp-scene-cache"


class CacheError(RuntimeError):
    """A cache folder or shard cannot be used; the message says which and why."""


class StaleCacheError(CacheError):
    """The cache was written by another format version and must be rebuilt."""


def _umask_mode() -> int:
    # mkstemp creates 0600 files; give finished files the usual umask-based mode instead
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _offsets(counts: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def _str_array(values: Iterable[str]) -> np.ndarray:
    arr = np.asarray([str(v) for v in values])
    return arr if arr.size else np.zeros((0,), dtype="<U1")


def write_shard(path: str | Path, scenes: list[Scene]) -> Path:
    """Write ``scenes`` to one shard file atomically. All scenes must share their horizons."""
    path = Path(path)
    if not scenes:
        raise CacheError(f"refusing to write an empty shard {path}")
    steps = {(s.num_history, s.num_future) for s in scenes}
    if len(steps) != 1:
        raise CacheError(f"shard {path}: scenes with different horizons {sorted(steps)} cannot share a shard")
    arrays: dict[str, np.ndarray] = {
        "__format_version__": np.asarray([FORMAT_VERSION], np.int64),
        "scene_id": _str_array(s.scene_id for s in scenes),
        "source": _str_array(s.source for s in scenes),
        "city": _str_array(s.city for s in scenes),
        "dt": np.asarray([s.dt for s in scenes], np.float64),
        "num_history": np.asarray([s.num_history for s in scenes], np.int64),
        "num_future": np.asarray([s.num_future for s in scenes], np.int64),
        "agent_offset": _offsets([len(s.agents) for s in scenes]),
        "lane_offset": _offsets([len(s.lanes) for s in scenes]),
        "polyline_offset": _offsets([len(s.lanes.polyline_id) for s in scenes]),
    }
    for k in AGENT_FIELDS:
        vals = [getattr(s.agents, k) for s in scenes]
        arrays[f"agents.{k}"] = _str_array(np.concatenate(vals)) if k == "track_id" else np.concatenate(vals)
    for k in LANE_FIELDS:
        arrays[f"lanes.{k}"] = np.concatenate([getattr(s.lanes, k) for s in scenes])
    arrays["lanes.polyline_id"] = _str_array(np.concatenate([s.lanes.polyline_id for s in scenes]))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


#: numpy dtype kind of every stored array ("U" text, "b" bool, "i" integer, "f" float)
_KINDS = {
    "scene_id": "U", "source": "U", "city": "U", "dt": "f", "num_history": "i", "num_future": "i",
    "agent_offset": "i", "lane_offset": "i", "polyline_offset": "i",
    "agents.track_id": "U", "agents.object_type": "i", "agents.is_focal": "b", "agents.is_scored": "b",
    "agents.is_av": "b", "agents.position": "f", "agents.heading": "f", "agents.heading_valid": "b",
    "agents.valid": "b", "lanes.start": "f", "lanes.end": "f", "lanes.is_intersection": "b",
    "lanes.has_traffic_control": "b", "lanes.turn_direction": "i", "lanes.lane_type": "i",
    "lanes.polyline_index": "i", "lanes.polyline_id": "U",
}
_PER_SCENE = ("scene_id", "source", "city", "dt", "num_history", "num_future")


def _bad(path: Path, what: str) -> CacheError:
    return CacheError(f"shard {path} is corrupt: {what}; delete it and rerun the preparation")


def _open_npz(path: Path):
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise CacheError(f"shard {path} does not exist") from None
    except IsADirectoryError:
        raise CacheError(f"shard {path} is a folder, not a shard file") from None
    except ValueError as e:
        if "pickle" in str(e):  # a raw pickle, never loaded
            raise CacheError(f"shard {path} holds pickled data, which fimp never loads; delete it and rerun "
                             "the preparation") from None
        raise CacheError(f"shard {path} is unreadable (not a .npz archive); delete it and rerun the preparation") from None
    except Exception as e:  # zipfile / OS errors from a truncated or foreign file
        raise CacheError(f"shard {path} is unreadable ({type(e).__name__}); delete it and rerun the preparation") from None


def _load_arrays(path: Path, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """The arrays of a shard (all, or ``keys``), after the format stamp check; one-line errors."""
    z = _open_npz(path)
    try:
        with z:
            if "__format_version__" not in z.files:
                raise StaleCacheError(f"shard {path} has no format stamp; rebuild the cache")
            try:
                version = int(np.asarray(z["__format_version__"]).reshape(-1)[0])
            except (ValueError, TypeError, IndexError):
                raise _bad(path, "unreadable format stamp") from None
            if version != FORMAT_VERSION:
                raise StaleCacheError(
                    f"shard {path} has cache format {version}, this fimp reads {FORMAT_VERSION}; rebuild the cache"
                )
            want = list(_KINDS) if keys is None else list(keys)
            missing = [k for k in want if k not in z.files]
            if missing:
                raise _bad(path, f"array {missing[0]!r} is missing")
            d = {}
            for k in want:
                try:
                    d[k] = z[k]
                except ValueError as e:
                    if "pickle" in str(e):
                        raise CacheError(f"shard {path}: array {k!r} holds pickled objects, which fimp never "
                                         "loads; delete the shard and rerun the preparation") from None
                    raise _bad(path, f"array {k!r} is unreadable") from None
                except Exception as e:  # truncated member, bad CRC, ...
                    raise _bad(path, f"array {k!r} is unreadable ({type(e).__name__})") from None
    except CacheError:
        raise
    except Exception as e:  # closing a broken archive
        raise _bad(path, type(e).__name__) from None
    for k, arr in d.items():
        kind = _KINDS.get(k)
        if kind is not None and arr.dtype.kind != kind and not (kind == "i" and arr.dtype.kind == "u"):
            raise _bad(path, f"array {k!r} has dtype {arr.dtype}, expected {dict(U='text', b='bool', i='int', f='float')[kind]}")
    return d


def _check_offsets(path: Path, d: dict[str, np.ndarray], name: str, rows: int, n: int) -> np.ndarray:
    off = d[name]
    if off.shape != (n + 1,) or off[0] != 0 or off[-1] != rows or (np.diff(off) < 0).any():
        raise _bad(path, f"{name} does not split the {rows} rows into {n} scenes")
    return off


def read_shard(path: str | Path, expected: int | None = None) -> list[Scene]:
    """Read every scene of a shard (exactly as written), checking it on the way.

    Every array must be present with its dtype, the offsets must split the rows into the
    shard's scenes, and every scene must pass :meth:`Scene.validate`; anything else raises a
    :class:`CacheError` naming the shard (and scene). ``expected``: the scene count the
    manifest lists for this shard (a mismatch is an error, never a silently shorter split).
    """
    path = Path(path)
    d = _load_arrays(path)
    n = len(d["scene_id"])
    if d["scene_id"].ndim != 1 or any(d[k].shape != (n,) for k in _PER_SCENE):
        raise _bad(path, "the per-scene arrays have different lengths")
    if expected is not None and n != expected:
        raise CacheError(f"shard {path} holds {n} scenes but the manifest lists {expected}; rerun the preparation")
    na = len(d["agents.track_id"])
    if any(len(d[f"agents.{k}"]) != na for k in AGENT_FIELDS):
        raise _bad(path, "the agent arrays have different lengths")
    nl = len(d["lanes.start"])
    if any(len(d[f"lanes.{k}"]) != nl for k in LANE_FIELDS):
        raise _bad(path, "the lane arrays have different lengths")
    ao = _check_offsets(path, d, "agent_offset", na, n)
    lo = _check_offsets(path, d, "lane_offset", nl, n)
    po = _check_offsets(path, d, "polyline_offset", len(d["lanes.polyline_id"]), n)
    scenes = []
    for i in range(n):
        a0, a1, l0, l1, p0, p1 = ao[i], ao[i + 1], lo[i], lo[i + 1], po[i], po[i + 1]
        agents = AgentTracks(**{k: d[f"agents.{k}"][a0:a1] for k in AGENT_FIELDS})
        lanes = LaneSegments(
            **{k: d[f"lanes.{k}"][l0:l1] for k in LANE_FIELDS},
            polyline_id=d["lanes.polyline_id"][p0:p1],
        )
        scene = Scene(
            scene_id=str(d["scene_id"][i]),
            source=str(d["source"][i]),
            city=str(d["city"][i]),
            dt=float(d["dt"][i]),
            num_history=int(d["num_history"][i]),
            num_future=int(d["num_future"][i]),
            agents=agents,
            lanes=lanes,
        )
        try:
            scene.validate()
        except (SceneError, ValueError, IndexError) as e:
            raise CacheError(f"shard {path}: {e}; delete the shard and rerun the preparation") from None
        scenes.append(scene)
    return scenes


def _shard_num_scenes(path: Path) -> int:
    d = _load_arrays(path, ["scene_id"])
    return int(len(d["scene_id"]))


class CacheWriter:
    """Writes a cache folder shard by shard, resumable.

    Usage::

        w = CacheWriter(out, source="av2", num_history=50, num_future=60)
        for key, scenes in work:
            if not w.has_shard(key):
                w.write(key, scenes)
        w.finalize(extra={"split": "train"})

    A manifest of another format version makes the writer delete the old shards first
    (``rebuild_stale=True``) instead of mixing formats.
    """

    def __init__(
        self,
        root: str | Path,
        source: str,
        num_history: int,
        num_future: int,
        rebuild_stale: bool = True,
    ) -> None:
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            # a fresh O_EXCL name: a planted ".fimp-write-test" symlink can never be followed
            fd, probe = tempfile.mkstemp(prefix=".fimp-write-test-", dir=self.root)
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            raise CacheError(f"cannot write to output folder {self.root}: {e.strerror or e}") from None
        self.source, self.num_history, self.num_future = source, num_history, num_future
        # leftovers of a killed writer
        for pattern in (".shard-*.tmp", f".{MANIFEST}.*.tmp"):
            for tmp in self.root.glob(pattern):
                tmp.unlink(missing_ok=True)
        man = self.root / MANIFEST
        if man.exists():
            try:
                m = json.loads(man.read_text())
                stale = m.get("format_version") != FORMAT_VERSION
                mismatch = (m.get("num_history"), m.get("num_future")) != (num_history, num_future)
            except (json.JSONDecodeError, OSError):
                stale, mismatch = True, False
            if mismatch:
                raise CacheError(
                    f"{self.root} holds a cache with horizons {m.get('num_history')}/{m.get('num_future')}, "
                    f"not {num_history}/{num_future}; use another output folder"
                )
            if stale:
                if not rebuild_stale:
                    raise StaleCacheError(f"{self.root} holds a cache of another format version")
                self.clear()

    def clear(self) -> None:
        for p in self.root.glob("shard-*.npz"):
            p.unlink()
        (self.root / MANIFEST).unlink(missing_ok=True)

    def shard_path(self, key: str) -> Path:
        return self.root / f"shard-{key}.npz"

    def has_shard(self, key: str) -> bool:
        """True when shard ``key`` is complete and of this format (a stale one is deleted)."""
        p = self.shard_path(key)
        if not p.exists():
            return False
        try:
            _shard_num_scenes(p)
            return True
        except CacheError:
            p.unlink(missing_ok=True)
            return False
        except Exception:
            p.unlink(missing_ok=True)
            return False

    def write(self, key: str, scenes: list[Scene]) -> Path:
        for s in scenes:
            if (s.num_history, s.num_future) != (self.num_history, self.num_future):
                raise CacheError(
                    f"scene {s.scene_id}: horizons {s.num_history}/{s.num_future} do not match the cache "
                    f"({self.num_history}/{self.num_future})"
                )
        return write_shard(self.shard_path(key), scenes)

    def finalize(self, extra: dict | None = None) -> dict:
        """Write the manifest listing every shard present; returns it."""
        shards = []
        first: dict[str, str] = {}
        for p in sorted(self.root.glob("shard-*.npz")):
            ids = [str(x) for x in _load_arrays(p, ["scene_id"])["scene_id"]]
            for sid in ids:
                # two scenes with one id (a copied AV2 scenario folder, say) would be counted twice by
                # eval and collapse into one by submit: refuse the cache instead
                if sid in first:
                    raise CacheError(f"{self.root}: scene id {sid!r} occurs twice ({first[sid]} and {p.name}); "
                                     "remove the duplicate input and rerun")
                first[sid] = p.name
            shards.append({"file": p.name, "num_scenes": len(ids)})
        manifest = {
            "format": _FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "source": self.source,
            "num_history": self.num_history,
            "num_future": self.num_future,
            "num_scenes": sum(s["num_scenes"] for s in shards),
            "shards": shards,
            "extra": extra or {},
        }
        atomic_write_text(self.root / MANIFEST, json.dumps(manifest, indent=2))
        return manifest


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def read_manifest(man: Path) -> dict:
    """The checked ``manifest.json`` of a cache: a JSON object of this format with its horizons and
    a list of shards, each a plain file name inside the cache (never an absolute path or one with
    ``..``) and a scene count that add up to ``num_scenes``. Raises :class:`CacheError`."""
    try:
        m = json.loads(man.read_text())
    except UnicodeDecodeError:
        raise CacheError(f"{man} is corrupt (not UTF-8 text); rerun the preparation") from None
    except json.JSONDecodeError as e:
        raise CacheError(f"{man} is corrupt ({e}); rerun the preparation") from None
    except OSError as e:
        raise CacheError(f"{man} cannot be read ({e.strerror or e})") from None
    if not isinstance(m, dict) or m.get("format") != _FORMAT_NAME:
        raise CacheError(f"{man} is not a fimp cache manifest")
    if m.get("format_version") != FORMAT_VERSION:
        raise StaleCacheError(
            f"{man.parent} was written with cache format {m.get('format_version')}, this fimp reads "
            f"{FORMAT_VERSION}; rerun the preparation to rebuild it"
        )
    for key in ("source", "num_history", "num_future", "num_scenes", "shards"):
        if key not in m:
            raise CacheError(f"{man} is corrupt: no {key!r} entry; rerun the preparation")
    if not isinstance(m["source"], str) or not all(_is_int(m[k]) and m[k] >= 1 for k in ("num_history", "num_future")):
        raise CacheError(f"{man} is corrupt: source must be text and num_history / num_future positive integers")
    shards = m["shards"]
    if not isinstance(shards, list):
        raise CacheError(f"{man} is corrupt: 'shards' must be a list")
    for k, sh in enumerate(shards):
        if not isinstance(sh, dict) or not isinstance(sh.get("file"), str) or not _is_int(sh.get("num_scenes")) \
                or sh["num_scenes"] < 0:
            raise CacheError(f"{man} is corrupt: shard entry {k} needs a 'file' name and a 'num_scenes' count >= 0")
        name = sh["file"]
        if name in ("", ".", "..") or Path(name).name != name or "\\" in name or "\0" in name:
            raise CacheError(f"{man}: shard entry {k} names {name!r}; a shard must be a file inside the cache "
                             "folder (no absolute path, no '..', no sub-folder)")
    total = sum(sh["num_scenes"] for sh in shards)
    if not _is_int(m["num_scenes"]) or m["num_scenes"] != total:
        raise CacheError(f"{man} is corrupt: num_scenes is {m['num_scenes']!r} but its shards list {total} scenes; "
                         "rerun the preparation")
    return m


@dataclass(frozen=True)
class _Loc:
    shard: int
    local: int


class SceneCache:
    """Read access to a prepared cache folder: ``len(cache)``, ``cache[i] -> Scene``.

    Decoded shards are kept in a small LRU (``max_shards_in_memory``), so memory stays bounded
    for any split size. Random access across many shards decodes a shard per access; use
    :meth:`shard_ranges` to group indices by shard (the data module's sampler does).
    """

    def __init__(self, root: str | Path, max_shards_in_memory: int = 4) -> None:
        self.root = Path(root)
        man = self.root / MANIFEST
        if not self.root.is_dir():
            raise CacheError(f"{self.root} is not a folder")
        if not man.exists():
            raise CacheError(
                f"{self.root} has no {MANIFEST}: it is not a prepared fimp cache "
                "(run `fimp data prepare` or `fimp data sim`, or the preparation was interrupted: rerun it)"
            )
        m = read_manifest(man)
        self.manifest = m
        self.source: str = m["source"]
        self.num_history: int = int(m["num_history"])
        self.num_future: int = int(m["num_future"])
        self.shard_files = [self.root / s["file"] for s in m["shards"]]
        self._counts = [int(s["num_scenes"]) for s in m["shards"]]
        self._offsets = _offsets(self._counts)
        self._lru: OrderedDict[int, list[Scene]] = OrderedDict()
        self._max = max(1, max_shards_in_memory)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def shard_ranges(self) -> list[range]:
        """Global index range of each shard."""
        return [range(int(a), int(b)) for a, b in zip(self._offsets[:-1], self._offsets[1:], strict=True)]

    def _locate(self, i: int) -> _Loc:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"scene index {i} out of range for a cache of {len(self)} scenes")
        s = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return _Loc(s, i - int(self._offsets[s]))

    def load_shard(self, shard: int) -> list[Scene]:
        if shard in self._lru:
            self._lru.move_to_end(shard)
            return self._lru[shard]
        scenes = read_shard(self.shard_files[shard], expected=self._counts[shard])
        self._lru[shard] = scenes
        while len(self._lru) > self._max:
            self._lru.popitem(last=False)
        return scenes

    def __getitem__(self, i: int) -> Scene:
        loc = self._locate(i)
        return self.load_shard(loc.shard)[loc.local]

    def __iter__(self) -> Iterator[Scene]:
        for s in range(len(self.shard_files)):
            yield from self.load_shard(s)

    def find(self, scene_id: str) -> Scene:
        """The scene with this id (linear scan over shards)."""
        for scene in self:
            if scene.scene_id == scene_id:
                return scene
        raise KeyError(f"scene {scene_id!r} is not in the cache {self.root}")
