"""fimp's embedded default dataset: interaction-rich traffic scenes simulated with Eclipse SUMO.

``generate(out, preset, scenes, workers, seed, horizon)`` builds random road networks
(:mod:`.network`), demand (:mod:`.demand`), runs SUMO (:mod:`.simulate`), extracts lane
segments (:mod:`.lanes`) and cuts Argoverse-like scenes (:mod:`.slicing`) into the common
scene cache format (train/val/test folders). See docs/simtraffic.md.
"""

from __future__ import annotations

from fimp.data.simtraffic.pipeline import SPLITS, generate, plan_shards, run_shard
from fimp.data.simtraffic.presets import HORIZONS, PRESETS, Preset, get_preset
from fimp.data.simtraffic.sumo_env import GridlockError, NoScenarioError, SimError

__all__ = [
    "generate",
    "plan_shards",
    "run_shard",
    "SPLITS",
    "PRESETS",
    "HORIZONS",
    "Preset",
    "get_preset",
    "SimError",
    "GridlockError",
    "NoScenarioError",
]
