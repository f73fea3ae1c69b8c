"""Lightning data module over prepared scene caches (simulator or Argoverse, same format).

The datasets and the shard-grouped, resumable, DDP-aware batch sampler live in
:mod:`fimp.data.loader` (no Lightning there, so evaluation and prediction do not import it);
this module wires them into a :class:`lightning.LightningDataModule`.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch
from torch.utils.data import DataLoader

from fimp.data.features import Batch
from fimp.data.loader import SceneDataset, ShardGroupedBatchSampler, make_loader, resolve_shuffle

__all__ = ["SceneDataset", "ShardGroupedBatchSampler", "FimpDataModule", "make_loader"]


class FimpDataModule(L.LightningDataModule):
    """Train / val / test loaders over cache folders (any source; horizons must agree).

    Args:
        train, val, test: cache folders (any may be None when that stage is not used).
        batch_size: training batch size; ``val_batch_size`` defaults to it.
        num_workers: DataLoader worker processes.
        seed: shuffling seed (the order of epoch e depends only on seed and e).
        shards_per_group, max_shards_in_memory: integers, or ``"auto"`` (see
            :func:`fimp.data.loader.resolve_shuffle`; the default shuffles every training scene
            together when the decoded training cache fits ``shuffle_memory_gb``).
        shuffle_memory_gb: the decoded-cache budget of ``"auto"``.
        limit_train_scenes, limit_val_scenes: use only N scenes of that split.
        limit_spread: take those N evenly spaced over the split (default) rather than its first N
            (:class:`~fimp.data.loader.SceneDataset`); the first N of a SUMO cache are one network.
    """

    def __init__(
        self,
        train: str | Path | None = None,
        val: str | Path | None = None,
        test: str | Path | None = None,
        batch_size: int = 32,
        val_batch_size: int | None = None,
        num_workers: int = 0,
        seed: int = 0,
        shards_per_group: int | str = "auto",
        max_shards_in_memory: int | str = "auto",
        limit_train_scenes: int | None = None,
        limit_val_scenes: int | None = None,
        shuffle_memory_gb: float = 2.0,
        limit_spread: bool = True,
    ) -> None:
        super().__init__()
        self.paths = {"train": train, "val": val, "test": test}
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.seed = int(seed)
        limits = {"train": limit_train_scenes, "val": limit_val_scenes, "test": None}
        for split, n in limits.items():
            if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
                raise ValueError(f"data.limit_{split}_scenes must be a positive whole number or null, got {n!r}")
        if not isinstance(limit_spread, bool):
            raise ValueError(f"data.limit_spread must be true or false, got {limit_spread!r}")
        # evaluation splits are read in order: a small LRU suffices unless one was asked for
        lru = {split: 8 if max_shards_in_memory == "auto" else max_shards_in_memory for split in self.paths}
        self.shards_per_group = 4 if shards_per_group == "auto" else shards_per_group
        if train is not None:
            self.shards_per_group, lru["train"] = resolve_shuffle(train, shards_per_group, max_shards_in_memory,
                                                                  shuffle_memory_gb)
        self.datasets: dict[str, SceneDataset] = {}
        for split, path in self.paths.items():
            if path is not None:
                self.datasets[split] = SceneDataset(path, int(lru[split]), limits[split], spread=limit_spread)
        horizons = {(d.num_history, d.num_future) for d in self.datasets.values()}
        if len(horizons) > 1:
            desc = ", ".join(f"{s}: {d.num_history}/{d.num_future}" for s, d in self.datasets.items())
            raise ValueError(f"the caches have different history/future horizons ({desc})")
        self.train_batch_sampler: ShardGroupedBatchSampler | None = None

    @property
    def num_history(self) -> int:
        return next(iter(self.datasets.values())).num_history

    @property
    def num_future(self) -> int:
        return next(iter(self.datasets.values())).num_future

    def _replicas(self) -> tuple[int, int]:
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return 1, 0
        return int(trainer.world_size), int(trainer.global_rank)

    def _need(self, split: str) -> SceneDataset:
        if split not in self.datasets:
            raise ValueError(f"no {split} cache was given (data.{split} in the config, or --data/--val-data)")
        return self.datasets[split]

    def _loader(self, split: str, shuffle: bool, batch_size: int) -> DataLoader:
        world, rank = self._replicas()
        pin = bool(torch.cuda.is_available())
        return make_loader(
            self._need(split),
            batch_size,
            shuffle=shuffle,
            seed=self.seed,
            num_workers=self.num_workers,
            shards_per_group=self.shards_per_group,
            num_replicas=world,
            rank=rank,
            pin_memory=pin,
        )

    def train_dataloader(self) -> DataLoader:
        loader = self._loader("train", True, self.batch_size)
        sampler = loader.batch_sampler
        # resuming: Lightning creates this epoch's iterator before any epoch hook runs, so the
        # position (epoch, batches already done) must be set here, from the checkpoint
        module = self.trainer.lightning_module if getattr(self, "trainer", None) is not None else None
        position = getattr(module, "resume_position", None)
        if position is not None and len(sampler):
            epoch, step = position
            done = max(0, step - epoch * len(sampler))
            sampler.set_epoch(epoch + done // len(sampler))
            sampler.skip_batches = done % len(sampler)
        self.train_batch_sampler = sampler
        return loader

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False, self.val_batch_size)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False, self.val_batch_size)

    def transfer_batch_to_device(self, batch: Batch, device: torch.device, dataloader_idx: int) -> Batch:
        return batch.to(device)
