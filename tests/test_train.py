"""Training plumbing: configs, the shard-grouped sampler, parameter groups, NaN stop, determinism.

Everything runs the real FIMP model at a tiny width on tiny synthetic caches (CPU, seconds).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from fimp.data.cache import CacheWriter
from fimp.data.synthetic import make_synthetic_scene
from fimp.train.config import ConfigError, apply_overrides, load_config
from fimp.train.datamodule import FimpDataModule, ShardGroupedBatchSampler

#: a FIMP small enough to train a few steps in about a second
TINY_MODEL = [
    "model.hidden=16",
    "model.heads=2",
    "model.encoder_layers=1",
    "model.history_agent_layers=1",
    "model.future_agent_layers=1",
    "model.temporal_layers=1",
    "model.top_k=3",
]


def make_cache(root: Path, shards: int = 3, per_shard: int = 4, base_seed: int = 0, prefix: str = "s",
               num_history: int = 20, num_future: int = 30, numeric_ids: bool = False) -> Path:
    """A tiny cache of synthetic scenes (6 agents, 40 lane segments each)."""
    w = CacheWriter(root, "synthetic", num_history, num_future)
    k = 0
    for s in range(shards):
        scenes = []
        for i in range(per_shard):
            sid = str(1000 + base_seed + k) if numeric_ids else f"{prefix}-{s}-{i}"
            scenes.append(make_synthetic_scene(num_agents=6, num_lanes=40, num_history=num_history,
                                               num_future=num_future, seed=base_seed + k, scene_id=sid))
            k += 1
        w.write(f"{s:03d}", scenes)
    w.finalize()
    return root


@pytest.fixture(scope="module")
def caches(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("caches")
    return make_cache(root / "train"), make_cache(root / "val", shards=1, base_seed=500, prefix="v")


def tiny_config(train: Path, val: Path | None, out: Path, *extra: str) -> dict:
    over = [f"out={out}", f"data.train={train}", "data.batch_size=4", "trainer.max_epochs=2",
            "trainer.checkpoint_every_n_steps=2", "trainer.progress_bar=false", "trainer.accelerator=cpu", "trainer.threads=1", *TINY_MODEL]
    if val is not None:
        over.append(f"data.val={val}")
    return load_config(None, over + list(extra))


# ---------------------------------------------------------------- config
def test_config_file_overrides_and_errors(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("seed: 3\nmodel: {preset: small, num_zones: 6}\noptim: {lr: 0.01}\n")
    cfg = load_config(p, ["optim.lr=2e-3", "data.batch_size=8", "model.top_k=4", "trainer.max_time=1.5"])
    assert cfg["seed"] == 3 and cfg["optim"]["lr"] == pytest.approx(2e-3)
    assert cfg["data"]["batch_size"] == 8 and cfg["trainer"]["max_time"] == 1.5
    assert cfg["model"] == {"preset": "small", "num_zones": 6, "top_k": 4}
    assert cfg["optim"]["weight_decay"] == pytest.approx(1e-4)  # default kept
    with pytest.raises(ConfigError, match="optim.lrr"):
        apply_overrides(cfg, ["optim.lrr=1"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(cfg, ["optim.lr"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("trainer: {max_epoch: 3}\n")
    with pytest.raises(ConfigError, match="trainer.max_epoch"):
        load_config(bad)


def test_shipped_configs_resolve():
    from fimp.train.module import resolve_model_config

    root = Path(__file__).resolve().parents[1] / "configs"
    av1 = load_config(root / "fimp-av1.yaml")
    m = resolve_model_config(av1["model"], 20, 30)
    assert (m["hidden"], m["top_k"], m["num_zones"], m["dropout"]) == (128, 10, 5, 0.1)
    assert (av1["data"]["batch_size"], av1["trainer"]["max_epochs"]) == (32, 64)
    assert (av1["optim"]["lr"], av1["optim"]["weight_decay"]) == (5e-4, 1e-4)
    av2 = resolve_model_config(load_config(root / "fimp-av2.yaml")["model"], 50, 60)
    assert (av2["num_history"], av2["num_future"]) == (50, 60)
    small = load_config(root / "fimp-sim-small.yaml")
    sm = resolve_model_config(small["model"], 20, 30)
    assert (sm["hidden"], sm["loc_parametrization"], sm["num_zones"], sm["top_k"]) == (32, "delta", 5, 10)
    assert (sm["dropout"], sm["cls_weight"]) == (0.0, 2.0)
    assert small["trainer"]["max_time"] <= 7 and small["trainer"]["accelerator"] == "cpu"
    with pytest.raises(ValueError, match="num_future"):
        resolve_model_config({"preset": "small", "num_future": 60}, 20, 30)
    with pytest.raises(ValueError, match="unknown model config"):
        resolve_model_config({"preset": "small", "hiden": 3}, 20, 30)


# ---------------------------------------------------------------- sampler
def _ranges(sizes):
    out, a = [], 0
    for s in sizes:
        out.append(range(a, a + s))
        a += s
    return out


def test_auto_shuffle_mixes_every_shard_when_the_cache_fits_and_groups_otherwise(tmp_path):
    """data.shards_per_group 'auto' (the default): one SUMO shard is one road network, so batches
    must mix every shard when memory allows; a budget too small for the cache falls back to groups
    of as many shards as fit; integers are used as given; bad values give one clear error."""
    from fimp.data.loader import resolve_shuffle
    from fimp.train.runner import TrainError, fit

    cache = make_cache(tmp_path / "six", shards=6, per_shard=4)
    assert resolve_shuffle(cache) == (6, 8)
    one_shard = max(f.stat().st_size for f in (cache).glob("shard-*.npz")) * 1.5
    assert resolve_shuffle(cache, memory_gb=2.5 * one_shard / 1e9) == (2, 8)  # 2 shards fit the budget
    assert resolve_shuffle(cache, memory_gb=1e-12) == (1, 8)
    assert resolve_shuffle(cache, 3, "auto") == (3, 8) and resolve_shuffle(cache, "auto", 20) == (6, 20)
    assert resolve_shuffle(cache, 4, 8) == (4, 8)
    dm = FimpDataModule(train=cache, batch_size=4)
    assert dm.shards_per_group == 6 and dm.datasets["train"].max_shards_in_memory == 8
    ranges = dm.datasets["train"].shard_ranges()
    shard_of = {i: k for k, r in enumerate(ranges) for i in r}
    first = [shard_of[int(i)] for i in ShardGroupedBatchSampler(ranges, 4, seed=0, shards_per_group=dm.shards_per_group).order()[:8]]
    grouped = [shard_of[int(i)] for i in ShardGroupedBatchSampler(ranges, 4, seed=0, shards_per_group=2).order()[:8]]
    assert len(set(grouped)) == 2 and len(set(first)) > 2  # the first 2 batches span more than one group's shards
    for bad, match in ((0, "shards_per_group"), ("all", "shards_per_group"), (True, "shards_per_group")):
        with pytest.raises(ValueError, match=match):
            resolve_shuffle(cache, bad)
    with pytest.raises(ValueError, match="max_shards_in_memory"):
        resolve_shuffle(cache, "auto", -1)
    with pytest.raises(ValueError, match="shuffle_memory_gb"):
        resolve_shuffle(cache, memory_gb=0)
    with pytest.raises(TrainError, match="data.shards_per_group must be a positive integer or 'auto'"):
        fit(tiny_config(cache, None, tmp_path / "bad", "data.shards_per_group=many"))


def test_sampler_covers_every_scene_once_and_is_seeded():
    ranges = _ranges([5, 7, 3, 6, 4, 5])
    s = ShardGroupedBatchSampler(ranges, batch_size=4, seed=1, shards_per_group=2)
    flat = [i for b in s for i in b]
    assert sorted(flat) == list(range(30)) and len(list(s)) == len(s) == 8
    again = [i for b in ShardGroupedBatchSampler(ranges, 4, seed=1, shards_per_group=2) for i in b]
    assert flat == again
    s.set_epoch(1)
    assert [i for b in s for i in b] != flat
    assert flat != list(range(30))
    # locality: the order is made of 3 groups, each covering exactly 2 whole shards
    shard_of = {i: k for k, r in enumerate(ranges) for i in r}
    order = [shard_of[int(i)] for i in ShardGroupedBatchSampler(ranges, 4, seed=1, shards_per_group=2).order()]
    pos, groups = 0, []
    for _ in range(3):
        shards = set()
        size = 0
        while len(shards) < 2 or (pos < len(order) and order[pos] in shards):
            shards.add(order[pos])
            pos += 1
        size = sum(len(ranges[k]) for k in shards)
        groups.append((shards, size))
    assert pos == len(order)
    assert set().union(*(g for g, _ in groups)) == set(range(6)) and sum(n for _, n in groups) == 30


def test_sampler_ddp_split_and_skip():
    ranges = _ranges([5, 6])
    parts = [ShardGroupedBatchSampler(ranges, 3, seed=0, num_replicas=2, rank=r) for r in range(2)]
    a = [i for b in parts[0] for i in b]
    b = [i for b in parts[1] for i in b]
    assert len(a) == len(b) == 6 and set(a) | set(b) == set(range(11))
    s = ShardGroupedBatchSampler(ranges, 3, seed=0)
    full = list(s)
    s.skip_batches = 2
    assert list(s) == full[2:]
    assert list(s) == full  # skipping applies to one iteration only
    no_shuffle = [i for b in ShardGroupedBatchSampler(ranges, 3, shuffle=False) for i in b]
    assert no_shuffle == list(range(11))


def test_datamodule_loaders(caches):
    train, val = caches
    dm = FimpDataModule(train=train, val=val, batch_size=5, num_workers=0, seed=0)
    batches = list(dm.train_dataloader())
    assert [b.num_scenes for b in batches] == [5, 5, 2]
    ids = [s for b in batches for s in b.scene_id]
    assert len(set(ids)) == 12
    vb = list(dm.val_dataloader())
    assert [s for b in vb for s in b.scene_id] == [f"v-0-{i}" for i in range(4)]
    assert (dm.num_history, dm.num_future) == (20, 30)
    with pytest.raises(ValueError, match="no test cache"):
        dm.test_dataloader()


def test_datamodule_worker_processes(caches):
    train, _ = caches
    single = FimpDataModule(train=train, batch_size=4, num_workers=0, seed=3).train_dataloader()
    multi = FimpDataModule(train=train, batch_size=4, num_workers=2, seed=3).train_dataloader()
    for a, b in zip(single, multi, strict=True):
        assert a.scene_id == b.scene_id
        assert torch.equal(a.hist_disp, b.hist_disp)


def test_datamodule_refuses_mixed_horizons(tmp_path, caches):
    other = make_cache(tmp_path / "av2", shards=1, per_shard=1, num_history=50, num_future=60)
    with pytest.raises(ValueError, match="different history/future horizons"):
        FimpDataModule(train=caches[0], val=other)


def test_scene_limits_are_spread_over_the_split_unless_asked_for_the_first_n(caches):
    train, _ = caches  # 3 shards of 4 scenes: s-<shard>-<i>
    dm = FimpDataModule(train=train, val=train, batch_size=4, limit_val_scenes=6, limit_train_scenes=3)
    val = [s for b in dm.val_dataloader() for s in b.scene_id]
    # every other scene, in cache order: all three shards (networks, for SUMO) are in the subset
    assert val == ["s-0-0", "s-0-2", "s-1-0", "s-1-2", "s-2-0", "s-2-2"]
    assert dm.datasets["val"].shard_ranges() == [range(0, 2), range(2, 4), range(4, 6)]
    assert sorted(s for b in dm.train_dataloader() for s in b.scene_id) == ["s-0-0", "s-1-0", "s-2-0"]
    first = FimpDataModule(train=train, val=train, batch_size=4, limit_val_scenes=6, limit_spread=False)
    assert [s for b in first.val_dataloader() for s in b.scene_id] == [f"s-{k // 4}-{k % 4}" for k in range(6)]
    assert first.datasets["val"].shard_ranges() == [range(0, 4), range(4, 6)]
    # a limit at or above the split's size is the whole split, in order
    whole = FimpDataModule(train=train, val=train, batch_size=4, limit_val_scenes=50)
    assert len(whole.datasets["val"]) == 12 and whole.datasets["val"].shard_ranges() == _ranges([4, 4, 4])
    for bad in (0, -2, 2.5, "ten", True):
        with pytest.raises(ValueError, match="data.limit_val_scenes must be a positive whole number"):
            FimpDataModule(train=train, val=train, limit_val_scenes=bad)
    with pytest.raises(ValueError, match="data.limit_spread must be true or false"):
        FimpDataModule(train=train, val=train, limit_spread="yes")


# ---------------------------------------------------------------- optimiser
def test_param_groups_decay_and_no_decay():
    from fimp.model import FIMP, FIMPConfig
    from fimp.train.module import param_groups

    model = FIMP(FIMPConfig.preset("small", hidden=16, heads=2))
    groups = param_groups(model, 0.1)
    decay, no_decay = groups[0]["params"], groups[1]["params"]
    assert groups[0]["weight_decay"] == 0.1 and groups[1]["weight_decay"] == 0.0
    ids = [id(p) for p in decay + no_decay]
    assert len(ids) == len(set(ids)) == len([p for p in model.parameters() if p.requires_grad])
    no_decay_ids = set(map(id, no_decay))
    for mod in model.modules():
        for name, p in mod.named_parameters(recurse=False):
            if isinstance(mod, (torch.nn.LayerNorm, torch.nn.Embedding)) or name.endswith("bias") or p.dim() < 2:
                assert id(p) in no_decay_ids, (type(mod).__name__, name)
            if isinstance(mod, torch.nn.Linear) and name == "weight":
                assert id(p) not in no_decay_ids



def test_make_optimizer_is_fused_adamw_over_the_groups_with_the_plain_update():
    """`fimp train`'s optimizer: AdamW over param_groups, fused on CPU, and three steps of it move
    every parameter as the per-tensor AdamW does (same lr, betas, decay groups)."""
    from fimp.model import FIMP, FIMPConfig
    from fimp.train.module import make_optimizer, param_groups

    torch.manual_seed(0)
    models = [FIMP(FIMPConfig.preset("small", hidden=16, heads=2)) for _ in range(2)]
    models[1].load_state_dict(models[0].state_dict())
    fused = make_optimizer(models[0], 1e-2, 0.1, (0.8, 0.99))
    plain = torch.optim.AdamW(param_groups(models[1], 0.1), lr=1e-2, betas=(0.8, 0.99))
    assert all(g["fused"] for g in fused.param_groups)
    assert [g["weight_decay"] for g in fused.param_groups] == [0.1, 0.0]
    start = [p.detach().clone() for p in models[0].parameters()]
    for step in range(3):
        torch.manual_seed(step)
        grads = [torch.randn_like(p) for p in models[0].parameters()]
        for model, opt in zip(models, (fused, plain), strict=True):
            for p, g in zip(model.parameters(), grads, strict=True):
                p.grad = g.clone()
            opt.step()
    for a, b, a0 in zip(models[0].parameters(), models[1].parameters(), start, strict=True):
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-5)
        assert float((a - a0).abs().max()) > 1e-2  # three steps of lr 1e-2 moved every tensor


# ---------------------------------------------------------------- training runs
def test_train_writes_checkpoints_and_logs(tmp_path, caches):
    from fimp.predict import load_checkpoint
    from fimp.train.runner import TrainError, fit

    cfg = tiny_config(*caches, tmp_path / "run", "optim.eta_min=1e-5")
    summary = fit(cfg)
    ck = tmp_path / "run" / "checkpoints"
    assert (ck / "last.ckpt").is_file() and (ck / "best.ckpt").is_file()
    assert summary["global_step"] == 6 and summary["epochs_completed"] == 2
    assert math.isfinite(summary["best_val_minFDE_6"])
    assert (tmp_path / "run" / "config.yaml").is_file() and (tmp_path / "run" / "train_summary.json").is_file()
    assert list((tmp_path / "run" / "logs").rglob("metrics.csv")) and list((tmp_path / "run" / "logs").rglob("events.out.tfevents*"))
    ckpt = load_checkpoint(ck / "last.ckpt")  # weights_only=True
    assert ckpt["fimp"]["model_config"]["hidden"] == 16 and ckpt["global_step"] == 6
    # the cosine schedule ends at eta_min
    lr = ckpt["optimizer_states"][0]["param_groups"][0]["lr"]
    assert lr == pytest.approx(1e-5, rel=1e-3)
    with pytest.raises(TrainError, match="--resume"):
        fit(cfg)  # refuses to overwrite an existing run


def test_step_budget_ends_training_and_the_schedule(tmp_path, caches):
    """trainer.max_steps (the ablation benchmark's budget) stops mid-epoch, with the cosine at its end."""
    from fimp.predict import load_checkpoint
    from fimp.train.runner import fit

    cfg = tiny_config(caches[0], None, tmp_path / "run", "trainer.max_steps=4", "trainer.max_epochs=-1",
                      "trainer.checkpoint_every_n_steps=100", "optim.eta_min=1e-5")
    summary = fit(cfg)
    assert summary["global_step"] == 4  # 3 steps per epoch: stopped inside the second epoch
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 4  # last.ckpt holds the final state, not the one of the last interval
    assert ckpt["optimizer_states"][0]["param_groups"][0]["lr"] == pytest.approx(1e-5, rel=1e-3)


@pytest.mark.parametrize("precision", ["32", "bf16-mixed"])
def test_fused_adamw_in_full_precision_and_clipping_under_mixed_precision(tmp_path, caches, precision):
    """fimp train steps the fused AdamW in full precision on CPU; under mixed precision with gradient
    clipping (which Lightning refuses for an optimizer that unscales itself) the unfused one. bf16
    autocast trains and validates (the GRU loops keep one dtype for the state and the projections)."""
    from fimp.predict import load_checkpoint
    from fimp.train.runner import fit

    cfg = tiny_config(*caches, tmp_path / "run", "trainer.max_epochs=1", f"trainer.precision={precision}",
                      "optim.grad_clip=1.0")
    summary = fit(cfg)
    assert summary["global_step"] == 3 and math.isfinite(summary["best_val_minFDE_6"])
    groups = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt")["optimizer_states"][0]["param_groups"]
    assert all(bool(g["fused"]) == (precision == "32") for g in groups)


@pytest.mark.parametrize("ema", ["null", "0.9"])
def test_validation_during_training_scores_the_current_weights(tmp_path, caches, ema):
    """The last validation of a run (after its last step) equals a fresh evaluation of last.ckpt:
    the fold cache must not carry weights folded at an earlier validation across fused AdamW
    steps or EMA swaps (until 2026-12-25 every validation after a run's first scored partly
    stale weights, and best.ckpt was usually the first validated one)."""
    from fimp.evaluate import evaluate
    from fimp.predict import Predictor
    from fimp.train.runner import fit

    cfg = tiny_config(*caches, tmp_path / "run", "trainer.max_epochs=3", "optim.lr=1e-2", f"trainer.ema_decay={ema}")
    summary = fit(cfg)
    fresh = evaluate(Predictor.from_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt"), caches[1])
    got = fresh["models"]["fimp"]
    for key in ("minFDE_6", "minFDE_1", "minADE_6"):
        assert summary["val"][f"val/{key}"] == pytest.approx(got[key], rel=1e-4, abs=1e-4), key


def test_same_seed_same_metrics(tmp_path, caches):
    from fimp.train.runner import fit

    a = fit(tiny_config(*caches, tmp_path / "a"))
    b = fit(tiny_config(*caches, tmp_path / "b"))
    assert a["val"] == b["val"] and a["val"]["val/minFDE_6"] > 0
    c = fit(tiny_config(*caches, tmp_path / "c", "seed=7"))
    assert c["val"]["val/minFDE_6"] != a["val"]["val/minFDE_6"]


def test_nan_loss_stops_with_scene_ids(tmp_path, caches):
    from fimp.model import FIMP, FIMPConfig
    from fimp.train.module import NonFiniteLossError
    from fimp.train.runner import fit

    seen: list[list[str]] = []

    class NaNOnThirdStep(FIMP):
        calls = 0

        def forward(self, batch):
            out = super().forward(batch)
            if self.training:
                type(self).calls += 1
                seen.append(list(batch.scene_id))
                if type(self).calls == 3:
                    out.loc = out.loc * float("nan")
            return out

    cfg = tiny_config(caches[0], None, tmp_path / "nan", "trainer.checkpoint_every_n_steps=1", "trainer.max_epochs=3")
    with pytest.raises(NonFiniteLossError) as err:
        fit(cfg, model_factory=lambda d: NaNOnThirdStep(FIMPConfig.from_dict(d)))
    msg = str(err.value)
    assert "non-finite loss" in msg and all(sid in msg for sid in seen[2])
    assert "step 2" in msg
    ckpt = torch.load(tmp_path / "nan" / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 2  # the state after the NaN step was never saved
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())
    assert np.isfinite(float(ckpt["state_dict"][next(iter(ckpt["state_dict"]))].sum()))


def test_cpu_time_is_recorded_and_accumulates_over_resumed_chunks(tmp_path, caches):
    """train_summary.json's cpu_time_s counts every --resume chunk: the clock travels in the
    checkpoint (a run folder from before the clock resumes from 0), and the CSV log carries
    train/cpu_minutes for learning curves against CPU time."""
    import csv
    import json

    from fimp.train.runner import fit

    run = tmp_path / "clock"
    log = "trainer.log_every_n_steps=1"
    first = fit(tiny_config(*caches, run, "trainer.max_epochs=1", log))
    assert first["global_step"] == 3 and first["cpu_time_s"] > 0
    saved = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)
    assert 0 < saved["callbacks"]["fimp.CpuClock"]["cpu_s"] <= first["cpu_time_s"]
    # pretend the first chunk cost 1000 CPU-s: the resumed total must start from there
    saved["callbacks"]["fimp.CpuClock"]["cpu_s"] = 1000.0
    torch.save(saved, run / "checkpoints" / "last.ckpt")
    second = fit(tiny_config(*caches, run, "trainer.max_epochs=2", log), resume=True)
    assert second["global_step"] == 6
    assert 1000.0 < second["cpu_time_s"] < 1000.0 + 4 * second["wall_time_s"] + 5.0
    assert json.loads((run / "train_summary.json").read_text())["cpu_time_s"] == second["cpu_time_s"]
    resumed = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)
    assert resumed["callbacks"]["fimp.CpuClock"]["cpu_s"] > 1000.0
    # a checkpoint without the clock's state (older run folders) resumes and counts from 0
    del resumed["callbacks"]["fimp.CpuClock"]
    torch.save(resumed, run / "checkpoints" / "last.ckpt")
    third = fit(tiny_config(*caches, run, "trainer.max_epochs=3", log), resume=True)
    assert third["global_step"] == 9 and 0 < third["cpu_time_s"] < 1000.0
    rows = []
    for log in sorted((run / "logs").glob("version_*/metrics.csv")):
        with open(log, newline="") as fh:
            rows += [float(r["train/cpu_minutes"]) for r in csv.DictReader(fh) if r.get("train/cpu_minutes")]
    assert rows and all(v > 0 for v in rows) and max(rows) > 1000.0 / 60.0


def test_ema_weights_are_validated_saved_and_resumed(tmp_path, caches):
    """trainer.ema_decay: the checkpoint's state_dict holds the averaged weights (what eval and the
    Predictor load), the raw ones travel beside them, and a run killed mid-way then resumed ends
    with the same averaged weights as an uninterrupted one."""
    from fimp.model import FIMP, FIMPConfig
    from fimp.predict import Predictor, load_checkpoint
    from fimp.train.runner import TrainError, fit

    decay = ["trainer.ema_decay=0.5"]  # a low decay: after a few steps the average differs clearly

    class DiesAtStepFour(FIMP):
        calls = 0

        def forward(self, batch):
            if self.training:
                type(self).calls += 1
                if type(self).calls == 4:
                    raise RuntimeError("simulated crash")
            return super().forward(batch)

    run = tmp_path / "ema"
    with pytest.raises(RuntimeError, match="simulated crash"):
        fit(tiny_config(*caches, run, *decay), model_factory=lambda d: DiesAtStepFour(FIMPConfig.from_dict(d), fast_path=True))
    ckpt = load_checkpoint(run / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 3  # the epoch-end checkpoint before the crash
    avg, raw = ckpt["state_dict"], ckpt["current_model_state"]
    assert avg.keys() == raw.keys()
    floats = [k for k in avg if avg[k].is_floating_point()]
    diff = [k for k in floats if not torch.equal(avg[k], raw[k])]
    assert diff  # averaged != raw weights
    pred = Predictor.from_checkpoint(run / "checkpoints" / "last.ckpt")
    assert torch.equal(pred.model.state_dict()[diff[0][len("model."):]], avg[diff[0]])  # loads the average
    # a run folder written before the lane options existed resumes (their defaults apply)
    raw_ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)
    for k in ("lane_features", "lane_distance_bias", "lane_distance_scale", "lane_context"):
        del raw_ckpt["fimp"]["model_config"][k]
    torch.save(raw_ckpt, run / "checkpoints" / "last.ckpt")
    fit(tiny_config(*caches, run, *decay), resume=True)
    resumed = load_checkpoint(run / "checkpoints" / "last.ckpt")
    assert resumed["global_step"] == 6
    summary = fit(tiny_config(*caches, tmp_path / "ema-full", *decay))
    # the summary names best.ckpt and its score also when the EMA callback comes first in the list
    assert summary["best_checkpoint"].endswith("best.ckpt") and math.isfinite(summary["best_val_score"])
    full = load_checkpoint(tmp_path / "ema-full" / "checkpoints" / "last.ckpt")
    for key in floats:
        torch.testing.assert_close(resumed["state_dict"][key], full["state_dict"][key], atol=1e-6, rtol=0)
    # bad values are refused before anything is written
    for bad in ("1.5", "abc", "true"):
        out = tmp_path / f"bad-{bad}"
        with pytest.raises(TrainError, match="ema_decay"):
            fit(tiny_config(*caches, out, f"trainer.ema_decay={bad}"))
        assert not out.exists()


def test_init_weights_starts_from_a_checkpoint_with_a_fresh_schedule(tmp_path, caches):
    """trainer.init_weights (``fimp train --init``): the weights of another run, step 0 and the full
    warm-up again; a checkpoint of another width is refused in one line naming the difference."""
    from fimp.predict import load_checkpoint
    from fimp.train.runner import TrainError, fit

    fit(tiny_config(caches[0], None, tmp_path / "a", "trainer.max_epochs=1"))
    first = tmp_path / "a" / "checkpoints" / "last.ckpt"
    w0 = load_checkpoint(first)["state_dict"]
    # zero steps of training after loading: max_steps=1 with lr 0 leaves the loaded weights unchanged
    fit(tiny_config(caches[0], None, tmp_path / "b", f"trainer.init_weights={first}", "trainer.max_steps=1",
                    "trainer.max_epochs=-1", "optim.lr=0.0", "optim.weight_decay=0.0"))
    b = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.ckpt")
    assert b["global_step"] == 1
    assert all(torch.equal(w0[k], b["state_dict"][k]) for k in w0)
    # a fresh run of the same seed without init starts elsewhere
    fit(tiny_config(caches[0], None, tmp_path / "c", "trainer.max_steps=1", "trainer.max_epochs=-1",
                    "optim.lr=0.0", "optim.weight_decay=0.0"))
    c = load_checkpoint(tmp_path / "c" / "checkpoints" / "last.ckpt")["state_dict"]
    assert any(not torch.equal(w0[k], c[k]) for k in w0)
    # regions and loss weights may change (no weight shape or meaning depends on them)
    fit(tiny_config(caches[0], None, tmp_path / "r", f"trainer.init_weights={first}", "trainer.max_steps=1",
                    "trainer.max_epochs=-1", "optim.lr=0.0", "optim.weight_decay=0.0", "model.lane_radius=20.0",
                    "model.cls_weight=1.0"))
    r = load_checkpoint(tmp_path / "r" / "checkpoints" / "last.ckpt")
    assert r["fimp"]["model_config"]["lane_radius"] == 20.0
    assert all(torch.equal(w0[k], r["state_dict"][k]) for k in w0)
    other = {"position": "delta", "delta": "position"}[r["fimp"]["model_config"]["loc_parametrization"]]
    with pytest.raises(TrainError, match="loc_parametrization"):
        fit(tiny_config(caches[0], None, tmp_path / "p", f"trainer.init_weights={first}",
                        f"model.loc_parametrization={other}"))
    with pytest.raises(TrainError, match="hidden"):
        fit(tiny_config(caches[0], None, tmp_path / "d", f"trainer.init_weights={first}", "model.hidden=8"))
    # a checkpoint written before the lane options existed (the shipped ones): their defaults apply
    old = torch.load(first, weights_only=False)
    for k in ("lane_features", "lane_distance_bias", "lane_distance_scale", "lane_context"):
        del old["fimp"]["model_config"][k]
    torch.save(old, tmp_path / "old.ckpt")
    fit(tiny_config(caches[0], None, tmp_path / "o", f"trainer.init_weights={tmp_path / 'old.ckpt'}",
                    "trainer.max_steps=1", "trainer.max_epochs=-1", "optim.lr=0.0", "optim.weight_decay=0.0"))
    o = load_checkpoint(tmp_path / "o" / "checkpoints" / "last.ckpt")["state_dict"]
    assert all(torch.equal(w0[k], o[k]) for k in w0)
    with pytest.raises(TrainError, match="lane_context: False there, True here"):
        fit(tiny_config(caches[0], None, tmp_path / "q", f"trainer.init_weights={tmp_path / 'old.ckpt'}",
                        "model.lane_context=true"))
    # a switch that only adds parameters (starting where the network is unchanged) may be turned on
    # over a checkpoint without it; turned off over one with it, it is a structural difference
    fit(tiny_config(caches[0], None, tmp_path / "g", f"trainer.init_weights={first}", "trainer.max_steps=1",
                    "trainer.max_epochs=-1", "optim.lr=0.0", "optim.weight_decay=0.0",
                    "model.confidence_lane_distance=true"))
    grown = load_checkpoint(tmp_path / "g" / "checkpoints" / "last.ckpt")["state_dict"]
    assert all(torch.equal(w0[k], grown[k]) for k in w0)
    assert torch.equal(grown["model.head.lane_weight"], torch.zeros(5))
    with pytest.raises(TrainError, match="confidence_lane_distance: True there, False here"):
        fit(tiny_config(caches[0], None, tmp_path / "h", f"trainer.init_weights={tmp_path / 'g' / 'checkpoints' / 'last.ckpt'}"))
    with pytest.raises(TrainError, match="init_weights.*does not exist"):
        fit(tiny_config(caches[0], None, tmp_path / "e", f"trainer.init_weights={tmp_path / 'none.ckpt'}"))


def test_cpu_training_tunes_malloc_unless_switched_off(tmp_path, caches, monkeypatch):
    """On the CPU `fimp train` raises glibc's malloc thresholds once (trainer.malloc_tune, default
    on) and records it in train_summary.json; malloc_tune=false leaves the allocator alone."""
    import fimp.train.runner as runner

    calls = []
    monkeypatch.setattr(runner, "tune_glibc_malloc", lambda: calls.append(1) or True)
    on = runner.fit(tiny_config(caches[0], None, tmp_path / "on", "trainer.max_epochs=1"))
    assert calls == [1] and on["malloc_tuned"] is True
    off = runner.fit(tiny_config(caches[0], None, tmp_path / "off", "trainer.max_epochs=1", "trainer.malloc_tune=false"))
    assert calls == [1] and off["malloc_tuned"] is False
    assert not runner._on_cpu({"accelerator": "gpu"}) and runner._on_cpu({"accelerator": "cpu"})


def test_cpu_training_records_its_c_kernels_and_says_why_one_is_missing(tmp_path, caches, monkeypatch, capsys):
    """train_summary.json lists the C kernels the CPU run used; where they cannot be built, the
    run still trains (PyTorch versions) and says once why, and FIMP_KERNELS=0 is silent."""
    import json

    import fimp.train.runner as runner
    from fimp.model import kernels

    kernels.kernel.cache_clear()
    try:
        summary = runner.fit(tiny_config(caches[0], None, tmp_path / "k", "trainer.max_epochs=1"))
        built = [n for n in kernels.KERNELS if kernels.kernel(n) is not None]
        assert summary["cpu_kernels"] == built
        from fimp.model.linear import onednn_enabled

        assert summary["cpu_onednn"] is onednn_enabled()
        assert json.loads((tmp_path / "k" / "train_summary.json").read_text())["cpu_kernels"] == built
        capsys.readouterr()
        monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
        monkeypatch.setenv("FIMP_KERNEL_CACHE", str(tmp_path / "empty-cache"))
        kernels.kernel.cache_clear()
        broken = runner.fit(tiny_config(caches[0], None, tmp_path / "nok", "trainer.max_epochs=1"))
        assert broken["cpu_kernels"] == [] and broken["global_step"] == summary["global_step"]
        said = capsys.readouterr().out
        assert f"C kernels {', '.join(kernels.KERNELS)} unavailable" in said and "no-such-cc" in said
        monkeypatch.setenv("FIMP_KERNELS", "0")
        kernels.kernel.cache_clear()
        off = runner.fit(tiny_config(caches[0], None, tmp_path / "off", "trainer.max_epochs=1"))
        assert off["cpu_kernels"] == [] and "unavailable" not in capsys.readouterr().out
        monkeypatch.setenv("FIMP_ONEDNN", "0")
        onednn_enabled.cache_clear()
        assert runner.fit(tiny_config(caches[0], None, tmp_path / "nodnn", "trainer.max_epochs=1"))["cpu_onednn"] is False
    finally:
        monkeypatch.undo()
        from fimp.model.linear import onednn_enabled

        onednn_enabled.cache_clear()
        kernels.kernel.cache_clear()


def test_tuned_malloc_reuses_large_blocks_instead_of_page_faulting_them_again():
    """The effect itself, in fresh processes (the setting is process-wide): after tuning, a freed
    64 MB block is reused, so writing a new one costs no page faults; with glibc's defaults every
    such block is a fresh mmap, faulted page by page. (The 2^34 trim threshold of before wrapped
    to 0 in mallopt's C int and re-faulted every block as well.)"""
    import subprocess
    import sys

    code = (
        "import ctypes, resource, sys\n"
        "from fimp._malloc import tune_glibc_malloc\n"
        "tuned = sys.argv[1] == '1' and tune_glibc_malloc()\n"
        "libc = ctypes.CDLL('libc.so.6')\n"
        "libc.malloc.restype = ctypes.c_void_p; libc.malloc.argtypes = [ctypes.c_size_t]\n"
        "libc.free.argtypes = [ctypes.c_void_p]\n"
        "libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]\n"
        "faults = []\n"
        "for _ in range(4):\n"
        "    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "    p = libc.malloc(64 << 20); libc.memset(p, 1, 64 << 20); libc.free(p)\n"
        "    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)\n"
        "print(int(tuned), max(faults[1:]))\n"
    )
    out = {}
    for arg in ("0", "1"):
        res = subprocess.run([sys.executable, "-c", code, arg], capture_output=True, text=True, check=True)
        out[arg] = tuple(map(int, res.stdout.split()))
    if out["1"][0] == 0:
        pytest.skip("not glibc: mallopt is unavailable")
    pages = 64 * 2**20 // 4096
    assert out["0"][1] > pages // 2  # default: every 64 MB block is mapped (and faulted) again
    assert out["1"][1] < pages // 20  # tuned: the freed block is reused
