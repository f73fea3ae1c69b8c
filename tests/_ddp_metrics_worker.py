"""Worker of the two-process (gloo) metric test in test_metric_paths.py; kept free of Lightning and
of the test modules so that the spawned interpreters start quickly."""

from __future__ import annotations

import json
import os
from pathlib import Path


def run(rank: int, world: int, cache: str, port: int, out_dir: str) -> None:
    """Validate the constant-velocity baseline on this rank's share of ``cache`` and all-reduce."""
    import torch
    import torch.distributed as dist

    from fimp.baselines import constant_velocity
    from fimp.data.loader import SceneDataset, make_loader
    from fimp.metrics import MetricAccumulator

    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        sampler_loader = make_loader(SceneDataset(cache), 3, shuffle=False, num_replicas=world, rank=rank)
        acc, seen = MetricAccumulator(), []
        for i, batch in enumerate(sampler_loader):
            n = sampler_loader.batch_sampler.num_unique(i)
            seen += batch.scene_id[:n]
            if n == 0:
                continue
            keep = batch if n == batch.num_scenes else _head(batch, n)
            acc.update_batch(keep, *constant_velocity(keep))

        def reduce_sum(t: torch.Tensor) -> torch.Tensor:
            dist.all_reduce(t)
            return t

        acc.all_reduce(reduce_sum)
        Path(out_dir, f"rank{rank}.json").write_text(json.dumps({"metrics": acc.compute(), "seen": seen}))
    finally:
        dist.destroy_process_group()


def _head(batch, n):
    import dataclasses

    return type(batch)(**{f.name: getattr(batch, f.name)[:n] for f in dataclasses.fields(batch)})
