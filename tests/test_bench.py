"""`fimp bench` writes the JSON the benchmark interface promises (tiny sizes, no timing asserted)."""

from __future__ import annotations

import json

import pytest
import torch

from fimp.cli import main


def test_bench_cli_writes_promised_json(tmp_path):
    n = torch.get_num_threads()
    out = tmp_path / "r.json"
    try:
        rc = main(
            [
                "bench", "--preset", "small", "--agents", "4", "--lanes", "20", "--batch", "2", "--threads", "1",
                "--train-batch", "2", "--train-runs", "1", "--runs", "2", "--warmup", "1",
                "--set", "hidden=16", "--set", "heads=4", "--no-malloc-tune", "--json", str(out), "--quiet",
            ]
        )
    finally:
        torch.set_num_threads(n)
    assert rc == 0
    r = json.loads(out.read_text())
    for key in ("latency_ms", "train_step_ms", "params", "preset", "agents", "lanes", "batch", "threads",
                "torch_version", "machine", "peak_memory_mb"):
        assert key in r, key
    assert r["latency_ms"]["median"] > 0 and r["latency_ms"]["p90"] >= r["latency_ms"]["median"] * 0.999
    assert r["train_step_ms"]["median"] > 0
    assert (r["preset"], r["agents"], r["lanes"], r["batch"], r["threads"]) == ("small", 4, 20, 2, 1)
    assert r["overrides"] == {"hidden": 16, "heads": 4} and r["malloc_tuned"] is False


@pytest.mark.parametrize("args", [["--preset", "huge"], ["--agents", "0"], ["--set", "hiden=3"]])
def test_bench_cli_refuses_bad_input(args, capsys):
    assert main(["bench", "--runs", "1", *args]) == 2
    assert "fimp bench: error:" in capsys.readouterr().err
