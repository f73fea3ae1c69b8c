"""Plots: every element the legend promises is drawn, interaction pairs follow topk_index."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fimp.data.features import collate, scene_to_features
from fimp.data.synthetic import make_synthetic_scene


@pytest.fixture(scope="module")
def scene_and_prediction():
    from fimp.model import FIMP, FIMPConfig
    from fimp.predict import Predictor

    torch.manual_seed(0)
    cfg = FIMPConfig.preset("small", hidden=16, heads=2, encoder_layers=1, history_agent_layers=1,
                            future_agent_layers=1, temporal_layers=1, top_k=2)
    predictor = Predictor(FIMP(cfg), {"model_config": cfg.to_dict()})
    scene = make_synthetic_scene(num_agents=5, num_lanes=60, seed=3, scene_id="viz-1")
    scene.lanes.has_traffic_control[:10] = True
    scene.lanes.is_intersection[10:20] = True
    out, preds = predictor.predict_batch(collate([scene_to_features(scene)]))
    return scene, preds[0], out


def _legend_texts(fig):
    return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


def test_plot_has_legend_title_scale_and_modes(scene_and_prediction):
    import matplotlib.pyplot as plt

    from fimp.viz import plot_scene

    scene, pred, out = scene_and_prediction
    fig = plot_scene(scene, pred, out)
    ax = fig.axes[0]
    texts = _legend_texts(fig)
    for label in ("intersection lane", "traffic-controlled lane", "ground-truth future (focal)", "focal agent history"):
        assert label in texts
    assert "viz-1" in ax.get_title() and any(t.get_text() == "10 m" for t in ax.texts)
    # the focal agent's 6 modes are labelled with their probabilities, in descending order
    labels = [float(t.get_text()) for t in ax.texts if t.get_text() != "10 m"]
    np.testing.assert_allclose(sorted(labels, reverse=True), np.sort(pred.focal_probabilities)[::-1], atol=0.006)
    plt.close(fig)


def test_interaction_pairs_follow_topk(scene_and_prediction):
    import matplotlib.pyplot as plt

    from fimp.viz import _interaction_pairs, plot_scene

    scene, pred, out = scene_and_prediction
    pairs = _interaction_pairs(out, pred, mode=2, zone=4)
    idx = out.topk_index[0, 2, 4]
    expected = {(int(i), int(j)) for i in np.flatnonzero(pred.predicted) for j in idx[i] if j >= 0 and j != i}
    assert set(pairs) == expected and pairs
    without = plot_scene(scene, pred, out)
    n0 = len(without.axes[0].lines)
    with_pairs = plot_scene(scene, pred, out, interactions=True, mode=2, zone=4)
    assert len(with_pairs.axes[0].lines) - n0 == len(pairs)
    assert any(t.startswith("top-k future partners (mode 2, zone 4") for t in _legend_texts(with_pairs))
    plt.close("all")


def test_png_and_gif_files(scene_and_prediction, tmp_path):
    from PIL import Image

    from fimp.viz import save_scene_gif, save_scene_png

    scene, pred, out = scene_and_prediction
    png = save_scene_png(tmp_path / "a.png", scene, pred, out)
    with Image.open(png) as im:
        assert im.size[0] > 500 and len(np.unique(np.asarray(im.convert("RGB")).reshape(-1, 3), axis=0)) > 50  # a real picture
    gif = save_scene_gif(tmp_path / "a.gif", scene, pred, out, over="steps", fps=10, every=7)
    with Image.open(gif) as im:
        assert im.n_frames == 6  # steps 1, 8, 15, 22, 29 and the last one, 30
    scene_only = save_scene_png(tmp_path / "b.png", scene)  # no prediction
    assert scene_only.stat().st_size > 10_000
    with pytest.raises(ValueError, match="steps' or 'zones"):
        save_scene_gif(tmp_path / "c.gif", scene, pred, out, over="modes")
