"""``fimp train`` as a function: config -> Lightning Trainer -> checkpoints and logs.

Run folder layout (``out``)::

    OUT/config.yaml             the resolved config of the run
    OUT/checkpoints/best.ckpt   best by trainer.monitor (val/minFDE_6 by default; when a val split is given)
    OUT/checkpoints/last.ckpt   refreshed every ``trainer.checkpoint_every_n_steps`` steps and
                                at every epoch end; ``--resume`` continues from it
    OUT/logs/                   TensorBoard and CSV logs
    OUT/train_summary.json      best/last checkpoint, best val metrics, steps, wall time, CPU time

CPU time: the run's clock (:func:`_cpu_clock`) travels in every checkpoint, so a run trained in
several ``--resume`` chunks reports the CPU seconds of all of them (``cpu_time_s`` in the summary,
``train/cpu_minutes`` in the logs, for learning curves against CPU time).
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path
from typing import Any

from fimp._malloc import tune_glibc_malloc
from fimp.train.config import dump_config

__all__ = ["TrainError", "fit", "init_weights", "make_datamodule"]


class TrainError(ValueError):
    """A training run cannot start (bad config, missing data, existing run folder, ...)."""


def make_datamodule(cfg: dict):
    """The :class:`FimpDataModule` of a resolved config."""
    from fimp.data.cache import CacheError
    from fimp.train.datamodule import FimpDataModule

    d = cfg["data"]
    if not d.get("train"):
        raise TrainError("no training data: set data.train in the config or pass --data CACHE")
    try:
        return FimpDataModule(
            train=d["train"],
            val=d.get("val"),
            test=None,
            batch_size=d["batch_size"],
            val_batch_size=d.get("val_batch_size"),
            num_workers=d.get("num_workers", 0),
            seed=cfg["seed"],
            shards_per_group=d.get("shards_per_group", "auto"),
            max_shards_in_memory=d.get("max_shards_in_memory", "auto"),
            shuffle_memory_gb=d.get("shuffle_memory_gb", 2.0),
            limit_train_scenes=d.get("limit_train_scenes"),
            limit_val_scenes=d.get("limit_val_scenes"),
            limit_spread=d.get("limit_spread", True),
        )
    except (CacheError, ValueError) as e:
        raise TrainError(str(e)) from None


def _max_time(minutes: Any) -> timedelta | None:
    if minutes in (None, "", 0):
        return None
    try:
        value = float(minutes)
    except (TypeError, ValueError):
        value = float("nan")
    if isinstance(minutes, bool) or not 0 < value < float("inf"):
        raise TrainError(f"trainer.max_time must be a positive number of minutes (or null), got {minutes!r}")
    return timedelta(minutes=value)


#: model-config fields a run started from other weights may change: regions, matching width and loss
#: weights change no weight's shape or meaning (fine-tuning with smaller lane regions or another
#: confidence weight); every other field must equal the checkpoint's
RETUNABLE = frozenset({
    "agent_radius", "lane_radius", "future_lane_radius", "future_lane_shift", "match_radius", "top_k",
    "dropout", "cls_weight", "reg_weight", "joint_weight", "collision_weight", "collision_radius", "offroad_weight", "offroad_margin", "offroad_modes",
    "affinity_aux_weight", "affinity_aux_temperature",
})


#: switches a run may turn on over a checkpoint that had them off: the parameters they add start at
#: values where the network computes what it computed without them (they are the only keys missing)
GROWABLE = {"confidence_lane_distance": ("head.lane_weight",)}


def init_weights(module, ckpt: str) -> None:
    """Load the network weights of ``ckpt`` (a file or a shipped name) into ``module``.

    Only the weights: the optimiser, the schedule and the step counter start afresh, so a run can
    fine-tune a shipped model or restart a finished cosine (a warm restart). The weights are the
    checkpoint's ``state_dict``, i.e. the exponential moving average where the run kept one
    (what evaluation of that checkpoint uses). The run's model config may differ from the
    checkpoint's only in the fields of :data:`RETUNABLE` (regions, top-k, dropout, loss weights), and
    may turn on a switch of :data:`GROWABLE` (its new parameters keep their initial values).

    Raises:
        TrainError: the checkpoint cannot be read or its model config differs from the run's in a
            structural field (width, heads, layers, modes, zones, horizons, switches, parametrisation).
    """
    from fimp.predict import CheckpointError, load_checkpoint

    try:
        loaded = load_checkpoint(ckpt)
    except CheckpointError as e:
        raise TrainError(f"trainer.init_weights: {e}") from None
    # a field added after the checkpoint was written has its default there (new options default off)
    from fimp.model import FIMPConfig

    defaults = FIMPConfig().to_dict()
    theirs = {**defaults, **(loaded["fimp"].get("model_config") or {})}
    ours = {**defaults, **module.model_config}
    grown = [k for k in GROWABLE if ours.get(k) and not theirs.get(k)]
    diff = sorted(k for k in set(theirs) | set(ours)
                  if theirs.get(k) != ours.get(k) and k not in RETUNABLE and k not in grown)
    if diff:
        shown = ", ".join(f"{k}: {theirs.get(k)!r} there, {ours.get(k)!r} here" for k in diff[:6])
        raise TrainError(f"trainer.init_weights: {ckpt} has another model config ({shown})")
    weights = {k[len("model."):]: v for k, v in loaded["state_dict"].items() if k.startswith("model.")}
    new = {key for k in grown for key in GROWABLE[k]}
    try:
        missing, unexpected = module.model.load_state_dict(weights, strict=not new)
        if set(missing) != new or unexpected:  # only the grown parameters may be absent
            raise RuntimeError(f"missing keys {sorted(set(missing) - new)}, unexpected keys {sorted(unexpected)}")
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise TrainError(f"trainer.init_weights: {ckpt} does not fit this network ({first})") from None


def _process_cpu_s() -> float:
    """CPU seconds of this process (all its threads) plus its finished child processes
    (DataLoader workers of past epochs); running workers are not counted."""
    import resource

    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + kids.ru_utime + kids.ru_stime


def _cpu_clock() -> Any:
    """A Lightning callback that accumulates the run's CPU time across ``--resume`` chunks.

    Its state (seconds before this process started, plus this process's own) is saved in every
    checkpoint and restored on resume, so the total counts the CPU time of every step that led to
    the checkpoint (work lost after the last checkpoint of a killed chunk is not counted). It logs
    ``train/cpu_minutes`` with the training loss. With DDP it is rank 0's process only.
    """
    from lightning.pytorch.callbacks import Callback

    class CpuClock(Callback):
        def __init__(self) -> None:
            self.before_s = 0.0  # CPU seconds of earlier chunks (restored from the checkpoint)
            self.start_s = _process_cpu_s()

        def total_s(self) -> float:
            return self.before_s + _process_cpu_s() - self.start_s

        def on_train_batch_end(self, trainer: Any, pl_module: Any, outputs: Any, batch: Any, batch_idx: int) -> None:
            pl_module.log("train/cpu_minutes", self.total_s() / 60.0, on_step=True, on_epoch=False, batch_size=1)

        @property
        def state_key(self) -> str:  # the key of its state in checkpoint["callbacks"]
            return "fimp.CpuClock"

        def state_dict(self) -> dict:
            return {"cpu_s": self.total_s()}

        def load_state_dict(self, state_dict: dict) -> None:
            # this process's own clock keeps running from its start (model and data set-up count too)
            self.before_s = float(state_dict.get("cpu_s", 0.0))

    return CpuClock()


def _cpu_kernels() -> list[str]:
    """Build the C kernels of the CPU training step now (not inside the first step) and return the
    names of those available; say once why the others are not (unless switched off on purpose)."""
    from fimp.model.kernels import KERNELS, kernel, kernel_failure, kernels_enabled

    names = [n for n in KERNELS if kernel(n) is not None]
    missing = {n: kernel_failure(n) for n in KERNELS if n not in names}
    reasons = {r for r in missing.values() if r}
    if reasons and kernels_enabled():
        print(f"fimp train: C kernels {', '.join(missing)} unavailable ({'; '.join(sorted(reasons))[:300]}); the "
              "CPU training step runs their PyTorch versions (same function, slower)", flush=True)
    return names


def _on_cpu(tr: dict) -> bool:
    """The run trains on the CPU (``accelerator: cpu``, or ``auto`` without a CUDA device)."""
    acc = str(tr.get("accelerator", "auto")).lower()
    if acc == "cpu":
        return True
    if acc != "auto":
        return False
    import torch

    return not torch.cuda.is_available()


def fit(cfg: dict, resume: bool = False, model_factory: Callable | None = None) -> dict:
    """Train according to ``cfg`` (see :mod:`fimp.train.config`); returns the run summary.

    Raises:
        TrainError: bad configuration or run folder.
        fimp.train.module.NonFiniteLossError: the loss or a gradient became NaN / inf.
    """
    import lightning as L
    import torch
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from fimp.train.module import FimpLightningModule, resolve_model_config

    t0 = time.time()
    tr = cfg["trainer"]
    out = Path(cfg["out"])
    ckpt_dir = out / "checkpoints"
    last = ckpt_dir / "last.ckpt"
    if resume and not last.is_file():
        raise TrainError(f"--resume: {last} does not exist (nothing to resume in {out})")
    if resume:  # a truncated or foreign last.ckpt: one line now, not a traceback from deep in Lightning
        from fimp.predict import CheckpointError, load_checkpoint

        try:
            load_checkpoint(last)
        except CheckpointError as e:
            raise TrainError(f"--resume: {e}") from None
    _max_time(tr.get("max_time"))  # checked before anything is written into the run folder
    if not resume and last.exists():
        raise TrainError(f"{out} already holds a run ({last}); pass --resume to continue it or choose another --out")
    ema = tr.get("ema_decay")
    if ema in (0, 0.0):
        ema = None
    if ema is not None and (isinstance(ema, bool) or not isinstance(ema, int | float) or not 0.0 < float(ema) < 1.0):
        raise TrainError(f"trainer.ema_decay must be a number in (0, 1) (e.g. 0.999) or null, got {ema!r}")
    if tr.get("threads"):
        torch.set_num_threads(int(tr["threads"]))
    malloc_tuned = bool(tr.get("malloc_tune", True)) and _on_cpu(tr) and tune_glibc_malloc()
    cpu_kernels = _cpu_kernels() if _on_cpu(tr) else []
    from fimp.model.linear import onednn_enabled

    cpu_onednn = _on_cpu(tr) and onednn_enabled()
    L.seed_everything(int(cfg["seed"]), workers=True, verbose=False)

    dm = make_datamodule(cfg)
    try:
        model_config = resolve_model_config(cfg["model"], dm.num_history, dm.num_future)
    except (ValueError, TypeError) as e:
        raise TrainError(f"model config: {e}") from None
    source = next(iter(dm.datasets.values())).source
    module = FimpLightningModule(
        model_config,
        optim=cfg["optim"],
        seed=int(cfg["seed"]),
        run_config=cfg,
        data_info={"source": source, "num_history": dm.num_history, "num_future": dm.num_future},
        model_factory=model_factory,
    )
    init = tr.get("init_weights")
    if init and not resume:  # on --resume the run's own last.ckpt restores everything
        init_weights(module, str(init))
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")

    has_val = "val" in dm.datasets
    monitor = str(tr.get("monitor") or "val/minFDE_6")
    callbacks = [
        ModelCheckpoint(
            dirpath=ckpt_dir,
            filename="last",
            monitor=None,
            save_top_k=1,
            every_n_train_steps=max(1, int(tr.get("checkpoint_every_n_steps") or 500)),
            enable_version_counter=False,
        )
    ]
    best_cb = None
    if has_val:
        best_cb = ModelCheckpoint(
            dirpath=ckpt_dir,
            filename="best",
            monitor=monitor,
            mode="min",
            save_top_k=1,
            save_last=True,
            enable_version_counter=False,
        )
        callbacks.append(best_cb)
    else:
        callbacks.append(ModelCheckpoint(dirpath=ckpt_dir, filename="last", monitor=None, save_top_k=1, enable_version_counter=False))
    clock = _cpu_clock()
    callbacks.append(clock)
    if ema is not None:
        from lightning.pytorch.callbacks import EMAWeightAveraging

        # validation and every checkpoint's state_dict use the averaged weights; the raw weights
        # travel in the checkpoint's current_model_state so that --resume restores both
        # first in the list: each step's average is updated before a checkpoint of that step is written
        callbacks.insert(0, EMAWeightAveraging(decay=float(ema)))
    loggers = [
        TensorBoardLogger(save_dir=str(out), name="logs", default_hp_metric=False),
        CSVLogger(save_dir=str(out), name="logs"),
    ]
    devices = tr.get("devices", 1)
    num_nodes = int(tr.get("num_nodes", 1))
    multi = (isinstance(devices, int) and devices > 1) or num_nodes > 1
    vci = tr.get("val_check_interval")
    if isinstance(vci, int) and has_val:
        world = (devices if isinstance(devices, int) else 1) * num_nodes
        per_epoch = math.ceil(len(dm.datasets["train"]) / (dm.batch_size * world))
        if vci >= per_epoch:  # Lightning refuses an interval longer than an epoch: validate at epoch ends
            vci = None
    clip = cfg["optim"].get("grad_clip")  # the only place it can be set (trainer.grad_clip is refused)
    trainer = L.Trainer(
        accelerator=tr.get("accelerator", "auto"),
        devices=devices,
        num_nodes=num_nodes,
        strategy="ddp" if multi else "auto",
        precision=str(tr.get("precision", "32")),
        max_epochs=int(tr["max_epochs"]),
        max_steps=int(tr["max_steps"]) if tr.get("max_steps") else -1,
        max_time=_max_time(tr.get("max_time")),
        gradient_clip_val=float(clip) if clip else None,
        callbacks=callbacks,
        logger=loggers,
        default_root_dir=str(out),
        log_every_n_steps=int(tr.get("log_every_n_steps", 10)),
        check_val_every_n_epoch=int(tr.get("check_val_every_n_epoch", 1)),
        val_check_interval=vci,
        deterministic=bool(tr.get("deterministic", False)),
        enable_progress_bar=bool(tr.get("progress_bar", True)),
        enable_model_summary=False,
        use_distributed_sampler=False,  # the shard-grouped sampler splits over ranks itself
        num_sanity_val_steps=0 if resume else 1,
        limit_val_batches=None if has_val else 0,
    )
    with warnings.catch_warnings():
        # our sampler handles mid-epoch resume itself (skip_batches); Lightning cannot know it
        warnings.filterwarnings("ignore", message=".*resuming from a checkpoint that ended before the epoch ended.*")
        warnings.filterwarnings("ignore", message=".*does not have many workers.*")
        warnings.filterwarnings("ignore", message=".*isinstance.treespec, LeafSpec.*")
        warnings.filterwarnings("ignore", message=".*smaller than the logging interval.*")
        trainer.fit(module, datamodule=dm, ckpt_path=str(last) if resume else None, weights_only=True)

    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
    best_score = float(best_cb.best_model_score) if best_cb and best_cb.best_model_score is not None else None
    summary = {
        "out": str(out),
        "last_checkpoint": str(last) if last.exists() else None,
        "best_checkpoint": str(best_cb.best_model_path) if best_cb and best_cb.best_model_path else None,
        "best_val_score": best_score,
        "best_val_minFDE_6": best_score if monitor == "val/minFDE_6" else None,
        "monitor": monitor,
        "val": metrics,
        "global_step": int(trainer.global_step),
        "epochs_completed": int(trainer.current_epoch),
        "interrupted": bool(trainer.interrupted),
        "wall_time_s": round(time.time() - t0, 2),
        # all chunks of a resumed run (restored from the checkpoint), this process's threads included
        "cpu_time_s": round(clock.total_s(), 2),
        "num_parameters": int(sum(p.numel() for p in module.model.parameters())),
        "malloc_tuned": malloc_tuned,
        "cpu_kernels": cpu_kernels,  # the C kernels of fimp.model.kernels this run used
        "cpu_onednn": cpu_onednn,  # linear products on oneDNN (fimp.model.linear; AMD CPUs with AVX-512, FIMP_ONEDNN)
        "is_global_zero": bool(trainer.is_global_zero),
    }
    if trainer.is_global_zero:
        (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    return summary
