"""Scene datasets and the shard-grouped batch sampler, without Lightning.

Shuffling is shard-grouped: shard order is shuffled, then indices are shuffled inside groups of
``shards_per_group`` consecutive shards of that order. A worker therefore touches only a few
shards at a time and the :class:`~fimp.data.cache.SceneCache` LRU is not thrashed, while every
epoch still sees a different order. A group is also all a batch can mix: one SUMO shard is one
road network, so with groups of 4 a run sees the same 4 networks for hundreds of steps. Training
therefore resolves ``"auto"`` (:func:`resolve_shuffle`) to every shard in one group whenever the
decoded training cache fits a memory budget (every simulated dataset of fimp does), which is a
plain uniform shuffle of all scenes. The order depends only on (seed, epoch), which is what makes
``fimp train --resume`` reproduce an uninterrupted run: a resumed epoch skips the batches it had
already consumed (see :attr:`ShardGroupedBatchSampler.skip_batches`).

Evaluation and prediction (:mod:`fimp.evaluate`, :mod:`fimp.predict`) load data through this
module, so they never import Lightning; :mod:`fimp.train.datamodule` wraps it for training.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from torch.utils.data import DataLoader, Dataset, Sampler

from fimp.data.cache import SceneCache
from fimp.data.features import SceneFeatures, collate, scene_to_features

__all__ = ["SceneDataset", "ShardGroupedBatchSampler", "make_loader", "resolve_shuffle"]

#: decoded bytes per byte of shard file (measured: 6.9 MB decoded from a 5.8 MB SUMO bench shard)
_DECODED_PER_FILE_BYTE = 1.5


def resolve_shuffle(
    root: str | Path, shards_per_group: int | str = "auto", max_shards_in_memory: int | str = "auto",
    memory_gb: float = 2.0,
) -> tuple[int, int]:
    """``(shards_per_group, max_shards_in_memory)`` for training on the cache at ``root``.

    ``"auto"`` for ``shards_per_group`` puts every shard in one group (a uniform shuffle of all
    scenes) when the decoded cache, estimated from its shard files, fits in ``memory_gb``;
    otherwise as many shards per group as fit (at least 1). ``"auto"`` for
    ``max_shards_in_memory`` keeps one group decoded (at least 8). Integers are used as given.
    The budget is per process: each DataLoader worker keeps its own decoded shards.
    """
    def _value(name: str, v: int | str) -> int | str:
        if v == "auto":
            return v
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"data.{name} must be a positive integer or 'auto', got {v!r}")
        return v

    group, lru = _value("shards_per_group", shards_per_group), _value("max_shards_in_memory", max_shards_in_memory)
    if group == "auto" or lru == "auto":
        if isinstance(memory_gb, bool) or not isinstance(memory_gb, (int, float)) or not memory_gb > 0:
            raise ValueError(f"data.shuffle_memory_gb must be a positive number, got {memory_gb!r}")
        files = SceneCache(root, max_shards_in_memory=1).shard_files
        sizes = [f.stat().st_size * _DECODED_PER_FILE_BYTE for f in files]
        if group == "auto":
            if sum(sizes) <= memory_gb * 1e9:
                group = max(1, len(files))
            else:
                group = max(1, min(len(files), int(memory_gb * 1e9 // max(1.0, float(np.mean(sizes))))))
        if lru == "auto":
            lru = max(8, int(group))
    return int(group), int(lru)


class SceneDataset(Dataset):
    """``dataset[i] -> SceneFeatures`` of scene i of a cache folder.

    The cache is opened lazily in each process (worker processes get their own LRU).

    Args:
        root: cache folder.
        max_shards_in_memory: decoded shards kept per process.
        limit: use only N scenes (``None``: all of them).
        spread: with ``limit``, take the N scenes evenly spaced over the whole cache instead of the
            first N. A SUMO cache is stored network by network and window by window, so its first
            scenes are one network's consecutive windows: a validation subset drawn from them
            selects checkpoints for that one network (the demo's first 96 val scenes are all
            network 0 of 2). Spread indices keep the cache order, so shards are still read in turn.
    """

    def __init__(self, root: str | Path, max_shards_in_memory: int = 8, limit: int | None = None,
                 spread: bool = False) -> None:
        self.root = Path(root)
        self.max_shards_in_memory = max_shards_in_memory
        self._cache: SceneCache | None = None
        cache = self.cache  # fail early, in the main process, with the cache's own message
        self.num_history, self.num_future, self.source = cache.num_history, cache.num_future, cache.source
        total = len(cache)
        self._len = total if limit is None else min(total, int(limit))
        # position -> cache index, increasing: the first N, or N evenly spaced
        self._index = np.arange(self._len, dtype=np.int64)
        if spread and self._len < total:
            self._index = self._index * total // max(1, self._len)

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

    def cache_index(self, i: int) -> int:
        """The cache index of this dataset's scene ``i``."""
        return int(self._index[i])

    def shard_ranges(self) -> list[range]:
        """The dataset positions of each shard's scenes, in shard order (empty shards left out)."""
        out = []
        for r in self.cache.shard_ranges():
            lo, hi = np.searchsorted(self._index, [r.start, r.stop])
            r = range(int(lo), int(hi))
            if len(r):
                out.append(r)
        return out

    def __getitem__(self, i: int) -> SceneFeatures:
        if not 0 <= i < self._len:
            raise IndexError(f"scene index {i} out of range ({self._len} scenes in {self.root})")
        return scene_to_features(self.cache[self.cache_index(i)])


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

    def num_unique(self, batch_index: int) -> int:
        """How many leading scenes of batch ``batch_index`` (of an iteration without skipped
        batches) are this rank's own; the rest repeat scenes of other ranks (the wrap-around
        padding above) and must not be counted twice by a metric. Padding only ever ends a
        rank's last batch."""
        own = len(range(self.rank, self._num, self.num_replicas)) if self.num_replicas > 1 else self._num
        start = int(batch_index) * self.batch_size
        return max(0, min(self.batch_size, own - start, self._per_rank() - start))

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
