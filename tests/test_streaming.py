"""StreamingPredictor: replaying prepared scenes tick by tick gives the offline features and
predictions; appearing / vanishing / reappearing agents, missing ticks, one-observation agents."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import fimp
from fimp.data.features import scene_to_features
from fimp.data.scene import AgentTracks, LaneSegments, Scene
from fimp.data.synthetic import make_synthetic_scene
from fimp.model import FIMP, FIMPConfig
from fimp.predict import Predictor
from fimp.streaming import Observation, StreamingError, StreamingPredictor, observations_from_scene

AV2_SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "argoverse2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
TINY = dict(hidden=16, heads=2, encoder_layers=1, history_agent_layers=1, future_agent_layers=1, temporal_layers=1, top_k=3)


def tiny_predictor(**over) -> Predictor:
    torch.manual_seed(0)
    model = FIMP(FIMPConfig.from_dict({**FIMPConfig().to_dict(), **TINY, **over}), fast_path=True).eval()
    with torch.no_grad():  # metre-sized outputs (an untrained head predicts centimetres)
        model.head.laplace.net[-1].weight.mul_(40.0)
    return Predictor(model, {"model_config": model.cfg.to_dict()})


def window(scene: Scene, end: int, num_history: int) -> Scene:
    """The offline scene of the history window ending at step ``end`` (future unobserved)."""
    a, th = scene.agents, num_history
    tf = scene.num_steps - th
    lo = end - th + 1

    def cut(x: np.ndarray) -> np.ndarray:
        out = np.zeros((len(a), th + tf, *x.shape[2:]), x.dtype)
        out[:, :th] = x[:, lo : end + 1]
        return out

    agents = AgentTracks(track_id=a.track_id, object_type=a.object_type, is_focal=a.is_focal, is_scored=a.is_scored,
                         is_av=a.is_av, position=cut(a.position), heading=cut(a.heading),
                         heading_valid=cut(a.heading_valid), valid=cut(a.valid))
    return Scene(scene.scene_id, scene.source, scene.city, scene.dt, th, tf, agents, scene.lanes)


def stream_for(pred: Predictor, scene: Scene, **kw) -> StreamingPredictor:
    a = scene.agents
    av = str(a.track_id[a.is_av][0]) if a.is_av.any() else None
    return StreamingPredictor(pred, scene, av_id=av, focal_id=str(a.track_id[a.is_focal][0]), dt=scene.dt, **kw)


def assert_matches_offline(pred: Predictor, stream: StreamingPredictor, offline: Scene) -> None:
    """Same agents, bit-identical features (frames and masks) and the offline predictions."""
    on = stream.scene()
    f_off, f_on = scene_to_features(offline), scene_to_features(on)
    assert sorted(f_on.track_id) == sorted(f_off.track_id)
    row = {t: i for i, t in enumerate(f_off.track_id)}
    perm = np.array([row[t] for t in f_on.track_id])
    for name in ("hist_disp", "hist_mask", "hist_pos", "hist_pos_mask", "pos", "heading", "predict_mask", "agent_type"):
        np.testing.assert_array_equal(getattr(f_on, name), getattr(f_off, name)[perm], err_msg=name)
    for name in ("lane_start", "lane_end", "lane_attr"):
        np.testing.assert_array_equal(getattr(f_on, name), getattr(f_off, name), err_msg=name)
    assert f_on.rotation == f_off.rotation and np.array_equal(f_on.origin, f_off.origin)
    got = stream.predict()
    assert list(got.track_id) == stream.track_ids
    # exactly the offline prediction of the same scene with its agents in the stream's order
    off_perm = Scene(offline.scene_id, offline.source, offline.city, offline.dt, offline.num_history,
                     offline.num_future, offline.agents.select(_scene_rows(offline, f_on.track_id)), offline.lanes)
    ref_same_order = pred.predict(off_perm)
    np.testing.assert_array_equal(got.trajectories, ref_same_order.trajectories)
    np.testing.assert_array_equal(got.probabilities, ref_same_order.probabilities)
    # and the offline prediction in the scene's own order up to float32 summation order
    ref = pred.predict(offline)
    np.testing.assert_array_equal(got.predicted, ref.predicted[perm])
    m = got.predicted
    assert m.any()
    np.testing.assert_allclose(got.trajectories[m], ref.trajectories[perm][m], atol=1e-3)
    np.testing.assert_allclose(got.probabilities[m], ref.probabilities[perm][m], atol=1e-5)


def _scene_rows(scene: Scene, track_ids: np.ndarray) -> np.ndarray:
    row = {t: i for i, t in enumerate(scene.agents.track_id)}
    return np.array([row[t] for t in track_ids])


def test_exported_from_the_package():
    assert fimp.StreamingPredictor is StreamingPredictor and fimp.Observation is Observation


def test_replay_real_av2_scene_matches_offline():
    if not AV2_SAMPLE.is_dir():
        pytest.skip(f"real AV2 sample scenario not found at {AV2_SAMPLE}")
    from fimp.data.argoverse2 import load_scenario

    scene = load_scenario(AV2_SAMPLE)
    pred = tiny_predictor(num_history=50, num_future=60)
    stream = stream_for(pred, scene)
    for k in range(scene.num_history):
        stream.update(1000.0 + k * scene.dt, observations_from_scene(scene, k))
    # AV2 tracks that appear only in the future are never seen; every other one is tracked
    assert len(stream.track_ids) == int(scene.agents.valid[:, : scene.num_history].any(1).sum())
    assert_matches_offline(pred, stream, scene)


def test_replay_sim_scene_over_a_sliding_window_with_missing_ticks():
    """A synthetic (SUMO-like) scene streamed over all 50 steps with a 20-step window: agents
    enter late and leave early, two ticks never come, one agent drops out and comes back."""
    scene = make_synthetic_scene(num_agents=14, num_lanes=150, seed=4, partial_fraction=0.4, origin=(3000.0, -800.0))
    a = scene.agents
    # agent 5 vanishes for steps 20..26 and reappears; agent 6 is seen once, at step 33
    a.valid[5, 20:27] = False
    a.valid[6] = False
    a.valid[6, 33] = True
    missing = {24, 31}  # ticks that never arrive
    a.valid[:, sorted(missing)] = False
    pred = tiny_predictor()
    th = pred.num_history
    stream = stream_for(pred, scene)
    checked = 0
    for k in range(scene.num_steps):
        if k in missing:
            continue
        stream.update(k * scene.dt, observations_from_scene(scene, k))
        if k in (19, 25, 33, 40, 49):
            offline = window(scene, k, th)
            assert_matches_offline(pred, stream, offline)
            checked += 1
            ids = stream.track_ids
            if k == 33:  # one observation: tracked as context, not predicted
                p = stream.predict()
                assert "6" in ids or str(a.track_id[6]) in ids
                i = ids.index(str(a.track_id[6]))
                assert not p.predicted[i]
            if k == 25:  # agent 5 unobserved now: context
                i = ids.index(str(a.track_id[5]))
                assert not stream.predict().predicted[i]
    assert checked == 5


def _forget_and_restart(pred: Predictor, shift: np.ndarray) -> StreamingPredictor:
    lanes = LaneSegments.from_polylines([np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]]) + shift], ["l"], [False])
    s = StreamingPredictor(pred, lanes, dt=0.1)
    dx, dy = shift
    for k in range(5):
        s.update(0.1 * k, [("a", 1.0 * k + dx, dy, 0.0, "vehicle"), ("b", 10.0 + k + dx, 2.0 + dy)])
    for k in range(5, 5 + 20):  # b disappears for a whole window
        s.update(0.1 * k, [Observation("a", 1.0 * k + dx, dy, 0.0)])
    assert s.track_ids == ["a"]
    s.update(2.5, [{"track_id": "a", "x": 25.0 + dx, "y": dy}, {"track_id": "b", "x": 40.0 + dx, "y": 2.0 + dy, "object_type": 2}])
    return s


def test_agents_are_forgotten_after_the_window_and_restart():
    pred = tiny_predictor()
    s = _forget_and_restart(pred, np.zeros(2))
    assert s.track_ids == ["a", "b"]
    sc = s.scene()
    assert sc.agents.valid[1, : sc.num_history].sum() == 1  # b restarted with one observation
    assert sc.agents.object_type.tolist() == [0, 2]
    p = s.predict()
    assert p.predicted.tolist() == [True, False]
    assert p.trajectories.shape == (2, 6, 30, 2) and np.isfinite(p.trajectories[0]).all()
    np.testing.assert_allclose(p.probabilities[0].sum(), 1.0, rtol=1e-5)
    # world frame: the same stream 2 km away predicts the same trajectories 2 km away
    shift = np.array([2000.0, -1500.0])
    q = _forget_and_restart(pred, shift).predict()
    np.testing.assert_allclose(q.trajectories[0], p.trajectories[0] + shift, atol=1e-3)


def test_empty_stream_and_one_agent_without_lanes():
    pred = tiny_predictor()
    s = StreamingPredictor(pred, LaneSegments.empty())
    assert s.predict().trajectories.shape == (0, 6, 30, 2)
    s.update(0.0, [])
    assert s.scene() is None
    s.update(0.1, [("solo", 0.0, 0.0)])
    s.update(0.2, [("solo", 1.0, 0.0)])
    p = s.predict()
    assert p.track_id.tolist() == ["solo"] and p.predicted.tolist() == [True]


def test_bad_input_is_refused_without_changing_the_state():
    s = StreamingPredictor(tiny_predictor(), LaneSegments.empty(), dt=0.1)
    s.update(5.0, [("a", 0.0, 0.0)])
    with pytest.raises(StreamingError, match="not after the previous tick"):
        s.update(5.0, [("a", 1.0, 0.0)])
    with pytest.raises(StreamingError, match="not on the dt=0.1 s grid"):
        s.update(5.05, [("a", 1.0, 0.0)])
    with pytest.raises(StreamingError, match="track a is observed twice"):
        s.update(5.1, [("a", 1.0, 0.0), ("a", 1.1, 0.0)])
    with pytest.raises(StreamingError, match="non-finite"):
        s.update(5.1, [("a", float("nan"), 0.0)])
    with pytest.raises(StreamingError, match="unknown object type 'tank'"):
        s.update(5.1, [("a", 1.0, 0.0, None, "tank")])
    with pytest.raises(StreamingError, match="must be \\(track_id, x, y"):
        s.update(5.1, [("a",)])
    assert s.time == 5.0 and s.scene().agents.valid[:, : s.num_history].sum() == 1
    with pytest.raises(StreamingError, match="map must be LaneSegments or a Scene"):
        StreamingPredictor(tiny_predictor(), "map.json")


def test_stream_example_replays_a_cached_scene(tmp_path, capsys):
    import importlib.util

    from test_export import tiny_model, write_checkpoint
    from test_train import make_cache

    cache = make_cache(tmp_path / "cache", shards=1, per_shard=1)
    ckpt = write_checkpoint(tiny_model(), tmp_path / "m.ckpt")
    path = Path(__file__).resolve().parents[1] / "examples" / "stream.py"
    spec = importlib.util.spec_from_file_location("stream_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--scene", str(cache), "--ckpt", str(ckpt), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "50 ticks at 10 Hz" in out and "per tick (update + predict): median" in out


def test_stream_runs_on_the_onnxruntime_backend():
    pytest.importorskip("onnxruntime", reason="needs the optional extra: pip install 'fimp[export]'")
    scene = make_synthetic_scene(num_agents=6, num_lanes=60, seed=8)
    torch_pred = tiny_predictor()
    ort_pred = Predictor(torch_pred.model, torch_pred.meta, backend="onnxruntime")
    streams = [stream_for(p, scene) for p in (torch_pred, ort_pred)]
    for k in range(scene.num_history):
        for s in streams:
            s.update(k * scene.dt, observations_from_scene(scene, k))
    a, b = (s.predict() for s in streams)
    assert a.predicted.any() and np.array_equal(a.predicted, b.predicted)
    np.testing.assert_allclose(b.trajectories[b.predicted], a.trajectories[a.predicted], atol=1e-3)
