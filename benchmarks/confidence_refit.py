"""Is it the ranking of the modes that puts the most probable endpoint off the map? (confidence re-fit experiment)

    python benchmarks/confidence_refit.py --ckpt sim-av2 --train data/sim-wide-av2-v4/train \\
        --val data/sim-bench-av2-v4/val --val-limit 1000 --lambdas 0,0.3,1,3

A trained FIMP puts its most probable endpoint off the lanes far more often than the ground truth
does (``offroad_rate`` against ``gt_offroad_rate``, see ``benchmarks/offroad.py``). Either the
confidence head ranks a bad mode first while a good one is among the M modes, or the modes
themselves are off the map. This experiment separates the two by keeping every trajectory fixed
and changing only the ranking:

1. **Collect** (no gradients, one torch thread): the checkpoint runs frozen over every
   ``--stride``-th scene of ``--train``; a forward hook on ``model.head.confidence`` captures its
   input, the trunk feature of the last future step of every mode ([A * M, C] for the real agents
   in ``agent_mask`` row-major order). Per predicted agent with ground truth (``predict_mask &
   agent_mask`` and any valid future step, the agents the paper's loss trains d on) it keeps the
   features [M, C], the endpoint errors [M] (:func:`fimp.train.loss.endpoint_error`) and the WTA
   (min-ADE) mode (:func:`fimp.train.loss.wta_best_mode`). Over the first ``--val-limit`` scenes of
   ``--val``, read through the loader of ``fimp eval`` (:meth:`fimp.predict.Predictor.iter_cache`),
   it keeps each batch, its locations, its probabilities and the hooked features for re-scoring.
2. **Rows** of the result, every one scored by :class:`fimp.metrics.MetricAccumulator` and
   :class:`fimp.metrics.ProtocolMetricAccumulator` on the same val batches with the locations
   unchanged and only the probabilities replaced:

   * ``shipped``: the checkpoint's own probabilities (the numbers of ``fimp eval``).
   * ``lambda=L`` for each L of ``--lambdas``: a copy of the checkpoint's confidence MLP, trained
     from its weights with Adam (``--lr``, minibatches of 512 agents, ``--epochs`` epochs, seeded by
     ``--seed``; the same minibatch order for every L) on ``smooth_l1(d, e) + L * cross_entropy(-d,
     wta)``, ``d = softplus(MLP(feature))``; the probabilities are ``softmax(-d)`` as in the model.
     L = 0 is the paper's own objective (:func:`fimp.train.loss.fimp_loss`) re-run on the frozen
     trunk; L > 0 adds a direct classification term for the WTA mode. ``--epochs 0`` leaves the copy
     untouched, so ``lambda=0`` with 0 epochs reproduces ``shipped`` (a check of the re-scoring).
   * ``oracle_minFDE``: the top mode is each agent's min-FDE mode (the metric's own FDE, world
     frame), ``oracle_minADE`` its min-ADE (WTA) mode; probability 0.9 + 0.1 / M on that mode and
     0.1 / M on the others.

How to read it. With M <= 6 the set of the top-6 modes is all modes, so ``minFDE_6``,
``world_minFDE_6`` and ``turning_minFDE_6`` are the same in every row (for M > 6 the top-6 set
depends on the ranking and ``minFDE_M`` is the invariant one). The ranking shows in ``minFDE_1``,
``brierFDE_6``, ``overlap_rate`` (most probable world) and ``offroad_rate``. ``oracle_minFDE`` has
``minFDE_1 == minFDE_6`` by construction: no confidence head can rank better for the endpoint. If
even the oracles' most probable endpoint is offroad at a rate well above ``gt_offroad_rate``, no
re-ranking (re-fitted head or otherwise) can fix the offroad rate: the trajectories themselves must
move (a change of the trunk or the decoder, not of the confidence). ``offroad_floor`` (every mode of
a scored agent ends off the map) is the lowest offroad rate any ranking of these modes could reach.

Writes ``OUT/NAME.json`` (rows, collection and fit CPU seconds, machine, checkpoint, data, scene and
agent counts, arguments) and ``OUT/NAME.md`` (the table), and prints the table. It fits on train and
scores on val, by convention: the test split must not steer the next recipe.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

if str(Path(__file__).resolve().parent) not in sys.path:  # the shared helpers of benchmarks/ablation
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation.common import write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results"
#: agents per minibatch of the confidence fit
FIT_BATCH = 512
#: probability of the oracle's top mode beyond the uniform share (0.9 + 0.1 / M in all)
ORACLE_TOP = 0.9
#: metric keys kept in every row
KEYS = ("minFDE_6", "minFDE_1", "brierFDE_6", "world_minFDE_6", "overlap_rate", "overlap_rate_all_worlds",
        "offroad_rate", "gt_offroad_rate", "turning_minFDE_6", "all_minFDE_1")


class _Grab:
    """Forward hook on ``model.head.confidence``: keeps (a contiguous copy of) the input of its last call."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.calls: list[torch.Tensor] = []
        self.handle = module.register_forward_hook(self._hook)

    def _hook(self, module: torch.nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        self.calls.append(inputs[0].detach().clone(memory_format=torch.contiguous_format))

    def take(self) -> torch.Tensor:
        if len(self.calls) != 1:
            raise RuntimeError(f"the confidence MLP ran {len(self.calls)} times in one forward pass, expected once")
        return self.calls.pop()

    def remove(self) -> None:
        self.handle.remove()


def _open(path: Path, what: str, want: tuple[Any, Any], ckpt: str) -> Any:
    """The SceneCache at ``path``, with the one-line errors of the CLI."""
    from fimp.data.cache import CacheError, SceneCache

    try:
        cache = SceneCache(path, max_shards_in_memory=2)
    except CacheError as e:
        raise SystemExit(f"confidence_refit: {e}") from None
    if want[0] is not None and (cache.num_history, cache.num_future) != want:
        raise SystemExit(f"confidence_refit: {path} has {cache.num_history} history / {cache.num_future} future "
                         f"steps, the model {ckpt} was trained for {want[0]} / {want[1]}")
    if not len(cache):
        raise SystemExit(f"confidence_refit: {path} holds no scenes")
    return cache


def training_rows(batch: Any, out: Any, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(features [R, M, C], endpoint errors [R, M], WTA mode [R]) of the agents the paper trains d on.

    ``feats`` [A * M, C] is the hooked confidence input of the real agents (``agent_mask`` row-major,
    M modes each). The rows kept are the predicted agents with any valid future step, as in
    :func:`fimp.train.loss.fimp_loss`.
    """
    from fimp.train.loss import endpoint_error, wta_best_mode

    am = batch.agent_mask
    m = out.loc.shape[2]
    f = feats.reshape(int(am.sum()), m, -1)
    mask = batch.fut_mask & (batch.predict_mask & am)[..., None]
    sel = mask.any(-1)[am]  # [A] of the real agents
    loc = out.loc[am][sel]
    gt = batch.fut[am][sel].to(loc.dtype)
    valid = mask[am][sel]
    return f[sel], endpoint_error(loc, gt, valid), wta_best_mode(loc, gt, valid)


def collect(predictor: Any, train: Any, val_path: Path, stride: int, val_limit: int, batch_size: int,
            progress: bool = True) -> dict[str, Any]:
    """Stage 1 (see the module docstring): the train rows and the val batches to re-score."""
    from tqdm import tqdm

    from fimp.data.features import collate, scene_to_features

    grab = _Grab(predictor.model.head.confidence)
    try:
        idx = list(range(0, len(train), stride))
        feats, errs, wtas = [], [], []
        t0 = time.process_time()
        with torch.no_grad():
            for k in tqdm(range(0, len(idx), batch_size), desc="collect train", unit="batch", disable=not progress,
                          leave=False):
                batch = collate([scene_to_features(train[i]) for i in idx[k:k + batch_size]])
                out = predictor.run(batch)
                f, e, w = training_rows(batch, out, grab.take())
                feats.append(f)
                errs.append(e)
                wtas.append(w)
            val: list[tuple[Any, torch.Tensor, torch.Tensor, torch.Tensor]] = []
            for batch, out, _ in predictor.iter_cache(val_path, batch_size=batch_size, limit=val_limit,
                                                      progress=progress, desc="collect val"):
                val.append((batch, out.loc, out.prob, grab.take()))
        cpu = time.process_time() - t0
    finally:
        grab.remove()
    return {"F": torch.cat(feats), "E": torch.cat(errs), "W": torch.cat(wtas), "val": val,
            "num_train_scenes": len(idx), "cpu_s": cpu}


def head_probabilities(head: torch.nn.Module, batch: Any, feats: torch.Tensor, num_modes: int) -> torch.Tensor:
    """[B, N, M] probabilities of a confidence MLP on hooked features, as the model computes them."""
    from fimp.model.history import to_dense

    d = F.softplus(head(feats))[:, 0].reshape(-1, num_modes)
    return torch.softmax(-to_dense(d, batch.agent_mask), dim=-1)


def fit(head0: torch.nn.Module, feats: torch.Tensor, err: torch.Tensor, wta: torch.Tensor, lam: float,
        epochs: int, lr: float, seed: int) -> tuple[torch.nn.Module, list[float]]:
    """A copy of ``head0`` trained on ``smooth_l1(d, e) + lam * CE(-d, wta)``; returns it and the mean loss per epoch."""
    head = copy.deepcopy(head0).train()
    for p in head.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    r, m, c = feats.shape
    losses = []
    for _ in range(epochs):
        perm = torch.randperm(r, generator=gen)
        tot, n = 0.0, 0
        for k in range(0, r, FIT_BATCH):
            i = perm[k:k + FIT_BATCH]
            d = F.softplus(head(feats[i].reshape(-1, c)))[:, 0].reshape(-1, m)
            loss = F.smooth_l1_loss(d, err[i])
            if lam:
                loss = loss + lam * F.cross_entropy(-d, wta[i])
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(i)
            n += len(i)
        losses.append(tot / max(n, 1))
    return head.eval(), losses


def oracle_probabilities(batch: Any, loc: torch.Tensor, kind: str) -> torch.Tensor:
    """[B, N, M] probabilities whose top mode is the min-FDE (``kind='fde'``) or min-ADE (``'ade'``) mode.

    The FDE is the metric's own (:func:`fimp.metrics.displacement_errors` on the world-frame path of
    :meth:`fimp.metrics.MetricAccumulator.update_batch`, first minimum), so the top mode's FDE is
    exactly the minimum the metric takes; the ADE mode is the loss's WTA mode.
    """
    from fimp.metrics import displacement_errors
    from fimp.train.loss import wta_best_mode

    m = loc.shape[2]
    if kind == "fde":
        _, fde, _ = displacement_errors(batch.agent_to_world(loc.detach()), batch.agent_to_world(batch.fut),
                                        batch.fut_mask)
        best = torch.from_numpy(np.argmin(np.where(np.isnan(fde), np.inf, fde), axis=-1))
    elif kind == "ade":
        best = wta_best_mode(loc, batch.fut.to(loc.dtype), batch.fut_mask)
    else:
        raise ValueError(f"unknown oracle {kind!r}")
    return F.one_hot(best, m).to(loc.dtype) * ORACLE_TOP + (1.0 - ORACLE_TOP) / m


def offroad_floor(batch: Any, loc: torch.Tensor) -> tuple[int, int]:
    """(scored agents of scenes with lanes whose every mode ends off the map, such agents in all).

    The endpoint, threshold and frame of ``offroad_rate``; no ranking can bring these on the map.
    """
    from fimp.metrics import OFFROAD_THRESHOLD, distance_to_segments

    pred = batch.agent_to_scene(loc.detach().float()).numpy()[:, :, :, -1]  # [B, N, M, 2]
    scored = (batch.scored_mask & batch.predict_mask & batch.agent_mask & batch.fut_mask.any(-1)).numpy()
    lm = batch.lane_mask.numpy()
    ls, le = batch.lane_start.double().numpy(), batch.lane_end.double().numpy()
    off = n = 0
    for s in range(pred.shape[0]):  # one scene at a time: [P, L] distances stay small
        idx = np.flatnonzero(scored[s])
        if not len(idx) or not lm[s].any():
            continue
        pts = pred[s, idx].reshape(1, -1, 2)
        d = distance_to_segments(pts, ls[s:s + 1], le[s:s + 1], lm[s:s + 1])[0].reshape(len(idx), -1)
        off += int((d > OFFROAD_THRESHOLD).all(-1).sum())
        n += len(idx)
    return off, n


def score(val: list, num_modes: int, probs: Any) -> dict[str, Any]:
    """Metrics of the val batches with the probabilities ``probs(batch, loc, prob, feats)`` (loc unchanged)."""
    from fimp.metrics import MetricAccumulator, ProtocolMetricAccumulator, metric_ks

    ks = metric_ks(num_modes)
    acc, proto = MetricAccumulator(ks=ks), ProtocolMetricAccumulator(ks=ks)
    with torch.no_grad():
        for batch, loc, prob0, feats in val:
            prob = probs(batch, loc, prob0, feats)
            acc.update_batch(batch, loc, prob)
            proto.update_batch(batch, loc, prob)
    r = {**acc.compute(), **proto.compute()}
    keys = KEYS + ((f"minFDE_{num_modes}",) if num_modes > 6 else ())
    return {k: float(r[k]) for k in keys} | {"num_focal": int(r["num_focal"]), "num_scenes": int(r["num_scenes"])}


def parse_lambdas(text: str) -> list[float]:
    """``0,0.3,1`` -> [0.0, 0.3, 1.0]; SystemExit unless a non-empty list of distinct finite numbers >= 0."""
    try:
        lams = [float(x) for x in text.split(",")]
    except ValueError:
        raise SystemExit(f"confidence_refit: --lambdas must be comma-separated numbers, got {text!r}") from None
    if not lams or any(not math.isfinite(x) or x < 0 for x in lams):
        raise SystemExit(f"confidence_refit: --lambdas must be finite numbers >= 0, got {text!r}")
    if len({f"{x:g}" for x in lams}) != len(lams):
        raise SystemExit(f"confidence_refit: --lambdas lists a value twice: {text!r}")
    return lams


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The whole experiment for parsed CLI arguments; raises SystemExit on bad input."""
    from fimp.data.cache import CacheError
    from fimp.predict import CheckpointError, Predictor

    lams = parse_lambdas(args.lambdas)
    for name, v, lo in (("--stride", args.stride, 1), ("--val-limit", args.val_limit, 1), ("--epochs", args.epochs, 0),
                        ("--batch-size", args.batch_size, 1)):
        if v < lo:
            raise SystemExit(f"confidence_refit: {name} must be >= {lo}, got {v}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise SystemExit(f"confidence_refit: --lr must be a positive number, got {args.lr}")
    # the caches first: a missing folder is the commonest mistake and the cheapest to report
    for what, path in (("train", args.train), ("val", args.val)):
        if not Path(path).is_dir():
            raise SystemExit(f"confidence_refit: no {what} scene cache at {path} "
                             "(a folder written by fimp data sim / fimp data prepare)")
    try:
        predictor = Predictor.from_checkpoint(args.ckpt)
    except CheckpointError as e:
        raise SystemExit(f"confidence_refit: {e}") from None
    want = (predictor.num_history, predictor.num_future)
    train = _open(args.train, "train", want, args.ckpt)
    _open(args.val, "val", want, args.ckpt)
    num_modes = int(predictor.meta["model_config"]["num_modes"])

    try:
        c = collect(predictor, train, args.val, args.stride, args.val_limit, args.batch_size,
                    progress=not args.no_progress)
    except CacheError as e:  # a shard that fails its checks when read
        raise SystemExit(f"confidence_refit: {e}") from None
    if not len(c["F"]):
        raise SystemExit(f"confidence_refit: no predicted agent with ground truth in the scenes of {args.train}")
    if not any(bool(b.fut_mask.any()) for b, *_ in c["val"]):
        raise SystemExit(f"confidence_refit: {args.val} has no ground-truth future (a test split?)")
    val = c["val"]
    head0 = predictor.model.head.confidence

    rows: dict[str, dict[str, Any]] = {"shipped": score(val, num_modes, lambda b, loc, p, f: p)}
    fits: dict[str, dict[str, Any]] = {}
    for lam in lams:
        name = f"lambda={lam:g}"
        t0 = time.process_time()
        head, losses = fit(head0, c["F"], c["E"], c["W"], lam, args.epochs, args.lr, args.seed)
        fits[name] = {"lambda": lam, "cpu_s": time.process_time() - t0, "epoch_loss": losses}
        rows[name] = score(val, num_modes, lambda b, loc, p, f, h=head: head_probabilities(h, b, f, num_modes))
    for name, kind in (("oracle_minFDE", "fde"), ("oracle_minADE", "ade")):
        rows[name] = score(val, num_modes, lambda b, loc, p, f, k=kind: oracle_probabilities(b, loc, k))
    off = [offroad_floor(b, loc) for b, loc, _, _ in val]
    n_off, n_lanes = sum(o for o, _ in off), sum(n for _, n in off)
    return {
        "checkpoint": str(args.ckpt), "train": str(args.train), "val": str(args.val), "num_modes": num_modes,
        "num_train_scenes": c["num_train_scenes"], "num_train_agents": len(c["F"]),
        "num_val_scenes": sum(b.num_scenes for b, *_ in val), "rows": rows,
        "offroad_floor": n_off / n_lanes if n_lanes else float("nan"), "offroad_floor_agents": n_lanes,
        "collect_cpu_s": c["cpu_s"], "fits": fits,
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }


def _f(v: Any, nd: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and v != v) else f"{v:.{nd}f}"


def markdown(res: dict[str, Any]) -> str:
    """The table of the rows, and what the oracle rows mean."""
    a = res["args"]
    fit_s = ", ".join(f"{v['cpu_s']:.0f}" for v in res["fits"].values()) or "none"
    lines = [f"# Confidence re-fit of `{res['checkpoint']}`", "",
             f"Fit on {res['num_train_agents']} agents of {res['num_train_scenes']} scenes of `{res['train']}` "
             f"(stride {a['stride']}); scored on {res['num_val_scenes']} scenes of `{res['val']}`; "
             f"{a['epochs']} epochs, lr {a['lr']:g}, seed {a['seed']}; {res['machine']}; collection "
             f"{res['collect_cpu_s']:.0f} CPU s, fits {fit_s} CPU s.",
             "", "| row | minFDE_6 | minFDE_1 | brier-minFDE_6 | world minFDE_6 | overlap | offroad (GT) | turning minFDE_6 |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in res["rows"].items():
        lines.append(f"| {name} | {_f(r['minFDE_6'])} | {_f(r['minFDE_1'])} | {_f(r['brierFDE_6'])} | "
                     f"{_f(r['world_minFDE_6'])} | {_f(r['overlap_rate'])} | {_f(r['offroad_rate'])} "
                     f"({_f(r['gt_offroad_rate'])}) | {_f(r['turning_minFDE_6'])} |")
    lines += ["", "Oracle rows rank each agent's min-FDE (`oracle_minFDE`) or min-ADE (`oracle_minADE`) mode first: no "
              "confidence head ranks better, so an oracle offroad rate well above the ground truth's means no re-ranking "
              "can fix it and the trajectories themselves must move. "
              f"Every mode off the map (the floor of any ranking): {_f(res['offroad_floor'])} of "
              f"{res['offroad_floor_agents']} scored agents."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True, help="shipped model name or checkpoint file")
    ap.add_argument("--train", type=Path, required=True, help="scene cache to fit the confidence MLP on")
    ap.add_argument("--val", type=Path, required=True, help="scene cache with ground truth to score on (a val split)")
    ap.add_argument("--stride", type=int, default=3, help="every N-th train scene")
    ap.add_argument("--val-limit", type=int, default=1000, help="the first N val scenes")
    ap.add_argument("--lambdas", default="0,0.3,1,3", help="weights of the cross-entropy term, comma-separated")
    ap.add_argument("--epochs", type=int, default=4, help="epochs of each fit (0: the checkpoint's own MLP)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch-size", type=int, default=32, help="scenes per forward pass while collecting")
    ap.add_argument("--seed", type=int, default=0, help="seed of the minibatch order")
    ap.add_argument("--name", default="confidence_refit", help="output file stem")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.val.name == "test":
        print(f"confidence_refit: note: {args.val} is a test split; by convention this is measured on validation data",
              file=sys.stderr)
    res = run(args)
    write_results(args.out, args.name, res, markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
