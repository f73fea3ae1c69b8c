"""Inference API: load a checkpoint, predict scenes, get world-frame trajectories back.

Example::

    from fimp import Predictor
    from fimp.data.cache import SceneCache

    predictor = Predictor.from_checkpoint("outputs/demo/run/checkpoints/best.ckpt")
    # or a shipped model: Predictor.from_pretrained("ethucy-eth")
    scene = SceneCache("data/sim-demo/test")[0]
    pred = predictor.predict(scene)
    pred.trajectories   # [N, 6, T, 2] world frame, float64
    pred.probabilities  # [N, 6], each row sums to 1
    pred.track_id[pred.predicted]   # the agents that were predicted

Checkpoints are read with ``torch.load(weights_only=True)`` (no pickled code runs). The model
config is stored in the checkpoint as a plain dict; a checkpoint of another format version, or
whose weights do not fit its config, fails with a message saying so.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fimp.checkpoint import CheckpointError, read_checkpoint
from fimp.data.features import Batch, collate, scene_to_features
from fimp.data.scene import Scene, SceneError
from fimp.metrics import OFFROAD_THRESHOLD

__all__ = ["BACKENDS", "CheckpointError", "Prediction", "Predictor", "apply_map_prior"]

#: inference backends of :class:`Predictor` (``torchscript`` / ``onnxruntime`` run the model
#: traced by :mod:`fimp.export`, which checks nothing here: ``fimp export`` is the checked path)
BACKENDS = ("torch", "torchscript", "onnxruntime")


@dataclass(eq=False)
class Prediction:
    """Predictions for one scene, world frame.

    Agents are the scene's agents with at least one valid history step, in scene order
    (future-only tracks are not predicted and not listed).

    Attributes:
        scene_id: the scene's id.
        track_id: str [N].
        trajectories: float64 [N, M, T, 2], future steps 1..T after the current step.
        probabilities: float32 [N, M] mode probabilities (rows sum to 1).
        predicted: bool [N], agents the model predicts (observed now with >= 2 history steps);
            rows of the others are meaningless.
        scored: bool [N], agents the benchmark scores.
        focal_index: row of the focal agent.
    """

    scene_id: str
    track_id: np.ndarray
    trajectories: np.ndarray
    probabilities: np.ndarray
    predicted: np.ndarray
    scored: np.ndarray
    focal_index: int

    @property
    def focal_trajectories(self) -> np.ndarray:
        return self.trajectories[self.focal_index]

    @property
    def focal_probabilities(self) -> np.ndarray:
        return self.probabilities[self.focal_index]


def load_checkpoint(path: str | Path) -> dict:
    """``torch.load(weights_only=True)`` of a fimp checkpoint, with checks and clear errors.

    ``path`` is a checkpoint file, or the name of a shipped model (``sim-av1``, ``ethucy-eth``, ...;
    see :mod:`fimp.pretrained`) when no file of that name exists. The file itself is read by
    :func:`fimp.checkpoint.read_checkpoint`.
    """
    from fimp import pretrained

    path = Path(path)
    if not path.exists() and pretrained.looks_like_name(path):
        try:  # not a file but a name: a shipped checkpoint (fimp.pretrained)
            path = pretrained.path(str(path))
        except pretrained.PretrainedError as e:
            raise CheckpointError(str(e)) from None
    return read_checkpoint(path)


def _check_map_prior(weight: float | None, radius: float) -> None:
    if weight is not None and not (0.0 <= weight <= 1.0):  # NaN fails the comparison too
        raise ValueError(f"map prior weight must be within [0, 1], got {weight}")
    if not (0.0 < radius < math.inf):
        raise ValueError(f"map prior radius must be a positive number of metres, got {radius}")


def apply_map_prior(batch: Batch, out: Any, weight: float = 0.0, radius: float = OFFROAD_THRESHOLD) -> Any:
    """Re-weight the mode probabilities by a map prior (inference only; not in the paper).

    A mode whose endpoint lies farther than ``radius`` metres from every lane centerline segment of
    its scene has its probability multiplied by ``weight``; each agent's probabilities are then
    renormalised. ``weight=0`` ranks every mode that ends on the map above every mode that does not
    (the trajectories are unchanged, so minADE_6 / minFDE_6 are too); an agent with no mode on the map,
    and every agent of a scene without lanes, keeps the model's probabilities. The default radius is
    the ``offroad_rate`` metric's threshold (:data:`fimp.metrics.OFFROAD_THRESHOLD`).

    Args:
        batch: the collated batch the output belongs to.
        out: a FIMPOutput (``loc`` [B, N, M, T, 2] agent frame, ``prob`` [B, N, M]).
        weight: factor in [0, 1] for the modes that end off the map (1: no change).
        radius: metres from the nearest centerline beyond which an endpoint is off the map (> 0).
    Returns:
        a copy of ``out`` with the new ``prob`` (same dtype and device).
    """
    from fimp.data.geometry import centerline_distance

    _check_map_prior(weight, radius)
    if weight == 1.0:
        return out
    b, n, m, t, _ = out.loc.shape
    end = batch.agent_to_scene(out.loc[:, :, :, t - 1:t]).float()[:, :, :, 0]  # [B, N, M, 2] scene frame
    scene = torch.arange(b, device=end.device)[:, None, None].expand(b, n, m).reshape(-1)
    dist = centerline_distance(end.reshape(-1, 2), scene, batch.lane_start.float(), batch.lane_end.float(),
                         batch.lane_mask)  # inf in scenes without lanes
    off = (dist > radius).reshape(b, n, m) & torch.isfinite(dist).reshape(b, n, m)
    prob = out.prob.float() * torch.where(off, weight, 1.0)
    total = prob.sum(-1, keepdim=True)
    # every mode off the map: nothing to prefer, keep the model's ranking
    prob = torch.where(total > 0, prob / total.clamp_min(torch.finfo(prob.dtype).tiny), out.prob.float())
    return dataclasses.replace(out, prob=prob.to(out.prob.dtype))


class Predictor:
    """A trained model in eval mode plus the scene -> prediction plumbing the CLI uses.

    ``backend`` (one of :data:`BACKENDS`) picks what runs the forward pass: ``torch`` (the
    module itself), ``torchscript`` or ``onnxruntime`` (the model traced once at construction
    by :mod:`fimp.export`; onnxruntime needs ``pip install 'fimp[export]'`` and the CPU).
    ``self.model`` is always the PyTorch module. ``map_prior`` (a weight in [0, 1], None = off)
    re-weights the probabilities of modes that end off the map after every forward pass
    (:func:`apply_map_prior`, radius ``map_prior_radius``).
    """

    def __init__(
        self, model: torch.nn.Module, meta: dict, device: str | torch.device = "cpu", backend: str = "torch",
        map_prior: float | None = None, map_prior_radius: float = OFFROAD_THRESHOLD,
    ) -> None:
        _check_map_prior(map_prior, map_prior_radius)
        self.map_prior = map_prior
        self.map_prior_radius = map_prior_radius
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
        self.model = model.eval().to(device)
        if hasattr(self.model, "set_fold_cache"):
            self.model.set_fold_cache(True)  # inference: the weights stay as loaded
        self.meta = meta
        self.device = torch.device(device)
        self.backend = backend
        self.runner: Callable[[Batch], Any] = self.model
        if backend != "torch":
            from fimp.export import compile_backend

            self.runner = compile_backend(self.model, backend, self.device)
        cfg = meta.get("model_config", {})
        self.num_history = cfg.get("num_history")
        self.num_future = cfg.get("num_future")

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str | torch.device = "cpu",
        model_factory: Callable[[dict], torch.nn.Module] | None = None,
        backend: str = "torch",
        map_prior: float | None = None,
        map_prior_radius: float = OFFROAD_THRESHOLD,
    ) -> Predictor:
        """Load a ``fimp train`` checkpoint (``best.ckpt`` / ``last.ckpt``) or a shipped model by name;
        see the class for ``backend`` and ``map_prior``."""
        from fimp.checkpoint import build_model

        ckpt = load_checkpoint(path)
        meta = ckpt["fimp"]
        try:
            model = (model_factory or build_model)(meta["model_config"])
        except (TypeError, ValueError, KeyError) as e:
            raise CheckpointError(f"{path}: its model config does not fit this fimp version ({e})") from None
        state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
        try:
            result = model.load_state_dict(state, strict=False)
        except RuntimeError as e:  # shape mismatches
            lines = [ln.strip() for ln in str(e).splitlines() if "size mismatch" in ln][:2]
            raise CheckpointError(
                f"{path}: the weights do not match the model config stored with them ({'; '.join(lines)}); "
                "the checkpoint comes from another model version"
            ) from None
        if result.missing_keys or result.unexpected_keys:
            raise CheckpointError(
                f"{path}: the weights do not match the model config stored with them "
                f"(missing {list(result.missing_keys)[:5]}, unexpected {list(result.unexpected_keys)[:5]}); "
                "the checkpoint comes from another model version"
            )
        return cls(model, meta, device, backend, map_prior=map_prior, map_prior_radius=map_prior_radius)

    @classmethod
    def from_pretrained(cls, name: str, device: str | torch.device = "cpu", backend: str = "torch",
                        map_prior: float | None = None, map_prior_radius: float = OFFROAD_THRESHOLD) -> Predictor:
        """Load a shipped model by name (``fimp.pretrained.available()`` lists them)."""
        from fimp import pretrained

        try:
            p = pretrained.path(name)
        except pretrained.PretrainedError as e:
            raise CheckpointError(str(e)) from None
        return cls.from_checkpoint(p, device=device, backend=backend, map_prior=map_prior,
                                   map_prior_radius=map_prior_radius)

    # ---- batches ---------------------------------------------------------------------------
    def check_scene(self, scene: Scene) -> None:
        """Refuse a scene the model cannot take: other horizons, or one that fails
        ``Scene.validate(dataset_rules=False)`` (no single focal agent, non-finite coordinates or any beyond
        ``MAX_ABS_COORDINATE`` = 1e6 m, ...). Raises :class:`SceneError` (a ``ValueError``)
        naming the scene and, where one is to blame, the track."""
        if self.num_history is not None and (scene.num_history, scene.num_future) != (self.num_history, self.num_future):
            raise SceneError(
                f"scene {scene.scene_id} has {scene.num_history} history / {scene.num_future} future steps, "
                f"the model was trained for {self.num_history} / {self.num_future}"
            )
        try:
            scene.validate(dataset_rules=False)
        except SceneError as e:
            raise SceneError(f"cannot predict: {e}") from None

    @torch.no_grad()
    def run(self, batch: Batch) -> Any:
        """Model output (FIMPOutput) for a collated batch, on this predictor's device (map prior applied)."""
        batch = batch.to(self.device)
        return self._forward(batch)

    def _forward(self, batch: Batch) -> Any:
        out = self.runner(batch)
        if self.map_prior is not None:
            out = apply_map_prior(batch, out, self.map_prior, self.map_prior_radius)
        return out

    @torch.no_grad()
    def predict_batch(self, batch: Batch) -> tuple[Any, list[Prediction]]:
        """(raw output, one Prediction per scene) for a collated batch."""
        batch = batch.to(self.device)
        out = self._forward(batch)
        world = batch.agent_to_world(out.loc.float()).cpu().numpy()
        prob = out.prob.float().cpu().numpy()
        _check_finite(batch, world, prob)
        preds = []
        for b in range(batch.num_scenes):
            n = len(batch.track_id[b])
            preds.append(
                Prediction(
                    scene_id=batch.scene_id[b],
                    track_id=np.asarray(batch.track_id[b]),
                    trajectories=world[b, :n],
                    probabilities=prob[b, :n],
                    predicted=batch.predict_mask[b, :n].cpu().numpy(),
                    scored=batch.scored_mask[b, :n].cpu().numpy(),
                    focal_index=int(batch.focal_index[b]),
                )
            )
        return out, preds

    def predict(self, scene: Scene) -> Prediction:
        """Predict one scene."""
        self.check_scene(scene)
        return self.predict_batch(collate([scene_to_features(scene)]))[1][0]

    def iter_cache(self, root: str | Path, batch_size: int = 32, limit: int | None = None, num_workers: int = 0,
                   progress: bool = True, desc: str = "predict",
                   spread: bool = False) -> Iterator[tuple[Batch, Any, list[Prediction]]]:
        """(batch, raw output, predictions) over a cache folder, in cache order; ``limit`` scenes
        only: the first ones, or with ``spread`` evenly spaced over the cache."""
        from tqdm import tqdm

        from fimp.data.loader import SceneDataset, make_loader

        ds = SceneDataset(root, limit=limit, spread=spread)
        if self.num_history is not None and (ds.num_history, ds.num_future) != (self.num_history, self.num_future):
            raise ValueError(
                f"cache {root} has {ds.num_history} history / {ds.num_future} future steps, "
                f"the model was trained for {self.num_history} / {self.num_future}"
            )
        loader = make_loader(ds, batch_size, shuffle=False, num_workers=num_workers)
        for batch in tqdm(loader, desc=desc, unit="batch", disable=not progress, leave=False):
            out, preds = self.predict_batch(batch)
            yield batch.to(self.device), out, preds


def _check_finite(batch: Batch, world: np.ndarray, prob: np.ndarray) -> None:
    """Never hand out NaN trajectories: name the first scene and track whose prediction is not finite."""
    pm = (batch.predict_mask & batch.agent_mask).cpu().numpy()
    ok = np.isfinite(world).all(axis=(2, 3, 4)) & np.isfinite(prob).all(axis=2)
    bad = pm & ~ok
    if bad.any():
        b, i = (int(x) for x in np.argwhere(bad)[0])
        raise ValueError(
            f"scene {batch.scene_id[b]}: the model's prediction for track {batch.track_id[b][i]} is not finite "
            f"({int(bad.sum())} predicted agent(s) in this batch); check the scene with `fimp data inspect`"
        )


def predictions_to_table(preds: list[Prediction], only_predicted: bool = True):
    """Long-format pyarrow table: scene_id, track_id, mode, step, x, y, probability."""
    import pyarrow as pa

    cols: dict[str, list] = {k: [] for k in ("scene_id", "track_id", "mode", "step", "x", "y", "probability")}
    for p in preds:
        rows = np.flatnonzero(p.predicted) if only_predicted else np.arange(len(p.track_id))
        if not len(rows):
            continue
        traj = p.trajectories[rows]  # [n, M, T, 2]
        n, m, t, _ = traj.shape
        cols["scene_id"].append(np.full(n * m * t, p.scene_id, dtype=object))
        cols["track_id"].append(np.repeat(p.track_id[rows].astype(object), m * t))
        cols["mode"].append(np.tile(np.repeat(np.arange(m, dtype=np.int16), t), n))
        cols["step"].append(np.tile(np.arange(1, t + 1, dtype=np.int16), n * m))
        cols["x"].append(traj[..., 0].reshape(-1))
        cols["y"].append(traj[..., 1].reshape(-1))
        cols["probability"].append(np.repeat(p.probabilities[rows].reshape(-1), t).astype(np.float32))
    types = {"scene_id": pa.string(), "track_id": pa.string(), "mode": pa.int16(), "step": pa.int16(),
             "x": pa.float64(), "y": pa.float64(), "probability": pa.float32()}
    arrays = {
        k: pa.array(np.concatenate(v) if v else np.zeros(0, dtype=object if types[k] == pa.string() else None), type=types[k])
        for k, v in cols.items()
    }
    return pa.table(arrays)
