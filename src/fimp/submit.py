"""Leaderboard files for Argoverse 1 (h5) and Argoverse 2 (parquet via av2).

* **AV1** (``av1-h5``), the layout of argoverse-api's ``generate_forecasting_h5``: one
  dataset ``argoverse_forecasting``, gzip level 9, float64 rows ``[seq_id, x, y, prob]``,
  30 consecutive rows per forecast (future steps 1..30, city frame), the 6 forecasts of a
  sequence one after another sorted by descending probability, probability repeated on each
  of its 30 rows. The sequence id is the integer CSV stem.
* **AV2** (``av2-parquet``): ``av2.datasets.motion_forecasting.eval.submission.ChallengeSubmission``
  with ``{scenario_id: (probabilities [6], {track_id: trajectories [6, 60, 2]})}`` in city
  coordinates. ``tracks="focal"`` (single-agent challenge, as QCNet submits) or ``"scored"``
  (multi-world: every scored track in the same 6 worlds; world probability = mean of the
  scored agents' mode probabilities, renormalised).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SubmitError", "av1_sequence_id", "write_av1_h5", "write_av2_parquet", "submit", "FORMATS"]

FORMATS = ("av1-h5", "av2-parquet")
AV1_DATASET = "argoverse_forecasting"


class SubmitError(ValueError):
    """The predictions cannot form a valid submission; the message names the scene."""


def av1_sequence_id(scene_id: str) -> int:
    """AV1 sequence id (the CSV stem) from a scene id such as ``"2645"`` or ``"av1-2645"``."""
    m = re.search(r"(\d+)$", str(scene_id))
    if not m:
        raise SubmitError(f"scene {scene_id!r}: not an Argoverse 1 scene id (expected the integer CSV stem)")
    return int(m.group(1))


def _normalise(prob: np.ndarray, scene_id: str) -> np.ndarray:
    p = np.asarray(prob, np.float64)
    if not np.isfinite(p).all() or (p < 0).any() or p.sum() <= 0:
        raise SubmitError(f"scene {scene_id}: invalid probabilities {p}")
    return p / p.sum()


def write_av1_h5(forecasts: dict[int, np.ndarray], probabilities: dict[int, np.ndarray], path: str | Path) -> Path:
    """Write an AV1 submission h5.

    Args:
        forecasts: seq_id -> [K, 30, 2] city-frame forecasts.
        probabilities: seq_id -> [K]; forecasts are written sorted by descending probability
            (renormalised to sum to 1).
        path: output ``.h5`` file.
    """
    import h5py

    rows = []
    for seq_id, traj in forecasts.items():
        traj = np.asarray(traj, np.float64)
        if traj.ndim != 3 or traj.shape[1:] != (30, 2):
            raise SubmitError(f"sequence {seq_id}: forecasts must be [K, 30, 2], got {traj.shape}")
        p = _normalise(probabilities[seq_id], str(seq_id))
        if len(p) != len(traj):
            raise SubmitError(f"sequence {seq_id}: {len(traj)} forecasts but {len(p)} probabilities")
        for k in np.argsort(-p, kind="stable"):
            block = np.empty((30, 4), np.float64)
            block[:, 0] = seq_id
            block[:, 1:3] = traj[k].astype(np.float32)  # argoverse-api passes x, y through float32
            block[:, 3] = p[k]
            rows.append(block)
    data = np.concatenate(rows) if rows else np.zeros((0, 4), np.float64)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with h5py.File(tmp, "w") as f:
        f.create_dataset(AV1_DATASET, data=data, compression="gzip", compression_opts=9)
    tmp.replace(path)
    return path


def write_av2_parquet(predictions: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]], path: str | Path) -> Path:
    """Write an AV2 submission parquet through av2's ChallengeSubmission (validates shapes)."""
    try:
        from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission
    except ImportError:
        raise SubmitError("the av2 package is needed for av2-parquet submissions: pip install 'fimp[av2]'") from None
    try:
        sub = ChallengeSubmission(predictions)
    except ValueError as e:
        raise SubmitError(f"av2 rejected the submission: {e}") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sub.to_parquet(path)
    return path


def submit(predictor: Any, data: str | Path, fmt: str, out: str | Path, batch_size: int = 32,
           tracks: str = "focal", limit: int | None = None, progress: bool = True) -> dict:
    """Predict every scene of ``data`` and write a submission file; returns a summary."""
    if fmt not in FORMATS:
        raise SubmitError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if tracks not in ("focal", "scored"):
        raise SubmitError(f"tracks must be 'focal' or 'scored', got {tracks!r}")
    expected_t = 30 if fmt == "av1-h5" else 60
    if predictor.num_future is not None and predictor.num_future != expected_t:
        raise SubmitError(f"{fmt} needs {expected_t}-step forecasts; the model predicts {predictor.num_future} steps")
    av1_f: dict[int, np.ndarray] = {}
    av1_p: dict[int, np.ndarray] = {}
    av2: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    for _, _, preds in predictor.iter_cache(data, batch_size=batch_size, limit=limit, progress=progress, desc="submit"):
        for p in preds:
            f = p.focal_index
            if fmt == "av1-h5":
                seq = av1_sequence_id(p.scene_id)
                if seq in av1_f:
                    raise SubmitError(f"scene {p.scene_id}: sequence id {seq} appears twice")
                av1_f[seq] = p.trajectories[f]
                av1_p[seq] = p.probabilities[f]
            else:
                if p.scene_id in av2:  # one entry per scenario: a duplicate would silently replace the other
                    raise SubmitError(f"scene {p.scene_id} appears twice in {data}")
                if tracks == "focal":
                    prob = _normalise(p.probabilities[f], p.scene_id)
                    av2[p.scene_id] = (prob, {str(p.track_id[f]): p.trajectories[f].astype(np.float64)})
                else:
                    rows = np.flatnonzero(p.scored | (np.arange(len(p.track_id)) == f))
                    prob = _normalise(p.probabilities[rows].mean(0), p.scene_id)
                    av2[p.scene_id] = (prob, {str(p.track_id[i]): p.trajectories[i].astype(np.float64) for i in rows})
    if fmt == "av1-h5":
        if not av1_f:
            raise SubmitError(f"{data} holds no scenes")
        write_av1_h5(av1_f, av1_p, out)
        n = len(av1_f)
    else:
        if not av2:
            raise SubmitError(f"{data} holds no scenes")
        write_av2_parquet(av2, out)
        n = len(av2)
    return {"format": fmt, "out": str(out), "num_scenes": n, "tracks": tracks if fmt == "av2-parquet" else "focal"}
