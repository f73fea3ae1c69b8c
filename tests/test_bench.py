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


def _latency_script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "latency.py"
    spec = importlib.util.spec_from_file_location("latency_bench", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _bench_result(ms: float, cpu: float) -> dict:
    return {"latency_ms": {"median": ms, "p90": ms * 1.1}, "latency_cpu_ms": {"median": cpu, "p90": cpu}, "machine": "m"}


def test_latency_comparison_takes_medians_over_rounds_and_states_the_targets(tmp_path):
    """benchmarks/latency.py --baseline --rounds: medians over the rounds; the rendered section
    says for each issue-13 target whether it is met, growth 200 -> 400 included."""
    lat = _latency_script()
    med = lat._median_of_rounds([_bench_result(10, 5), _bench_result(30, 1), _bench_result(20, 3)])
    assert med["latency_ms"]["median"] == 20 and med["latency_cpu_ms"]["median"] == 3
    assert med["latency_ms"]["p90"] == 11  # the other figures are the first round's
    assert [r["latency_cpu_ms"] for r in med["rounds"]] == [5, 1, 3]
    cpu = {(30, 400): (100, 70), (200, 2000): (1000, 800), (400, 2000): (3000, 1700)}
    rows = [{"agents": a, "lanes": la, "baseline": _bench_result(b, b), "current": _bench_result(c, c)}
            for (a, la), (b, c) in cpu.items()]
    part = {"agents": 30, "lanes": 400, "total_cpu_ms": 100.0, "modules_cpu_ms": {}, "gflop": 4.0}
    (tmp_path / "latency_vs_baseline.json").write_text(json.dumps(
        {"baseline": "commit x", "machine": "m", "loadavg_end": [1, 1, 1], "rounds": 3, "rows": rows,
         "breakdown": [{"baseline": part, "current": part}]}))
    (tmp_path / "latency.md").write_text("# head\n")
    assert lat.render(tmp_path) == 0
    md = (tmp_path / "latency.md").read_text()
    assert md.startswith("# head\n") and "3 alternating rounds per size" in md
    assert "30 agents / 400 lanes: 0.70x (<= 0.6x): **not met**" in md
    assert "200 agents / 2000 lanes: 0.80x (<= 0.83x): met" in md
    assert "| GFLOP per forward (torch.utils.flop_counter) | 4.00 | 4.00 |" in md
    assert "| effective GFLOP/s (GFLOP / total CPU s) | 40 | 40 |" in md
    assert "200 -> 400 agents (2000 lanes): 2.12x (<= 2.00x, linear): **not met** (baseline 3.00x)" in md


def test_latency_op_profile_counts_matrix_flops_and_keeps_the_other_sections(tmp_path):
    """benchmarks/latency.py --ops: FLOPs from the recorded shapes, GFLOP/s in the model and alone,
    its section replaced in place before the comparison section; the sweep keeps every section."""
    lat = _latency_script()
    assert lat._matrix_flops("aten::addmm", [[512], [900, 128], [128, 512], [], []]) == 2 * 900 * 128 * 512
    assert lat._matrix_flops("aten::bmm", [[240, 30, 16], [240, 16, 30]]) == 2 * 240 * 30 * 16 * 30
    sdpa = [[30, 1, 48, 128], [30, 1, 400, 128], [30, 1, 400, 128], [], [], [30, 1, 1, 400], []]
    assert lat._matrix_flops("aten::_scaled_dot_product_flash_attention_for_cpu", sdpa) == 4 * 30 * 48 * 400 * 128
    assert lat._matrix_flops("mkldnn::_linear_pointwise", [[1024, 64], [256, 64], [], [], [], []]) == 2 * 1024 * 64 * 256
    assert lat._matrix_flops("aten::mul", [[3, 3], [3, 3]]) == 0.0
    assert lat._alone_ms("aten::addmm", [[8], [16, 4], [4, 8], [], []], reps=2) > 0.0
    assert lat._alone_ms("aten::baddbmm", [[2, 3, 5], [2, 3, 4], [2, 4, 5], [], []], reps=2) > 0.0
    with pytest.raises(ValueError, match="no stand-alone timing"):
        lat._alone_ms("aten::mul", [[3], [3]])

    size = {"agents": 30, "lanes": 400, "machine": "m", "total_cpu_ms": 100.0, "profiled_cpu_ms": 100.0,
            "ops_per_forward": 1000.0,
            "by_op": {"aten::addmm": {"self_cpu_ms": 60.0, "calls": 100.0, "gflop": 4.8},
                      "aten::copy_": {"self_cpu_ms": 40.0, "calls": 900.0, "gflop": 0.0}},
            "top_matrix_shapes": [{"op": "aten::addmm", "shapes": [[512], [900, 128], [128, 512], [], []], "calls": 7.0,
                                   "self_cpu_ms": 14.0, "gflop": 0.8, "alone_ms_per_call": 1.0,
                                   "in_model_ms_per_call": 2.0}]}
    (tmp_path / "latency_ops.json").write_text(json.dumps({"machine": "m", "loadavg_end": [1, 1, 1], "sizes": [size]}))
    (tmp_path / "latency.md").write_text(f"# head\n\n## by hand\n\ntext\n\n{lat.SECTION}\n## comparison\n")
    for _ in range(2):  # rerendering replaces the section, never duplicates it
        assert lat.render_ops(tmp_path) == 0
    md = (tmp_path / "latency.md").read_text()
    assert md.count(lat.OPS_SECTION) == 1 and md.index("## by hand") < md.index(lat.OPS_SECTION) < md.index(lat.SECTION)
    assert "| `aten::addmm` | 60.0 | 60% | 100 | 4.80 | 80 |" in md
    assert "| all matrix products | 60.0 | 60% | 100 | 4.80 | 80 |" in md
    assert "| everything else | 40.0 | 40% | 900 | - | - |" in md
    assert "| `aten::addmm` | 512 900x128 128x512 | 7 | 2.00 | 1.00 | 57 | 114 |" in md
    kept = lat.sections_after_table(md)
    assert kept.startswith("\n## by hand") and lat.OPS_SECTION in kept and lat.SECTION in kept
    assert lat.sections_after_table("# only a title\n| a |\n") == ""


def test_latency_compile_section_keeps_the_generated_sections_in_order(tmp_path):
    """benchmarks/latency.py --compile: one row per scene call with its ratio to eager; the three
    generated sections of latency.md stay in their order whichever is rewritten last."""
    lat = _latency_script()
    rows = [{"agents": 30, "lanes": 400, "first_call_s": 100.0, "eager_cpu_ms": 120.0, "compiled_cpu_ms": 90.0,
             "max_abs_diff_m": 1e-6}]
    run = {"dynamic": False, "machine": "m", "torch": "t", "rows": rows}
    (tmp_path / "latency_compile.json").write_text(json.dumps({"loadavg_end": [1, 1, 1], "runs": [run]}))
    (tmp_path / "latency.md").write_text(f"# head\n\n## by hand\n\n{lat.SECTION}\n## comparison\n")
    assert lat.render_compile(tmp_path) == 0
    lat.put_section(tmp_path / "latency.md", lat.OPS_SECTION, f"{lat.OPS_SECTION}\n## ops\n")
    assert lat.render_compile(tmp_path) == 0  # rewritten in place, not appended
    md = (tmp_path / "latency.md").read_text()
    assert "| static | 30 | 400 | 100.0 | 120.0 | 90.0 | 0.75x | 1.0e-06 |" in md
    assert [md.count(m) for m in lat.GENERATED] == [1, 1, 1]
    assert md.index("## by hand") < md.index(lat.OPS_SECTION) < md.index(lat.COMPILE_SECTION) < md.index(lat.SECTION)
    assert md.rstrip().endswith("## comparison")


def test_step_matmuls_counts_product_flops_and_renders_what_2x_needs(tmp_path):
    """benchmarks/step_matmuls.py: FLOPs of the dense products from their recorded shapes (the fused
    attention's backward as five products), other ops ignored; the table and the 2x arithmetic."""
    import importlib.util
    import sys
    from pathlib import Path
    from types import SimpleNamespace as Ev

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(bench))
    try:
        spec = importlib.util.spec_from_file_location("step_matmuls_bench", bench / "step_matmuls.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(bench))
    sdpa = "aten::_scaled_dot_product_flash_attention_for_cpu"
    q, k = [7, 1, 48, 64], [7, 1, 300, 64]
    events = [
        Ev(key="aten::mm", input_shapes=[[100, 64], [64, 256]], count=3, self_cpu_time_total=2000.0),
        Ev(key=sdpa, input_shapes=[q, k, k, [], []], count=1, self_cpu_time_total=1000.0),
        Ev(key=sdpa + "_backward", input_shapes=[q, q, k, k, q, [7, 1, 48]], count=2, self_cpu_time_total=4000.0),
        Ev(key="aten::add", input_shapes=[[100, 64], [100, 64]], count=5, self_cpu_time_total=9000.0),
    ]
    flops, ms, per_op = mod.product_flops(events)
    one = 7 * 48 * 300 * 64
    assert per_op["aten::mm"] == [3 * 2 * 100 * 64 * 256, 2.0]
    assert per_op[sdpa] == [4.0 * one, 1.0] and per_op[sdpa + "_backward"] == [2 * 10.0 * one, 4.0]
    assert flops == 3 * 2 * 100 * 64 * 256 + 24.0 * one and ms == 7.0 and "aten::add" not in per_op

    row = {"batches": "synthetic", "width": 64,
           "baseline": {"step_cpu_ms": 5000.0, "products_gflop": 120.0, "products_cpu_ms": 3000.0},
           "current": {"step_cpu_ms": 3000.0, "products_gflop": 80.0, "products_cpu_ms": 1600.0}}
    md = mod._markdown({"machine": "m", "batch_size": 16, "steps": 4, "warmup": 2, "peak_note": "p",
                        "peak_gflops": 80.0, "baseline_label": "commit 75cbeaf", "rows": [row]})
    assert "| synthetic | 64 | commit 75cbeaf | 5000 | 120.0 | 3000 | 40 (50%) | 2000 |" in md
    assert "| synthetic | 64 | this code | 3000 | 80.0 | 1600 | 50 (62%) | 1400 |" in md
    assert ("synthetic, C = 64: target 2500 ms; this code's products take 1600 ms (1000 ms even at the peak), "
            "leaving 900 ms for the rest, which takes 1400 ms now (now 1.67x)") in md
