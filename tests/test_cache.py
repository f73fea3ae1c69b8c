"""The on-disk scene cache: round trip, format stamp, atomic writes, resume, no pickle, LRU."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

import fimp.data.cache as cache_mod
from fimp.data.cache import (
    FORMAT_VERSION,
    CacheError,
    CacheWriter,
    SceneCache,
    StaleCacheError,
    atomic_write_text,
    read_shard,
    write_shard,
)
from fimp.data.scene import LaneSegments, Scene
from fimp.data.synthetic import make_synthetic_scene


def _av2_like(seed: int) -> Scene:
    """A synthetic scene with AV2-style ids: 'AV', numeric strings, uuid-like scene and lane ids."""
    s = make_synthetic_scene(num_agents=7, num_lanes=30, num_history=5, num_future=6, seed=seed, with_heading=True)
    s.scene_id = f"0a1b2c3d-{seed:04d}-4e5f-8a9b-{seed:012x}"
    s.source, s.city = "av2", "PIT"
    ids = ["AV" if av else str(1000 + 37 * i) for i, av in enumerate(s.agents.is_av)]
    ids[-1] = "vehicle_ünïcode_long_identifier_" + str(seed)
    s.agents.track_id = np.asarray(ids)
    s.lanes.polyline_id = np.asarray([f"{1234567 + k}" for k in range(len(s.lanes.polyline_id))])
    return s


def _scenes(n: int = 3, start: int = 0) -> list[Scene]:
    out = [_av2_like(start + i) for i in range(n)]
    out[-1].lanes = LaneSegments.empty()  # a scene without lanes survives too
    return out


def test_shard_round_trip_is_exact(tmp_path: Path):
    scenes = _scenes(4)
    p = write_shard(tmp_path / "shard-a.npz", scenes)
    back = read_shard(p)
    assert len(back) == 4
    for a, b in zip(scenes, back, strict=True):
        assert a.equals(b), a.scene_id
        assert b.agents.track_id.dtype.kind == "U"
        assert b.agents.position.dtype == np.float64 and b.agents.heading.dtype == np.float32
        assert b.agents.object_type.dtype == np.int8 and b.lanes.polyline_index.dtype == np.int32
    assert back[0].agents.track_id[1] == "AV"
    assert back[0].agents.track_id[-1].startswith("vehicle_ünïcode")
    # equals is not vacuous
    back[1].agents.valid[2, 1] = ~back[1].agents.valid[2, 1]
    assert not scenes[1].equals(back[1])


def test_files_load_without_pickle(tmp_path: Path):
    p = write_shard(tmp_path / "shard-a.npz", _scenes(2))
    with np.load(p, allow_pickle=False) as z:
        for k in z.files:
            assert z[k].dtype != object, k
    assert zipfile.is_zipfile(p)


def test_writer_reader_and_manifest(tmp_path: Path):
    w = CacheWriter(tmp_path / "c", source="av2", num_history=5, num_future=6)
    w.write("000", _scenes(3, 0))
    w.write("001", _scenes(2, 10))
    man = w.finalize(extra={"split": "val"})
    assert man["format_version"] == FORMAT_VERSION and man["num_scenes"] == 5
    on_disk = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert on_disk == man and on_disk["extra"] == {"split": "val"}
    c = SceneCache(tmp_path / "c")
    assert len(c) == 5 and c.num_history == 5 and c.num_future == 6 and c.source == "av2"
    assert c.shard_ranges() == [range(0, 3), range(3, 5)]
    expected = _scenes(3, 0) + _scenes(2, 10)
    assert all(a.equals(b) for a, b in zip(expected, list(c), strict=True))
    assert c[4].equals(expected[4]) and c[-1].equals(expected[4])
    assert c.find(expected[3].scene_id).equals(expected[3])
    with pytest.raises(KeyError, match="not in the cache"):
        c.find("nope")
    with pytest.raises(IndexError):
        c[5]


def test_stale_manifest_and_shard_are_detected(tmp_path: Path):
    root = tmp_path / "c"
    w = CacheWriter(root, "sim", 5, 6)
    w.write("000", _scenes(2))
    w.finalize()
    man = json.loads((root / "manifest.json").read_text())
    man["format_version"] = FORMAT_VERSION + 1
    (root / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(StaleCacheError, match="rebuild|rerun"):
        SceneCache(root)
    # a shard written by another version is refused on read
    z = dict(np.load(root / "shard-000.npz", allow_pickle=False))
    z["__format_version__"] = np.asarray([FORMAT_VERSION + 1])
    np.savez(root / "shard-old.npz", **z)
    with pytest.raises(StaleCacheError, match="format"):
        read_shard(root / "shard-old.npz")
    del z["__format_version__"]
    np.savez(root / "shard-nostamp.npz", **z)
    with pytest.raises(StaleCacheError):
        read_shard(root / "shard-nostamp.npz")
    assert issubclass(StaleCacheError, CacheError)
    # a writer on a stale folder rebuilds it (old shards removed), or refuses if asked to
    with pytest.raises(StaleCacheError):
        CacheWriter(root, "sim", 5, 6, rebuild_stale=False)
    CacheWriter(root, "sim", 5, 6)
    assert not list(root.glob("shard-*.npz")) and not (root / "manifest.json").exists()


def test_other_horizons_are_refused(tmp_path: Path):
    w = CacheWriter(tmp_path, "sim", 5, 6)
    w.write("000", _scenes(1))
    w.finalize()
    with pytest.raises(CacheError, match="horizons"):
        CacheWriter(tmp_path, "sim", 20, 30)
    bad = make_synthetic_scene(num_agents=3, num_lanes=5, num_history=4, num_future=6)
    with pytest.raises(CacheError, match="horizons"):
        w.write("001", [bad])
    with pytest.raises(CacheError, match="different horizons"):
        write_shard(tmp_path / "shard-x.npz", [_scenes(1)[0], bad])
    with pytest.raises(CacheError, match="empty"):
        write_shard(tmp_path / "shard-y.npz", [])


def test_missing_or_corrupt_cache_gives_clear_errors(tmp_path: Path):
    with pytest.raises(CacheError, match="no manifest.json"):
        SceneCache(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(CacheError, match="corrupt"):
        SceneCache(tmp_path)
    (tmp_path / "shard-bad.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(CacheError, match="unreadable"):
        read_shard(tmp_path / "shard-bad.npz")
    with pytest.raises(CacheError, match="does not exist"):
        read_shard(tmp_path / "shard-none.npz")


def test_atomic_write_leaves_no_temp_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    write_shard(tmp_path / "shard-a.npz", _scenes(1))
    atomic_write_text(tmp_path / "x.json", "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard-a.npz", "x.json"]

    # a writer killed in the middle of savez: no shard under the final name, no temp file left
    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cache_mod.np, "savez_compressed", boom)
    with pytest.raises(KeyboardInterrupt):
        write_shard(tmp_path / "shard-b.npz", _scenes(1))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard-a.npz", "x.json"]


def test_killed_writer_temp_file_is_cleaned_and_not_a_shard(tmp_path: Path):
    w = CacheWriter(tmp_path, "sim", 5, 6)
    w.write("000", _scenes(1))
    # what a SIGKILL during write_shard leaves behind: a half-written temp file
    tmp = tmp_path / ".shard-001.npz.abc123.tmp"
    tmp.write_bytes(b"PK\x03\x04 half")
    man_tmp = tmp_path / ".manifest.json.xyz.tmp"  # ... or during finalize
    man_tmp.write_text('{"format_versi')
    assert not w.has_shard("001")
    man = w.finalize()
    assert [s["file"] for s in man["shards"]] == ["shard-000.npz"]
    assert len(SceneCache(tmp_path)) == 1
    CacheWriter(tmp_path, "sim", 5, 6)  # a rerun cleans the leftovers
    assert not tmp.exists() and not man_tmp.exists()
    assert len(SceneCache(tmp_path)) == 1


def test_resume_skips_existing_shards(tmp_path: Path):
    w = CacheWriter(tmp_path, "sim", 5, 6)
    w.write("000", _scenes(2))
    mtime = (tmp_path / "shard-000.npz").stat().st_mtime_ns
    # an incomplete/corrupt shard under the final name (e.g. copied by hand) is not trusted
    (tmp_path / "shard-001.npz").write_bytes(b"garbage")
    w2 = CacheWriter(tmp_path, "sim", 5, 6)  # a rerun
    todo = [k for k in ("000", "001", "002") if not w2.has_shard(k)]
    assert todo == ["001", "002"]
    assert not (tmp_path / "shard-001.npz").exists()  # the corrupt one was removed
    for k in todo:
        w2.write(k, _scenes(1, 20 + int(k)))
    assert (tmp_path / "shard-000.npz").stat().st_mtime_ns == mtime
    assert w2.finalize()["num_scenes"] == 4


def test_lru_is_bounded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    w = CacheWriter(tmp_path, "sim", 5, 6)
    for k in range(5):
        w.write(f"{k:03d}", _scenes(1, k))
    w.finalize()
    c = SceneCache(tmp_path, max_shards_in_memory=2)
    reads: list[str] = []
    real = cache_mod.read_shard
    monkeypatch.setattr(cache_mod, "read_shard", lambda p, **kw: reads.append(Path(p).name) or real(p, **kw))
    for i in (0, 1, 0, 2, 3, 4, 4, 0):
        c[i]
        assert len(c._lru) <= 2
    # 0, 1 read; 0 cached; 2 evicts 1; 3 evicts 0; 4 evicts 2; 4 cached; 0 read again
    assert reads == [f"shard-{k:03d}.npz" for k in (0, 1, 2, 3, 4, 0)]
