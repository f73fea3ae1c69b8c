"""A corrupt cache is a one-line CacheError naming the file (and scene), never a traceback or a
silently different split (issue 12 items 5, 6 and 8: shards, manifests, pickles)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from fimp.cli import main
from fimp.data.cache import CacheError, CacheWriter, SceneCache, read_shard
from fimp.data.scene import MAX_ABS_COORDINATE, SceneError
from fimp.data.synthetic import make_synthetic_scene


def _cache(root: Path, shards: int = 1, per_shard: int = 3) -> Path:
    w = CacheWriter(root, "synthetic", 5, 6)
    for s in range(shards):
        w.write(f"{s:03d}", [make_synthetic_scene(num_agents=4, num_lanes=8, num_history=5, num_future=6,
                                                  seed=10 * s + i, scene_id=f"s{s}-{i}") for i in range(per_shard)])
    w.finalize()
    return root


def _rewrite(shard: Path, **changes) -> None:
    """Rewrite a shard with some arrays replaced (None deletes one)."""
    with np.load(shard, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            del d[k.replace("__", ".")]
        else:
            d[k.replace("__", ".")] = v
    with open(shard, "wb") as f:
        np.savez(f, **d)


def _read_all(root: Path) -> None:
    list(SceneCache(root))


@pytest.fixture
def cache(tmp_path):
    return _cache(tmp_path / "c")


def _shard(root: Path) -> Path:
    return root / "shard-000.npz"


def test_raw_pickle_shard_is_refused_naming_the_file(cache):
    _shard(cache).write_bytes(pickle.dumps({"scene_id": ["x"]}))
    with pytest.raises(CacheError, match=r"shard .*shard-000.npz holds pickled data, which fimp never loads"):
        _read_all(cache)


def test_pickled_array_inside_a_shard_is_refused_naming_file_and_array(cache):
    with np.load(_shard(cache), allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["agents.track_id"] = np.asarray([object()] * len(d["agents.track_id"]), dtype=object)
    with open(_shard(cache), "wb") as f:
        np.savez(f, **d)
    with pytest.raises(CacheError, match=r"shard-000.npz: array 'agents.track_id' holds pickled objects"):
        _read_all(cache)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"agents__valid": None}, r"array 'agents.valid' is missing"),
        ({"agents__valid": np.zeros((3, 3), np.int64)}, r"'agents.valid' has dtype int64, expected bool"),
        ({"agent_offset": np.asarray([0, 5, 2, 12])}, r"agent_offset does not split"),
        ({"lane_offset": np.asarray([0, 1])}, r"lane_offset does not split"),
        ({"dt": np.asarray([0.1, 0.1])}, r"per-scene arrays have different lengths"),
        ({"agents__is_focal": np.zeros(12, bool)}, r"scene s0-0: expected exactly one focal agent"),
    ],
)
def test_corrupt_shard_arrays_are_one_line_errors(cache, change, message):
    _rewrite(_shard(cache), **change)
    with pytest.raises(CacheError, match=message) as e:
        _read_all(cache)
    assert "shard-000.npz" in str(e.value) and "\n" not in str(e.value)


def test_wrong_position_shape_is_reported(cache):
    with np.load(_shard(cache), allow_pickle=False) as z:
        pos = z["agents.position"]
    _rewrite(_shard(cache), agents__position=pos[:, :-1])
    with pytest.raises(CacheError, match=r"scene s0-0: agents.position has shape"):
        _read_all(cache)


def test_far_away_positions_are_refused_by_validate(cache):
    scene = SceneCache(cache)[0]
    scene.agents.position[1, 2] = (1e300, 0.0)
    with pytest.raises(SceneError, match=r"scene s0-0: track \S+ at step 2 is at \(1e\+300, 0\), outside"):
        scene.validate()
    scene.agents.position[1, 2] = (0.0, -2 * MAX_ABS_COORDINATE)
    with pytest.raises(SceneError, match="outside"):
        scene.validate()


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def _write_manifest(root: Path, m) -> None:
    (root / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: [m], r"is not a fimp cache manifest"),
        (lambda m: {k: v for k, v in m.items() if k != "shards"}, r"no 'shards' entry"),
        (lambda m: {**m, "shards": "x"}, r"'shards' must be a list"),
        (lambda m: {**m, "num_scenes": m["num_scenes"] + 5}, r"num_scenes is 8 but its shards list 3 scenes"),
        (lambda m: {**m, "shards": [{"file": "shard-000.npz"}]}, r"shard entry 0 needs a 'file' name and a 'num_scenes'"),
        (lambda m: {**m, "shards": [{"file": "/etc/passwd", "num_scenes": 3}]}, r"names '/etc/passwd'; a shard must be a file inside"),
        (lambda m: {**m, "shards": [{"file": "../other/shard-000.npz", "num_scenes": 3}]}, r"no '\.\.'"),
    ],
)
def test_bad_manifests_are_one_line_errors(cache, edit, message):
    _write_manifest(cache, edit(_manifest(cache)))
    with pytest.raises(CacheError, match=message):
        _read_all(cache)


def test_manifest_count_below_the_shards_real_count_is_detected(cache):
    """Used to drop the extra scenes silently."""
    m = _manifest(cache)
    m["shards"][0]["num_scenes"] = 2
    m["num_scenes"] = 2
    _write_manifest(cache, m)
    with pytest.raises(CacheError, match=r"holds 3 scenes but the manifest lists 2"):
        _read_all(cache)


def test_read_shard_checks_the_expected_count(cache):
    assert len(read_shard(_shard(cache), expected=3)) == 3
    with pytest.raises(CacheError, match="holds 3 scenes but the manifest lists 4"):
        read_shard(_shard(cache), expected=4)


def test_inspect_of_a_pickled_shard_is_a_one_line_cli_error(cache, capsys):
    _shard(cache).write_bytes(pickle.dumps([1, 2, 3]))
    assert main(["data", "inspect", str(cache)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fimp data: error:") or err.startswith("fimp data inspect: error:") or "error:" in err
    assert "shard-000.npz" in err and "pickled" in err and "Traceback" not in err and len(err.splitlines()) == 1
