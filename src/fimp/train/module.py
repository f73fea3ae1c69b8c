"""The LightningModule that trains FIMP.

* AdamW with two parameter groups: weight decay on the weight matrices of linear / conv /
  recurrent / attention layers, none on biases, normalisation layers, embeddings and other
  1-D parameters (learned tokens, scales).
* Linear warm-up (optional) then cosine annealing to ``eta_min``, stepped every optimizer step,
  over the whole run (``trainer.estimated_stepping_batches``).
* A non-finite loss or gradient stops training with :class:`NonFiniteLossError` naming the
  batch's scene ids, before any checkpoint of the broken state can be written.
* Validation metrics (fimp.metrics.MetricAccumulator) are logged as ``val/<metric>`` and shown
  in the progress bar (minADE, minFDE, MR at K = 6) next to a running mean of the loss. Under
  DDP every scene counts exactly once: the scenes a rank's sampler repeats only to pad its last
  batch are dropped before the forward pass, and the ranks' sums and counts (metrics and the
  scene-weighted ``val/loss``) are summed across ranks before any mean is taken.
* Reproducible resume: the RNG is reseeded from (seed, global step, rank) before every training
  step, so dropout does not depend on where a run was interrupted.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import lightning as L
import torch
from torch import nn

from fimp import __version__
from fimp.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_FORMAT_VERSION, build_model
from fimp.data.features import Batch
from fimp.train.loss import model_loss

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "NonFiniteLossError",
    "FimpLightningModule",
    "build_model",
    "make_optimizer",
    "param_groups",
    "predictions_world",
]

class NonFiniteLossError(RuntimeError):
    """Training produced a NaN / inf loss or gradient; the message names the scenes."""


def resolve_model_config(section: dict, num_history: int | None = None, num_future: int | None = None) -> dict:
    """``model:`` section of a training config (``preset`` + field overrides) -> FIMPConfig dict.

    ``num_history`` / ``num_future`` come from the data when the config leaves them out; a
    config that names other horizons than the data is refused.
    """
    import dataclasses

    from fimp.model import FIMPConfig

    section = dict(section)
    preset = section.pop("preset", "small")
    cfg = FIMPConfig.preset(preset)
    names = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(section) - names)
    if unknown:
        raise ValueError(f"unknown model config field(s) {unknown}; FIMPConfig has {sorted(names)}")
    if num_history is not None:
        if "num_history" in section and int(section["num_history"]) != num_history:
            raise ValueError(f"model.num_history={section['num_history']} but the data has {num_history} history steps")
        section["num_history"] = num_history
    if num_future is not None:
        if "num_future" in section and int(section["num_future"]) != num_future:
            raise ValueError(f"model.num_future={section['num_future']} but the data has {num_future} future steps")
        section["num_future"] = num_future
    cfg = dataclasses.replace(cfg, **section)
    return cfg.to_dict()


_DECAY_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.GRU, nn.LSTM, nn.RNN, nn.GRUCell, nn.LSTMCell, nn.MultiheadAttention, nn.Bilinear)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Split parameters into decay / no-decay groups (every trainable parameter exactly once).

    Decay: parameters with >= 2 dimensions that belong directly to a linear, convolution,
    recurrent or attention module. No decay: everything else (biases, norms, embeddings,
    learned tokens / positional embeddings).
    """
    decay, no_decay, seen = [], [], set()
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad or id(p) in seen:
                continue
            seen.add(id(p))
            if isinstance(module, _DECAY_MODULES) and p.dim() >= 2 and "bias" not in name:
                decay.append(p)
            else:
                no_decay.append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return [g for g in groups if g["params"]]


def make_optimizer(
    model: nn.Module, lr: float, weight_decay: float, betas: tuple[float, float] = (0.9, 0.999),
    fused: bool | None = None,
) -> torch.optim.AdamW:
    """AdamW over :func:`param_groups` as ``fimp train`` runs it.

    ``fused`` None: the fused implementation (one kernel over all tensors, the same update)
    where every parameter lives on the CPU (on a 1-thread CPU the per-tensor loop over the 338
    parameters of the C = 64 model took ~18 ms per step, the fused step ~3.5 ms); elsewhere
    PyTorch's default (on CUDA the multi-tensor one). ``fused=False`` forces the unfused one:
    Lightning refuses to clip gradients under mixed precision for an optimizer that unscales
    gradients itself, as the fused one does.
    """
    groups = param_groups(model, weight_decay)
    if fused is None:
        params = [p for g in groups for p in g["params"]]
        fused = bool(params) and all(p.device.type == "cpu" and p.is_floating_point() for p in params)
    return torch.optim.AdamW(groups, lr=lr, betas=betas, fused=fused or None)


def agent_to_world_points(batch: Batch, local: torch.Tensor) -> torch.Tensor:
    """Agent-frame points [B, N, ..., 2] -> world frame (float64)."""
    return batch.agent_to_world(local)


def predictions_world(batch: Batch, loc: torch.Tensor) -> torch.Tensor:
    """Model ``loc`` [B, N, M, T, 2] (agent frame) -> world frame float64."""
    return batch.agent_to_world(loc)


def update_metrics(acc: Any, batch: Batch, pred_local: torch.Tensor, prob: torch.Tensor) -> None:
    """Kept for callers of older fimp: the same as ``acc.update_batch(batch, pred_local, prob)``,
    the one path from model outputs to metrics."""
    acc.update_batch(batch, pred_local, prob)


def head_of_batch(batch: Batch, n: int) -> Batch:
    """The first ``n`` scenes of ``batch`` (every per-scene field sliced; padding sizes kept)."""
    import dataclasses

    kw = {f.name: getattr(batch, f.name)[:n] for f in dataclasses.fields(batch)}
    return Batch(**kw)


class FimpLightningModule(L.LightningModule):
    """Trains one model; see the module docstring.

    Args:
        model_config: plain FIMPConfig dict (stored in every checkpoint).
        optim: the ``optim:`` config section (lr, weight_decay, betas, eta_min, warmup_steps).
        seed: base seed of the per-step RNG reseeding.
        run_config: the resolved training config, stored in checkpoints for reference.
        data_info: source / horizons of the training data, stored in checkpoints.
        model_factory: builds the network from ``model_config`` (default: FIMP).
    """

    def __init__(
        self,
        model_config: dict,
        optim: dict | None = None,
        seed: int = 0,
        run_config: dict | None = None,
        data_info: dict | None = None,
        model_factory: Callable[[dict], nn.Module] | None = None,
    ) -> None:
        super().__init__()
        self.model_config = dict(model_config)
        self.model = (model_factory or build_model)(self.model_config)
        if hasattr(self.model, "set_fast_path"):
            # every run trains on the fast path (same function), also with a custom factory, so a
            # resumed run continues exactly as an uninterrupted one
            self.model.set_fast_path(True)
        self.optim_cfg = {"lr": 5e-4, "weight_decay": 1e-4, "betas": [0.9, 0.999], "eta_min": 0.0, "warmup_steps": 0}
        self.optim_cfg.update(optim or {})
        self.optim_cfg.pop("grad_clip", None)
        self.seed = int(seed)
        self.run_config = run_config or {}
        self.data_info = data_info or {}
        self._running_loss: float | None = None
        self._val_acc: Any = None
        self._val_loss = [0.0, 0.0]
        self._last_batch_ids: list[str] = []
        #: (epoch, global_step) of the checkpoint being resumed; read by the data module so the
        #: resumed epoch continues with the same data order, after the batches already consumed
        self.resume_position: tuple[int, int] | None = None

    # ---- forward -------------------------------------------------------------------------
    def forward(self, batch: Batch) -> Any:
        return self.model(batch)

    # ---- training ------------------------------------------------------------------------
    def on_train_epoch_start(self) -> None:
        # the data order of epoch e depends only on (seed, e); the iterator of this epoch is
        # created after this hook (epoch > 0) or by the data module (first / resumed epoch)
        sampler = getattr(getattr(self.trainer, "datamodule", None), "train_batch_sampler", None)
        if sampler is not None:
            sampler.set_epoch(self.current_epoch)
        self.resume_position = None

    def on_train_batch_start(self, batch: Batch, batch_idx: int) -> None:
        step_seed = (self.seed * 1_000_003 + int(self.global_step) * max(1, self.trainer.world_size) + self.global_rank) % (2**63)
        torch.manual_seed(step_seed)

    def _stop(self, what: str, batch: Batch) -> None:
        ids = ", ".join(batch.scene_id[:16]) + (" ..." if len(batch.scene_id) > 16 else "")
        raise NonFiniteLossError(
            f"training stopped: {what} at epoch {self.current_epoch}, step {self.global_step}, "
            f"in the batch of scenes [{ids}]; no checkpoint was written for this step "
            "(lower optim.lr, check these scenes with `fimp data inspect`, or try --precision 32)"
        )

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        out = self.model(batch)
        losses = model_loss(out, batch, self.model.cfg)
        loss = losses["loss"]
        if not torch.isfinite(loss).all():
            self._stop(f"non-finite loss ({loss.detach().float().item()})", batch)
        self._last_batch_ids = list(batch.scene_id)
        value = float(loss.detach())
        self._running_loss = value if self._running_loss is None else 0.98 * self._running_loss + 0.02 * value
        bs = batch.num_scenes
        self.log("train/loss", loss.detach(), on_step=True, on_epoch=True, batch_size=bs, sync_dist=True)
        for k, v in losses.items():
            if k != "loss":
                self.log(f"train/{k}", v.detach(), on_step=True, on_epoch=False, batch_size=bs)
        self.log("loss", self._running_loss, prog_bar=True, logger=False, on_step=True, on_epoch=False, batch_size=bs)
        return loss

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        for group in optimizer.param_groups:
            for p in group["params"]:
                if p.grad is not None and not torch.isfinite(p.grad).all():
                    raise NonFiniteLossError(
                        f"training stopped: non-finite gradient at epoch {self.current_epoch}, step {self.global_step}, "
                        f"in the batch of scenes [{', '.join(self._last_batch_ids[:16])}]; no checkpoint was written "
                        "for this step (lower optim.lr or use --precision 32)"
                    )

    # ---- validation ----------------------------------------------------------------------
    def on_validation_epoch_start(self) -> None:
        from fimp.metrics import MetricAccumulator, metric_ks

        # K = 1, 6 and K = M: an M = 20 model is also validated on its best-of-20 metrics
        self._val_acc = MetricAccumulator(ks=metric_ks(int(self.model_config.get("num_modes", 6))))
        self._val_loss = [0.0, 0.0]  # scene-weighted loss sum, scenes

    def _world_size(self) -> int:
        return int(self.trainer.world_size) if self._trainer is not None else 1

    def _unique_scenes(self, batch: Batch, batch_idx: int) -> int:
        """How many leading scenes of this validation batch this rank owns (the rest pad it)."""
        if self._world_size() <= 1:
            return batch.num_scenes
        sampler = getattr(self.trainer.val_dataloaders, "batch_sampler", None)
        if not hasattr(sampler, "num_unique"):
            return batch.num_scenes
        return min(batch.num_scenes, sampler.num_unique(batch_idx))

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        if self._val_acc is None:  # validation_step called outside a Lightning epoch
            self.on_validation_epoch_start()
        n = self._unique_scenes(batch, batch_idx)
        if n == 0:
            return
        if n < batch.num_scenes:
            batch = head_of_batch(batch, n)
        out = self.model(batch)
        losses = model_loss(out, batch, self.model.cfg)
        self._val_loss[0] += float(losses["loss"].detach()) * n
        self._val_loss[1] += n
        self._val_acc.update_batch(batch, out.loc, out.prob)

    def on_validation_epoch_end(self) -> None:
        if self._val_acc is None:
            return
        acc, loss = self._val_acc, self._val_loss
        self._val_acc = None
        if self._world_size() > 1:
            # sums and counts, never per-rank means: every scene weighs the same
            def reduce_sum(t: torch.Tensor) -> torch.Tensor:
                return self.trainer.strategy.reduce(t.to(self.device), reduce_op="sum").cpu()

            acc.all_reduce(reduce_sum)
            loss = reduce_sum(torch.tensor(loss, dtype=torch.float64)).tolist()
        metrics = acc.compute()
        if loss[1] > 0:
            metrics["loss"] = loss[0] / loss[1]
        # already reduced, so identical on every rank; "max" keeps them exact where Lightning syncs
        log = {"sync_dist": True, "reduce_fx": "max"}
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and math.isfinite(float(v)) and not k.startswith("num_"):
                self.log(f"val/{k}", float(v), **log)
        bar = {"minADE": "minADE_6", "minFDE": "minFDE_6", "MR": "MR_6"}
        for short, key in bar.items():
            if key in metrics and math.isfinite(float(metrics[key])):
                self.log(short, float(metrics[key]), prog_bar=True, logger=False, **log)

    # ---- optimisation --------------------------------------------------------------------
    def configure_optimizers(self) -> dict:
        o = self.optim_cfg
        # mixed precision: the unfused AdamW (Lightning clips gradients only for optimizers that
        # leave unscaling to its plugin)
        mixed = "mixed" in str(getattr(self.trainer, "precision", ""))
        opt = make_optimizer(self.model, float(o["lr"]), float(o["weight_decay"]), tuple(float(b) for b in o["betas"]),
                             fused=False if mixed else None)
        total = max(1, int(self.trainer.estimated_stepping_batches))
        warm = int(o.get("warmup_steps") or 0)
        floor = float(o["eta_min"]) / float(o["lr"]) if float(o["lr"]) > 0 else 0.0

        def factor(step: int) -> float:
            if warm and step < warm:
                return (step + 1) / warm
            t = min(1.0, (step - warm) / max(1, total - warm))
            return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    # ---- checkpoints ---------------------------------------------------------------------
    def checkpoint_meta(self) -> dict:
        """The plain-dict header every fimp checkpoint carries (loadable with weights_only=True)."""
        return {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_FORMAT_VERSION,
            "fimp_version": __version__,
            "model_config": self.model_config,
            "data": dict(self.data_info),
            "run_config": self.run_config,
        }

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["fimp"] = self.checkpoint_meta()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.resume_position = (int(checkpoint.get("epoch", 0)), int(checkpoint.get("global_step", 0)))
        meta = checkpoint.get("fimp")
        if not meta or meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError("this checkpoint was not written by `fimp train`")
        if meta.get("format_version") != CHECKPOINT_FORMAT_VERSION:
            # format 1 has the same weights under other names, but its optimizer state follows the
            # old parameter order: it can be evaluated / used for prediction, not resumed
            raise ValueError(
                f"checkpoint format {meta.get('format_version')} (fimp {meta.get('fimp_version')}) cannot be resumed "
                f"by fimp {__version__} (format {CHECKPOINT_FORMAT_VERSION}); `fimp eval` / `fimp predict` still read it"
            )
        # fields added after the checkpoint was written (the lane options) count at their defaults
        from fimp.model import FIMPConfig

        defaults = FIMPConfig().to_dict()
        theirs = {**defaults, **(meta.get("model_config") or {})}
        ours = {**defaults, **self.model_config}
        if theirs != ours:
            diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
            raise ValueError(f"the checkpoint's model config differs from this run's in {diff}")
