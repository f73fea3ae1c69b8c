"""Dataset presets of ``fimp data sim``: how many scenes, how long each simulation runs.

One shard = one random network simulated once: ``warmup_s`` seconds are skipped (the network
starts empty), then ``record_s`` seconds are recorded at 10 Hz and cut into scenes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

__all__ = ["Preset", "PRESETS", "HORIZONS", "get_preset"]

#: (history steps, future steps) at 10 Hz
HORIZONS = {"av1": (20, 30), "av2": (50, 60)}


@dataclass(frozen=True)
class Preset:
    name: str
    scenes: int  # target number of scenes over all splits
    warmup_s: float
    record_s: float
    max_focal_per_window: int = 8
    peds_bikes_share: float = 0.2  # share of networks with sidewalks, crossings, bike lanes
    net_size: str = "normal"  # "normal", "dense" (2-3 lanes, short blocks) or "tiny" (tests)
    split_shares: tuple[float, float, float] = (0.8, 0.1, 0.1)  # train, val, test
    max_segment_length: float = 5.0  # lane centerline resampling (m)
    radius: float = 100.0  # agents and lanes kept around the focal (m)
    max_vehicles: int = 400  # upper bound of the vehicle cap per network (simulation cost)
    density_scale: float = 1.0  # multiplies the vehicles per lane-km the demand aims at (docs/sumo.md §2)
    max_agents: int | None = None  # agents kept per scene: the focal, the AV, then the nearest (None: all)

    def with_scenes(self, scenes: int | None) -> Preset:
        return self if scenes is None else replace(self, scenes=int(scenes))


PRESETS: dict[str, Preset] = {
    # a quick dataset for a first training run on a laptop
    "demo": Preset("demo", scenes=3000, warmup_s=120.0, record_s=150.0),
    # the ablation benchmark: longer recordings amortise the warm-up
    "bench": Preset("bench", scenes=20000, warmup_s=120.0, record_s=300.0),
    # the dense ablation benchmark (issue 15): busier networks, more traffic and a larger radius, so
    # that most scenes hold more than k + 1 = 11 agents and top-k affinity has to choose
    "bench-dense": Preset("bench-dense", scenes=20000, warmup_s=120.0, record_s=300.0, net_size="dense",
                          radius=130.0, max_vehicles=900, density_scale=1.5, max_agents=64),
    # more networks per scene (issue 10): bench's 48 networks give ~430 correlated scenes each and the
    # C = 64 models overfit them; half the recording and half the focal agents per window give ~110
    # scenes per network, so 12 000 scenes come from ~113 networks (2.4x bench's) at 1.5x its cost
    "bench-wide": Preset("bench-wide", scenes=12000, warmup_s=120.0, record_s=150.0, max_focal_per_window=4),
    # for a GPU user: more networks, more scenes
    "large": Preset("large", scenes=100000, warmup_s=150.0, record_s=300.0, max_vehicles=600),
    # tests only (not offered on the command line): 3x3 grids, seconds per shard
    "tiny": Preset("tiny", scenes=24, warmup_s=40.0, record_s=20.0, max_focal_per_window=4, peds_bikes_share=0.0,
                   net_size="tiny"),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
