"""Training configs: YAML files plus dotted ``key=value`` overrides from the command line.

A config has four sections and two top-level keys::

    seed: 2024
    out: outputs/fimp-av1           # run folder (checkpoints/, logs/, config.yaml)
    model:   {preset: paper, ...}   # FIMPConfig fields; ``preset`` picks the starting values
    data:    {train: ..., val: ..., test: ..., batch_size: 32, ...}
    optim:   {lr: 5.0e-4, weight_decay: 1.0e-4, grad_clip: 5.0, ...}
    trainer: {max_epochs: 64, precision: "32", ...}

Every key missing from the file takes the default of :data:`DEFAULTS`; an unknown key is an
error (a typo must not be silently ignored). Overrides use dotted paths, e.g.
``optim.lr=1e-3 model.num_zones=6 data.batch_size=8``; values are parsed as YAML scalars.
"""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any

import yaml

__all__ = ["DEFAULTS", "ConfigError", "load_config", "apply_overrides", "merge", "dump_config"]


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-3`` as a float (YAML 1.1 needs ``1.0e-3``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+][0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def _yaml_load(text: str):
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass


class ConfigError(ValueError):
    """A config file or override is invalid; the message names the key or file."""


#: every recognised key with its default; ``model`` is open (validated by FIMPConfig)
DEFAULTS: dict[str, Any] = {
    "seed": 2024,
    "out": "outputs/run",
    "model": {"preset": "small"},
    "data": {
        "train": None,  # cache folder of the training split
        "val": None,  # cache folder of the validation split
        "test": None,  # cache folder of the test split (used by the demo / eval)
        "batch_size": 32,
        "val_batch_size": None,  # None: same as batch_size
        "num_workers": 0,
        # "auto": every training scene shuffled together when the decoded cache fits
        # shuffle_memory_gb (a SUMO shard is one network: groups of 4 shards mean 4 networks for
        # hundreds of steps); else groups of as many shards as fit. Integers: as given.
        "shards_per_group": "auto",
        "max_shards_in_memory": "auto",
        "shuffle_memory_gb": 2.0,
        "limit_train_scenes": None,  # use only N training scenes (quick runs)
        "limit_val_scenes": None,  # validate on only N scenes (cheap validation during training)
        # the N scenes evenly spaced over the split (false: its first N, the behaviour before
        # 2026-12-25; a SUMO cache's first scenes are one network's consecutive windows)
        "limit_spread": True,
    },
    "optim": {
        "lr": 5.0e-4,
        "weight_decay": 1.0e-4,
        "betas": [0.9, 0.999],
        "eta_min": 0.0,  # final learning rate of the cosine schedule
        "warmup_steps": 0,  # linear warm-up before the cosine
        "grad_clip": 5.0,  # gradient norm clip (0 / null: off)
    },
    "trainer": {
        "max_epochs": 64,
        "max_steps": None,  # stop after this many optimiser steps (a step budget; the schedule anneals over it)
        "max_time": None,  # minutes (float); Lightning stops cleanly when it runs out
        "accelerator": "auto",
        "devices": 1,
        "num_nodes": 1,
        "precision": "32",
        "check_val_every_n_epoch": 1,
        "val_check_interval": None,  # also validate every N training steps (int) or fraction of an epoch
        "checkpoint_every_n_steps": 500,
        "monitor": "val/minFDE_6",  # best.ckpt: lowest value of this validation metric (e.g. val/all_minFDE_20)  # last.ckpt refresh interval (resume granularity)
        "log_every_n_steps": 10,
        "deterministic": False,
        "progress_bar": True,
        "threads": None,  # torch.set_num_threads on CPU (None: torch's default)
        # on CPU, keep freed large tensors in the process (glibc malloc thresholds raised, see
        # fimp._malloc.tune_glibc_malloc): 17% less CPU per step on dense scenes; false keeps glibc's
        "malloc_tune": True,
        # exponential moving average of the weights (Lightning's EMAWeightAveraging), e.g. 0.999;
        # validation and the saved state_dict use the averaged weights, resume restores both
        "ema_decay": None,
        # start from the weights of this checkpoint (a file or a shipped name such as sim-av1) with a
        # fresh optimiser and schedule (fine-tuning, warm restarts); the model config must match
        "init_weights": None,
    },
}


def merge(base: dict, update: dict, path: str = "") -> dict:
    """Recursive merge of ``update`` into a copy of ``base``; unknown keys raise (except under model)."""
    out = copy.deepcopy(base)
    for k, v in update.items():
        key = f"{path}{k}"
        if path == "" and k == "model":
            if not isinstance(v, dict):
                raise ConfigError("'model' must be a mapping of FIMPConfig fields")
            out["model"] = {**out.get("model", {}), **v}
            continue
        if k not in out:
            known = ", ".join(sorted(out))
            raise ConfigError(f"unknown config key '{key}' (known here: {known})")
        if isinstance(out[k], dict):
            if not isinstance(v, dict):
                raise ConfigError(f"config key '{key}' must be a mapping")
            out[k] = merge(out[k], v, f"{key}.")
        else:
            out[k] = v
    return out


def _parse_value(text: str) -> Any:
    try:
        return _yaml_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(cfg: dict, overrides: list[str]) -> dict:
    """Apply ``a.b.c=value`` strings to a config (values parsed as YAML scalars)."""
    cfg = copy.deepcopy(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value (e.g. optim.lr=1e-3)")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"override '{item}': empty key")
        nested: Any = _parse_value(text)
        for p in reversed(parts):
            nested = {p: nested}
        cfg = merge(cfg, nested)
    return cfg


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> dict:
    """Read a YAML config (or only the defaults when ``path`` is None) and apply overrides."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            data = _yaml_load(p.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config file {p} is not valid YAML: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a mapping at the top level")
    try:
        cfg = merge(DEFAULTS, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return apply_overrides(cfg, overrides or [])


def dump_config(cfg: dict, path: str | Path) -> None:
    """Write the resolved config next to the run (so a run documents itself)."""
    Path(path).write_text(yaml.safe_dump(cfg, sort_keys=False))
