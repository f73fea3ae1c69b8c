"""Test helper: write a FIMP module as a checkpoint in the layout `fimp train` writes (header + model.* weights)."""

from __future__ import annotations

from pathlib import Path

import torch

from fimp import __version__
from fimp.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_FORMAT_VERSION
from fimp.model import FIMP, FIMPConfig


def write_checkpoint(model: FIMP, path: Path) -> Path:
    """Save ``model`` (its config and weights) at ``path``; returns ``path``."""
    meta = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_FORMAT_VERSION, "fimp_version": __version__,
            "model_config": model.cfg.to_dict(), "data": {}, "run_config": {}}
    torch.save({"fimp": meta, "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()}}, path)
    return path


def tiny_model(num_history: int, num_future: int, seed: int = 0) -> FIMP:
    """An untrained 3-mode FIMP of width 16 (one layer per block), seeded."""
    torch.manual_seed(seed)
    return FIMP(FIMPConfig(hidden=16, heads=2, ffn_ratio=2, dropout=0.0, num_modes=3, num_zones=5, encoder_layers=1,
                           history_agent_layers=1, future_agent_layers=1, temporal_layers=1, top_k=3,
                           num_history=num_history, num_future=num_future))
