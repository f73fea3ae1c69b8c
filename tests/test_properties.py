"""Property-based tests (hypothesis) of the readers and the cache: random truncation, byte flips,
column drops and value corruption of the real sample files give a counted skip (DataFileError) or
a clear error (CacheError), never another exception and never a scene that fails validation; a
corrupted shard is an error or reads back exactly as written (issue 12, "what done means")."""

from __future__ import annotations

import io
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is in the test extras: pip install 'fimp[test]'")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from test_argoverse1 import sequence_rows, write_sequence  # noqa: E402

from fimp.data import argoverse1 as av1  # noqa: E402
from fimp.data import argoverse2 as av2  # noqa: E402
from fimp.data.cache import CacheError, read_shard, write_shard  # noqa: E402
from fimp.data.errors import DataFileError  # noqa: E402
from fimp.data.scene import MAX_ABS_COORDINATE  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
AV1_SAMPLE = SHARED / "argoverse1" / "forecasting_sample" / "0.csv"
AV2_SAMPLE = SHARED / "argoverse2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
FAST = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


@pytest.fixture(scope="module")
def work():
    d = Path(tempfile.mkdtemp(prefix="fimp-props-"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _flip(data: bytes, positions: list[int], masks: list[int]) -> bytes:
    b = bytearray(data)
    if not b:
        return data
    for p, m in zip(positions, masks, strict=False):
        b[p % len(b)] ^= m
    return bytes(b)


def _check_scene(scene) -> None:
    scene.validate()  # whatever a reader returns must be a valid scene
    pos = scene.agents.position[scene.agents.valid]
    assert np.isfinite(pos).all() and np.abs(pos).max() <= MAX_ABS_COORDINATE


# ----------------------------------------------------------------------------- AV1 CSV
@pytest.fixture(scope="module")
def av1_csv(work) -> bytes:
    """A full released-format sequence (50 steps); the shared AV1 sample has only two timestamps."""
    return write_sequence(work / "seq.csv", sequence_rows(seed=7)).read_bytes()


def _av1_outcome(path: Path):
    try:
        return av1.load_sequence(path, None)
    except DataFileError as e:
        assert str(path) in str(e) and "\x1b" not in str(e)
        return None


@pytest.mark.parametrize("source", ["generated", "shared"])
@FAST
@given(data=st.data())
def test_av1_reader_survives_truncation_and_byte_flips(work, av1_csv, source, data):
    if source == "shared":
        if not AV1_SAMPLE.is_file():
            pytest.skip(f"the AV1 sample is not at {AV1_SAMPLE}")
        raw = AV1_SAMPLE.read_bytes()
    else:
        raw = av1_csv
    cut = data.draw(st.integers(0, len(raw)))
    pos = data.draw(st.lists(st.integers(0, 10**9), max_size=4))
    masks = data.draw(st.lists(st.integers(1, 255), min_size=len(pos), max_size=len(pos)))
    mutated = _flip(raw[:cut], pos, masks) if cut else b""
    f = work / "av1-mut.csv"
    f.write_bytes(mutated)
    scene = _av1_outcome(f)
    if scene is not None:
        _check_scene(scene)


@FAST
@given(col=st.sampled_from(av1.CSV_COLUMNS), value=st.sampled_from(["nan", "inf", "-1e300", "", "x\x1b[2J", "AGENT", "1e9"]),
       row=st.integers(1, 400))
def test_av1_reader_survives_column_drops_and_value_corruption(work, av1_csv, col, value, row):
    lines = av1_csv.decode().splitlines()
    header = lines[0].split(",")
    k = header.index(col)
    f = work / "av1-col.csv"
    # a dropped column must be reported, never read as another layout
    f.write_text("\n".join(",".join(c for j, c in enumerate(line.split(",")) if j != k) for line in lines) + "\n")
    with pytest.raises(DataFileError, match="missing column"):
        av1.load_sequence(f, None)
    # one corrupted value
    cells = lines[row % (len(lines) - 1) + 1].split(",")
    cells[k] = value
    lines[row % (len(lines) - 1) + 1] = ",".join(cells)
    f.write_text("\n".join(lines) + "\n")
    scene = _av1_outcome(f)
    if scene is not None:
        _check_scene(scene)


# ----------------------------------------------------------------------------- AV2 parquet + map
@pytest.fixture(scope="module")
def av2_dir(work):
    if not AV2_SAMPLE.is_dir():
        pytest.skip(f"the AV2 sample is not at {AV2_SAMPLE}")
    d = work / "av2" / AV2_SAMPLE.name
    shutil.copytree(AV2_SAMPLE, d)
    for f in d.iterdir():
        f.chmod(0o644)
    return d


def _av2_files(d: Path) -> tuple[Path, Path]:
    return d / f"scenario_{d.name}.parquet", d / f"log_map_archive_{d.name}.json"


def _av2_outcome(d: Path):
    try:
        return av2.load_scenario(d)
    except DataFileError as e:
        assert "\x1b" not in str(e)
        return None


@FAST
@given(which=st.sampled_from(["parquet", "map"]), data=st.data())
def test_av2_reader_survives_truncation_and_byte_flips(av2_dir, which, data):
    parquet, js = _av2_files(av2_dir)
    target = parquet if which == "parquet" else js
    original = (AV2_SAMPLE / target.name).read_bytes()
    cut = data.draw(st.integers(0, len(original)))
    pos = data.draw(st.lists(st.integers(0, 10**9), max_size=3))
    masks = data.draw(st.lists(st.integers(1, 255), min_size=len(pos), max_size=len(pos)))
    try:
        target.write_bytes(_flip(original[:cut], pos, masks) if cut else b"")
        scene = _av2_outcome(av2_dir)
        if scene is not None:
            _check_scene(scene)
    finally:
        target.write_bytes(original)


@FAST
@given(col=st.sampled_from(av2.REQUIRED_COLUMNS),
       value=st.sampled_from(["nan", "inf", "1e300", "null", "text"]), row=st.integers(0, 10**6))
def test_av2_reader_survives_column_drops_and_value_corruption(av2_dir, col, value, row):
    import pyarrow as pa
    import pyarrow.parquet as pq

    parquet, _ = _av2_files(av2_dir)
    original = (AV2_SAMPLE / parquet.name).read_bytes()
    table = pq.read_table(io.BytesIO(original))
    try:
        pq.write_table(table.drop_columns([col]), parquet)
        with pytest.raises(DataFileError):
            av2.load_scenario(av2_dir)
        arr = table.column(col).to_pylist()
        i = row % len(arr)
        typ = table.schema.field(col).type
        if value == "null":
            arr[i] = None
        elif pa.types.is_floating(typ):
            arr[i] = float(value) if value != "text" else float("nan")
        elif pa.types.is_integer(typ):
            arr[i] = -(10**9) if value != "null" else None
        elif pa.types.is_boolean(typ):
            arr[i] = not arr[i]
        else:
            arr[i] = "\x1b[2Jcorrupt"
        pq.write_table(table.set_column(table.schema.get_field_index(col), col, pa.array(arr, type=typ)), parquet)
        scene = _av2_outcome(av2_dir)
        if scene is not None:
            _check_scene(scene)
    finally:
        parquet.write_bytes(original)


# ----------------------------------------------------------------------------- the cache
@pytest.fixture(scope="module")
def shard_bytes(work, av2_dir):
    scene = av2.load_scenario(av2_dir)
    path = write_shard(work / "shard-000.npz", [scene])
    return path.read_bytes(), scene


@FAST
@given(data=st.data())
def test_a_corrupted_shard_is_an_error_or_reads_back_exactly(work, shard_bytes, data):
    raw, scene = shard_bytes
    cut = data.draw(st.integers(0, len(raw)))
    pos = data.draw(st.lists(st.integers(0, 10**9), max_size=3))
    masks = data.draw(st.lists(st.integers(1, 255), min_size=len(pos), max_size=len(pos)))
    f = work / "shard-mut.npz"
    f.write_bytes(_flip(raw[:cut], pos, masks))
    try:
        back = read_shard(f, expected=1)
    except CacheError as e:
        assert "shard-mut.npz" in str(e) and "\n" not in str(e)
        return
    # the zip CRCs protect every array: whatever reads back is exactly what was written
    assert len(back) == 1 and back[0].equals(scene)
