"""Scene and prediction plots (matplotlib), used by ``fimp viz`` and the demo.

A plot shows, in metres relative to the focal agent's current position (north up):

* lane segments: grey roads; intersection lanes dotted blue and traffic-controlled lanes orange
  on top (a lane can be both);
* every agent's history (thin grey; focal red, AV green, other predicted agents blue) and its
  current position (a dot);
* the ground-truth future where the scene has one (dashed black);
* the predicted modes of the focal agent (6 colours, probability at each endpoint) and of the
  other predicted agents (blue, line opacity by probability);
* with ``interactions=True``: the top-k future interaction partners FIMP selected for mode m in
  zone z (``FIMPOutput.topk_index``), as purple lines between the two agents' predicted
  positions at the end of that zone (thick for the focal agent's partners, faint for the others);
* a legend, a 10 m scale bar and a title with the scene id.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fimp.data.scene import Scene

__all__ = ["plot_scene", "save_scene_png", "save_scene_gif", "MODE_COLORS"]

MODE_COLORS = ("#d62728", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")


def _matplotlib():
    import matplotlib

    matplotlib.use("Agg")  # files only; no display needed
    import matplotlib.pyplot as plt

    return plt


def _zone_end(num_future: int, num_zones: int, zone: int) -> int:
    """Index (0-based future step) of the last step of zone ``zone``."""
    from fimp.model.config import zone_end_steps

    return zone_end_steps(num_future, num_zones)[zone]


def _interaction_pairs(output: Any, prediction: Any, mode: int, zone: int) -> list[tuple[int, int]]:
    """(i, j) rows of ``prediction`` for the top-k partners of mode/zone (batch element 0)."""
    topk = getattr(output, "topk_index", None)
    if topk is None:
        return []
    idx = topk[0, mode, zone].cpu().numpy()  # [N, k]
    n = len(prediction.track_id)
    pairs = []
    for i in np.flatnonzero(prediction.predicted):
        for j in idx[i]:
            if 0 <= j < n and j != i:
                pairs.append((int(i), int(j)))
    return pairs


def plot_scene(
    scene: Scene,
    prediction: Any = None,
    output: Any = None,
    interactions: bool = False,
    mode: int = 0,
    zone: int = 0,
    step: int | None = None,
    radius: float = 60.0,
    ax: Any = None,
    title: str | None = None,
):
    """Draw one scene (and optionally its prediction) on ``ax``; returns the matplotlib figure.

    Args:
        scene: the scene (world frame).
        prediction: a :class:`fimp.predict.Prediction` of this scene, or None.
        output: the raw model output of a one-scene batch (needed for ``interactions``).
        interactions: draw top-k future interaction pairs of ``mode`` / ``zone``.
        step: draw predictions and ground truth only up to this future step (1..T; GIF frames).
        radius: half-width of the view around the focal agent, metres.
    """
    plt = _matplotlib()
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    if ax is None:
        fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    else:
        fig = ax.figure
    a, th, cur = scene.agents, scene.num_history, scene.current_step
    fi = scene.focal_index
    center = a.position[fi, cur].copy()
    T = scene.num_future
    upto = T if step is None else int(np.clip(step, 1, T))

    def rel(xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, np.float64) - center

    # lanes
    lanes = scene.lanes
    if len(lanes):
        segs = np.stack([rel(lanes.start), rel(lanes.end)], 1)
        # every lane as a grey road, attributes drawn on top (a lane can have both)
        ax.add_collection(LineCollection(segs, colors="#c8c8c8", linewidths=2.6, zorder=1, capstyle="round"))
        ax.add_collection(LineCollection(segs[lanes.has_traffic_control], colors="#fd8d3c", linewidths=0.9, zorder=1.2))
        ax.add_collection(LineCollection(segs[lanes.is_intersection], colors="#2171b5", linewidths=1.1, linestyles=(0, (1.5, 1.5)), zorder=1.3))

    scene_rows = {str(t): k for k, t in enumerate(a.track_id)}
    av = scene.av_index
    predicted_ids = set()
    if prediction is not None:
        predicted_ids = {str(t) for t, ok in zip(prediction.track_id, prediction.predicted, strict=True) if ok}

    for i in range(len(a)):
        hv = a.valid[i, :th]
        if not hv.any():
            continue
        tid = str(a.track_id[i])
        if i == fi:
            color, lw, z = "#d62728", 2.2, 6
        elif av is not None and i == av:
            color, lw, z = "#2ca02c", 1.8, 5
        elif tid in predicted_ids:
            color, lw, z = "#1f77b4", 1.3, 4
        else:
            color, lw, z = "#707070", 1.0, 3
        hist = rel(a.position[i, :th][hv])
        ax.plot(hist[:, 0], hist[:, 1], color=color, lw=lw, zorder=z, solid_capstyle="round")
        last = hist[-1]
        ax.plot(last[0], last[1], "o", color=color, ms=4 if i != fi else 6, zorder=z + 1)
        fv = a.valid[i, th : th + upto]
        if fv.any() and (i == fi or tid in predicted_ids or prediction is None):
            fut = rel(a.position[i, th : th + upto][fv])
            fut = np.concatenate([last[None], fut])
            if i == fi:
                ax.plot(fut[:, 0], fut[:, 1], "--", color="black", lw=2.0, zorder=z + 6)
            else:
                ax.plot(fut[:, 0], fut[:, 1], "--", color="#555555", lw=0.8, alpha=0.7, zorder=z)

    if prediction is not None:
        p = prediction
        m_count = p.trajectories.shape[1]
        for r in np.flatnonzero(p.predicted):
            traj = rel(p.trajectories[r, :, :upto])
            probs = p.probabilities[r]
            if r == p.focal_index or str(p.track_id[r]) not in scene_rows:
                continue
            start = rel(a.position[scene_rows[str(p.track_id[r])], cur])
            for m in range(m_count):
                line = np.concatenate([start[None], traj[m]])
                ax.plot(line[:, 0], line[:, 1], color="#6a9fd4", lw=0.9, ls=(0, (4, 1.5)),
                        alpha=float(0.25 + 0.75 * probs[m] / max(probs.max(), 1e-6)), zorder=7)
        f = p.focal_index
        start = rel(a.position[fi, cur])
        order = np.argsort(-p.probabilities[f])
        ends: list[np.ndarray] = []
        for rank, m in enumerate(order):
            traj = rel(p.trajectories[f, m, :upto])
            line = np.concatenate([start[None], traj])
            color = MODE_COLORS[rank % len(MODE_COLORS)]
            ax.plot(line[:, 0], line[:, 1], color=color, lw=2.0, zorder=9)
            ax.plot(line[-1, 0], line[-1, 1], "*", color=color, ms=9, zorder=10)
            # stagger labels of endpoints that fall close to an earlier (more likely) one
            close = sum(np.hypot(*(line[-1] - e)) < 0.08 * radius for e in ends)
            ends.append(line[-1])
            ax.annotate(f"{p.probabilities[f, m]:.2f}", line[-1], textcoords="offset points", xytext=(5, 4 - 10 * close),
                        fontsize=8, color=color, zorder=11, weight="bold")

        if interactions and output is not None:
            zones = output.topk_index.shape[2] if getattr(output, "topk_index", None) is not None else 1
            ze = min(_zone_end(T, zones, zone), upto - 1)
            for i, j in _interaction_pairs(output, p, mode, zone):
                pi = rel(p.trajectories[i, mode, ze])
                if p.predicted[j]:
                    pj = rel(p.trajectories[j, mode, ze])
                else:  # context agent: its last observed position
                    k = scene_rows[str(p.track_id[j])]
                    pj = rel(a.position[k, np.flatnonzero(a.valid[k, :th])[-1]])
                focal_pair = i == p.focal_index
                ax.plot([pi[0], pj[0]], [pi[1], pj[1]], color="#7b2cbf", lw=2.4 if focal_pair else 0.6,
                        alpha=0.9 if focal_pair else 0.25, zorder=8.5 if focal_pair else 8,
                        marker="o" if focal_pair else None, markevery=[1], ms=6)

    ax.set_xlim(-radius, radius)
    ax.set_ylim(-radius, radius)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] relative to the focal agent")
    ax.set_ylabel("y [m]")
    # scale bar: 10 m in the lower left corner
    x0, y0 = -radius * 0.92, -radius * 0.92
    ax.plot([x0, x0 + 10], [y0, y0], color="black", lw=3, zorder=12)
    ax.text(x0 + 5, y0 + radius * 0.025, "10 m", ha="center", va="bottom", fontsize=9, zorder=12)

    handles = [
        Line2D([], [], color="#c8c8c8", lw=2.6, label="lane"),
        Line2D([], [], color="#2171b5", lw=1.1, ls=(0, (1.5, 1.5)), label="intersection lane"),
        Line2D([], [], color="#fd8d3c", lw=0.9, label="traffic-controlled lane"),
        Line2D([], [], color="#d62728", lw=2.2, marker="o", ms=5, label="focal agent history"),
        Line2D([], [], color="#2ca02c", lw=1.8, label="AV history"),
        Line2D([], [], color="#1f77b4", lw=1.3, label="other predicted agents (history)"),
        Line2D([], [], color="#707070", lw=1.0, label="context agents"),
        Line2D([], [], color="black", lw=2.0, ls="--", label="ground-truth future (focal)"),
        Line2D([], [], color="#555555", lw=0.8, ls="--", label="ground-truth future (others)"),
    ]
    if prediction is not None:
        handles.append(Line2D([], [], color=MODE_COLORS[0], lw=2, marker="*", ms=8, label="focal modes (label = probability)"))
        handles.append(Line2D([], [], color="#6a9fd4", lw=0.9, ls=(0, (4, 1.5)), label="other agents' modes (opacity = probability)"))
    if interactions and prediction is not None:
        handles.append(Line2D([], [], color="#7b2cbf", lw=2.4, marker="o", markevery=[1], ms=6,
                              label=f"top-k future partners (mode {mode}, zone {zone}; o = partner)"))
    ax.legend(handles=handles, loc="upper right", fontsize=7.5, framealpha=0.85)
    if title is None:
        title = f"scene {scene.scene_id} ({scene.source}, {scene.city}) - focal track {a.track_id[fi]}"
        if step is not None:
            title += f" - future step {upto}/{T}"
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.15)
    return fig


def save_scene_png(path: str | Path, scene: Scene, prediction: Any = None, output: Any = None, **kw) -> Path:
    """Plot and save as PNG."""
    plt = _matplotlib()
    fig = plot_scene(scene, prediction, output, **kw)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def save_scene_gif(path: str | Path, scene: Scene, prediction: Any = None, output: Any = None, over: str = "steps",
                   fps: int = 5, every: int = 1, **kw) -> Path:
    """Animated GIF over future steps (``over="steps"``, one frame every ``every`` steps, the
    last step always included) or interaction zones (``over="zones"``, one frame per zone)."""
    plt = _matplotlib()
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig, ax = plt.subplots(figsize=(8, 8), dpi=80)
    if over == "zones":
        topk = getattr(output, "topk_index", None)
        if topk is None:
            raise ValueError("a GIF over zones needs a model with future interaction (topk_index is None)")
        frames = list(range(int(topk.shape[2])))
        T = scene.num_future
    elif over == "steps":
        frames = list(range(1, scene.num_future + 1, max(1, int(every))))
        if frames[-1] != scene.num_future:
            frames.append(scene.num_future)
    else:
        raise ValueError(f"over must be 'steps' or 'zones', got {over!r}")

    def draw(f: int):
        ax.clear()
        if over == "zones":
            kw2 = dict(kw, interactions=True, zone=f, step=_zone_end(T, len(frames), f) + 1)
        else:
            kw2 = dict(kw, step=f)
        plot_scene(scene, prediction, output, ax=ax, **kw2)
        return []

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
