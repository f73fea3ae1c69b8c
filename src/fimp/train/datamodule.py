"""Lightning data module over prepared scene caches (simulator or Argoverse, same format).

Shuffling is shard-grouped: shard order is shuffled, then indices are shuffled inside groups of
``shards_per_group`` consecutive shards of that order. A worker therefore touches only a few
shards at a time and the :class:`~fimp.data.cache.SceneCache` LRU is not thrashed, while every
epoch still sees a different order. The order depends only on (seed, epoch), which is what makes
``fimp train --resume`` reproduce an uninterrupted run: a resumed epoch skips the batches it had
already consumed (see :attr:`ShardGroupedBatchSampler.skip_batches`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from fimp.data.cache import SceneCache
from fimp.data.features import Batch, SceneFeatures, collate, scene_to_features

__all__ = ["SceneDataset", "ShardGroupedBatchSampler", "FimpDataModule", "make_loader"]


class SceneDataset(Dataset):
    """``dataset[i] -> SceneFeatures`` of scene i of a cache folder.

    The cache is opened lazily in each process (worker processes get their own LRU).
    """

    def __init__(self, root: str | Path, max_shards_in_memory: int = 8, limit: int | None = None) -> None:
        self.root = Path(root)
        self.max_shards_in_memory = max_shards_in_memory
        self._cache: SceneCache | None = None
        cache = self.cache  # fail early, in the main process, with the cache's own message
        self.num_history, self.num_future, self.source = cache.num_history, cache.num_future, cache.source
        self._len = len(cache) if limit is None else min(len(cache), int(limit))

    @property
    def cache(self) -> SceneCache:
        if self._cache is None:
            self._cache = SceneCache(self.root, max_shards_in_memory=self.max_shards_in_memory)
        return self._cache

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_cache"] = None  # do not ship decoded shards to worker processes
        return state

    def __len__(self) -> int:
        return self._len

    def shard_ranges(self) -> list[range]:
        out = []
        for r in self.cache.shard_ranges():
            r = range(r.start, min(r.stop, self._len))
            if len(r):
                out.append(r)
        return out

    def __getitem__(self, i: int) -> SceneFeatures:
        if not 0 <= i < self._len:
            raise IndexError(f"scene index {i} out of range ({self._len} scenes in {self.root})")
        return scene_to_features(self.cache[i])


class ShardGroupedBatchSampler(Sampler[list[int]]):
    """Batches of scene indices, shuffled by (seed, epoch) in shard groups; DDP-aware.

    Args:
        shard_ranges: global index range of each shard.
        batch_size: scenes per batch.
        shuffle: False keeps cache order (validation / test / prediction).
        seed: base seed of the order.
        shards_per_group: shuffle inside groups of this many shards.
        num_replicas, rank: DDP world size and this process's rank; each rank gets every
            ``num_replicas``-th index of the global order (padded by wrapping so all ranks
            see the same number of batches).
        drop_last: drop a final incomplete batch.
    """

    def __init__(
        self,
        shard_ranges: Sequence[range],
        batch_size: int,
        shuffle: bool = True,
        seed: int = 0,
        shards_per_group: int = 4,
        num_replicas: int = 1,
        rank: int = 0,
        drop_last: bool = False,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.shard_ranges = list(shard_ranges)
        self.batch_size = int(batch_size)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.shards_per_group = max(1, int(shards_per_group))
        self.num_replicas = max(1, int(num_replicas))
        self.rank = int(rank)
        self.drop_last = drop_last
        self.epoch = 0
        #: batches to skip at the start of the next iteration (set when resuming mid-epoch)
        self.skip_batches = 0
        self._num = sum(len(r) for r in self.shard_ranges)

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning at every epoch start."""
        self.epoch = int(epoch)

    def order(self) -> np.ndarray:
        """Global index order of the current epoch (before splitting over ranks)."""
        if not self.shuffle:
            return np.concatenate([np.arange(r.start, r.stop) for r in self.shard_ranges]) if self._num else np.zeros(0, int)
        rng = np.random.default_rng([self.seed, self.epoch])
        shards = rng.permutation(len(self.shard_ranges))
        parts = []
        for g in range(0, len(shards), self.shards_per_group):
            idx = np.concatenate([np.arange(self.shard_ranges[s].start, self.shard_ranges[s].stop) for s in shards[g : g + self.shards_per_group]])
            parts.append(rng.permutation(idx))
        return np.concatenate(parts) if parts else np.zeros(0, int)

    def _per_rank(self) -> int:
        return math.ceil(self._num / self.num_replicas)

    def _rank_indices(self) -> np.ndarray:
        order = self.order()
        if self.num_replicas == 1:
            return order
        total = self._per_rank() * self.num_replicas
        if len(order) < total:  # wrap so that every rank has the same count
            order = np.concatenate([order, order[: total - len(order)]])
        return order[self.rank : total : self.num_replicas]

    def __len__(self) -> int:
        n = self._per_rank()
        return n // self.batch_size if self.drop_last else math.ceil(n / self.batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        idx = self._rank_indices()
        skip, self.skip_batches = self.skip_batches, 0
        for b in range(skip, len(self)):
            chunk = idx[b * self.batch_size : (b + 1) * self.batch_size]
            if len(chunk) == 0:
                break
            yield [int(i) for i in chunk]


def make_loader(
    dataset: SceneDataset,
    batch_size: int,
    shuffle: bool = False,
    seed: int = 0,
    num_workers: int = 0,
    shards_per_group: int = 4,
    num_replicas: int = 1,
    rank: int = 0,
    pin_memory: bool = False,
) -> DataLoader:
    """A DataLoader over ``dataset`` with the shard-grouped batch sampler and :func:`collate`."""
    sampler = ShardGroupedBatchSampler(
        dataset.shard_ranges(),
        batch_size,
        shuffle=shuffle,
        seed=seed,
        shards_per_group=shards_per_group,
        num_replicas=num_replicas,
        rank=rank,
    )
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=num_workers,
        persistent_workers=num_workers > 0,
        pin_memory=pin_memory,
    )


class FimpDataModule(L.LightningDataModule):
    """Train / val / test loaders over cache folders (any source; horizons must agree).

    Args:
        train, val, test: cache folders (any may be None when that stage is not used).
        batch_size: training batch size; ``val_batch_size`` defaults to it.
        num_workers: DataLoader worker processes.
        seed: shuffling seed (the order of epoch e depends only on seed and e).
        shards_per_group, max_shards_in_memory: see the module docstring.
        limit_train_scenes, limit_val_scenes: use only the first N scenes.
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
        shards_per_group: int = 4,
        max_shards_in_memory: int = 8,
        limit_train_scenes: int | None = None,
        limit_val_scenes: int | None = None,
    ) -> None:
        super().__init__()
        self.paths = {"train": train, "val": val, "test": test}
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.seed = int(seed)
        self.shards_per_group = shards_per_group
        limits = {"train": limit_train_scenes, "val": limit_val_scenes, "test": None}
        self.datasets: dict[str, SceneDataset] = {}
        for split, path in self.paths.items():
            if path is not None:
                self.datasets[split] = SceneDataset(path, max_shards_in_memory, limits[split])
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
