"""Shared pieces of the ablation benchmark: default locations, the error type, result paths, JSON."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
ENTRY = ROOT / "benchmarks" / "ablations.py"
DEFAULT_CONFIG = ROOT / "configs" / "fimp-sim-bench.yaml"
DEFAULT_DATA = ROOT / "data" / "sim-bench"
DEFAULT_OUT = ROOT / "benchmarks" / "results"
DEFAULT_DOCS = ROOT / "docs" / "results.md"


class AblationError(ValueError):
    """Bad input (missing data, inconsistent old results); printed as one line."""


@dataclass(frozen=True)
class Paths:
    """Where the results of one benchmark live under OUT (``benchmarks/results``)."""

    out: Path

    @property
    def jobs(self) -> Path:
        """One result file per (variant, seed), the cached analyses and the logs."""
        return self.out / "ablations"

    @property
    def runs(self) -> Path:
        """Training runs (checkpoints, logs) and the pinned code; ignored by git."""
        return self.jobs / "runs"

    @property
    def summary(self) -> Path:
        return self.out / "ablations.json"

    def result(self, name: str, seed: int) -> Path:
        return self.jobs / f"{name}-s{seed}.json"

    def run_dir(self, name: str, seed: int) -> Path:
        return self.runs / f"{name}-s{seed}"

    def checkpoint(self, name: str, seed: int) -> Path:
        """The weights at the end of the budget (evaluated on the test split)."""
        return self.run_dir(name, seed) / "final.ckpt"


def clean(v: Any) -> Any:
    """JSON-safe copy: non-finite floats become None (recursively)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: clean(x) for k, x in v.items()}
    if isinstance(v, list):
        return [clean(x) for x in v]
    return v


def atomic_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically (a killed run leaves the old file or none)."""
    from fimp.data.cache import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def write_results(out: Path, name: str, res: dict, render: Any) -> None:
    """``OUT/NAME.json`` (with the machine, one torch thread) and ``OUT/NAME.md`` (``render(res)``, which may read
    the machine) of an analysis benchmark; prints the table."""
    from fimp.commands.bench import machine_description
    from fimp.data.cache import atomic_write_text

    res["machine"] = f"{machine_description()}, 1 torch thread"
    out.mkdir(parents=True, exist_ok=True)
    atomic_json(out / f"{name}.json", clean(res))
    md = render(res)
    atomic_write_text(out / f"{name}.md", md)
    print(md)
    print(f"wrote {out / name}.json and .md")


def rel(path: str | Path) -> str:
    """A path relative to the repository when it lies inside it."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)
