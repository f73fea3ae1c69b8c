"""The variants of the ablation study: one table, the paper's numbers written once.

Each :class:`Variant` is one trained model (or the constant-velocity baseline) and carries its
model switch relative to the full FIMP and the paper's Argoverse 1 validation numbers. The
paper's Tables I-III (:data:`TABLES`) only list which variant each row is, under the row label
of that table; their numbers come from :data:`VARIANTS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .common import AblationError

__all__ = ["Variant", "VARIANTS", "TABLES", "CORE", "ALL", "PRIORITY", "HEADLINE", "variant_names",
           "variant_model_config", "config_diff"]


@dataclass(frozen=True)
class Variant:
    """One row of the ablation tables.

    Attributes:
        name: key in ablations.json.
        overrides: FIMPConfig fields that differ from the full FIMP (the ablation switch).
        label: row label in the core comparison.
        paper: the paper's Argoverse 1 validation (minFDE, minADE) of this row, if it has one.
        trained: False for the constant-velocity baseline.
    """

    name: str
    overrides: dict[str, Any] = field(default_factory=dict)
    label: str = ""
    paper: tuple[float, float] | None = None
    trained: bool = True


_NO_FUT = {"future_agent_agent": False, "future_agent_lane": False}
VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("constant_velocity", label="constant velocity (last history displacement)", trained=False),
        # Table I: which interactions (history A-L is always on)
        Variant("al_only", {"history_agent_agent": False, **_NO_FUT}, "A-L only", (1.17, 0.74)),
        Variant("no_future_interaction", dict(_NO_FUT), "A-L + history A-A (no future interaction)", (0.97, 0.67)),
        Variant("al_future_aa", {"history_agent_agent": False, "future_agent_lane": False},
                "A-L + future A-A", (0.93, 0.65)),
        Variant("no_future_lane", {"future_agent_lane": False}, "A-L + history A-A + future A-A", (0.92, 0.65)),
        Variant("fimp", {}, "full FIMP (+ future A-L; affinity top-10, Z = 5)", (0.92, 0.64)),
        # not in the paper: the same network, trained with fimp's optional auxiliary affinity loss
        Variant("fimp_aux", {"affinity_aux_weight": 1.0},
                "full FIMP + auxiliary affinity loss (fimp option, not in the paper)"),
        # Table II: how future partners are matched
        Variant("radius_50", {"matching": "radius", "match_radius": 50.0}, "radius 50 m", (0.96, 0.66)),
        Variant("radius_100", {"matching": "radius", "match_radius": 100.0}, "radius 100 m", (0.95, 0.66)),
        Variant("nearest_5", {"matching": "nearest", "top_k": 5}, "nearest 5 (current distance)", (0.96, 0.67)),
        Variant("nearest_10", {"matching": "nearest", "top_k": 10}, "nearest 10 (current distance)", (0.96, 0.66)),
        Variant("affinity_5", {"top_k": 5}, "affinity top-5", (0.93, 0.65)),
        Variant("affinity_20", {"top_k": 20}, "affinity top-20", (0.93, 0.64)),
        # Table III: number of interaction zones
        Variant("zones_3", {"num_zones": 3}, "Z = 3", (0.94, 0.65)),
        Variant("zones_6", {"num_zones": 6}, "Z = 6", (0.92, 0.65)),
        Variant("zones_10", {"num_zones": 10}, "Z = 10", (0.94, 0.65)),
    )
}

#: table -> (row label in that table, variant name); full FIMP is the reference row of every table
_TABLE_ROWS: dict[str, list[tuple[str, str]]] = {
    "I (interactions)": [
        ("A-L only", "al_only"),
        ("+ history A-A", "no_future_interaction"),
        ("A-L + future A-A", "al_future_aa"),
        ("+ both", "no_future_lane"),
        ("+ future A-L (full FIMP)", "fimp"),
    ],
    "II (future matching)": [
        ("radius 50", "radius_50"),
        ("radius 100", "radius_100"),
        ("nearest 5", "nearest_5"),
        ("nearest 10", "nearest_10"),
        ("affinity 5", "affinity_5"),
        ("affinity 10 (full FIMP)", "fimp"),
        ("affinity 20", "affinity_20"),
    ],
    "III (zones)": [
        ("Z = 3", "zones_3"),
        ("Z = 5 (full FIMP)", "fimp"),
        ("Z = 6", "zones_6"),
        ("Z = 10", "zones_10"),
    ],
}
#: table -> (row label, variant name, the variant's paper (minFDE, minADE))
TABLES: dict[str, list[tuple[str, str, tuple[float, float] | None]]] = {
    title: [(label, name, VARIANTS[name].paper) for label, name in rows] for title, rows in _TABLE_ROWS.items()
}

CORE = ("constant_velocity", "no_future_interaction", "nearest_10", "fimp", "fimp_aux")
ALL = tuple(VARIANTS)
#: job order: the headline variants first (so a cut-short run still has them for every seed)
PRIORITY = ("fimp", "no_future_interaction", "fimp_aux", "nearest_10")
#: variants trained for every seed before any other variant
HEADLINE = PRIORITY[:3]


def variant_names(tables: str) -> list[str]:
    """Variants of ``--tables core`` or ``--tables all``."""
    if tables == "core":
        return list(CORE)
    if tables == "all":
        return list(ALL)
    raise AblationError(f"--tables must be 'core' or 'all', got {tables!r}")


def variant_model_config(name: str, model_section: dict, num_history: int = 20, num_future: int = 30) -> dict:
    """The FIMPConfig dict of a variant: the benchmark's ``model:`` section plus its switch."""
    from fimp.train.module import resolve_model_config

    v = VARIANTS[name]
    if not v.trained:
        raise AblationError(f"{name} is not a trained model")
    return resolve_model_config({**model_section, **v.overrides}, num_history, num_future)


def config_diff(a: dict, b: dict) -> dict[str, tuple[Any, Any]]:
    """Keys whose values differ between two flat dicts: key -> (a value, b value)."""
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}
