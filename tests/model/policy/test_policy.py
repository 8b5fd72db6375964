"""Policy state encoding, network and checkpoints (model/policy/: config, features,
state, network, spline_policy, image_bc)."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch

from model.policy.config import PolicyConfig
from model.policy.features import ViewState, encode_view, resample_from_tip
from model.policy.image_bc import ImageBCConfig, ImageBCPolicy, ImageBCStateBuilder
from model.policy.image_bc import build_network as build_cnn
from model.policy.network import build_network
from model.policy.spline_policy import SplinePolicy, combine_policies
from model.policy.state import PolicyStateBuilder

torch.set_num_threads(1)


def _curve(tip=(100.0, 60.0), length=80.0, n=30):
    s = np.linspace(0.0, length, n)
    return np.stack([tip[0] + 0.0 * s, tip[1] + s], axis=1)  # straight down from the tip


def _views(tip=(100.0, 60.0), pooled=None):
    return [ViewState(_curve(tip), (256, 256), np.array([150.0, 20.0]), 0.9, True, pooled) for _ in range(2)]


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="tip_points"):
        PolicyConfig(tip_points=0)
    with pytest.raises(ValueError, match="tip_spacing"):
        PolicyConfig(tip_spacing=0.9)
    with pytest.raises(ValueError, match="unknown fields"):
        PolicyConfig.from_json({"nonsense": 1})
    assert PolicyConfig.from_json(PolicyConfig(history=2).to_json()) == PolicyConfig(history=2)


def test_resample_from_tip_spacing_and_padding():
    points = resample_from_tip(_curve(length=20.0), spacing_px=5.0, count=6)
    np.testing.assert_allclose(points[:, 1] - 60.0, [0, 5, 10, 15, 20, 20], atol=1e-9)


def test_encode_view_is_tip_relative_for_the_near_part():
    cfg = PolicyConfig()
    a = encode_view(_views((100.0, 60.0))[0], cfg)
    b = encode_view(_views((120.0, 70.0))[0], cfg)
    near = slice(2, 2 + 2 * cfg.tip_points)
    np.testing.assert_allclose(a[near], b[near], atol=1e-6)  # same shape, shifted: same near-tip code
    assert not np.allclose(a[:2], b[:2])  # but the tip position differs
    assert a.shape == (cfg.per_view_dim,)


def test_from_prediction_orders_the_curve_tip_first():
    @dataclass
    class Pred:
        curve_px: np.ndarray
        tip_px: np.ndarray
        pooled_features: np.ndarray
        eos_confidence: float = 0.8
        valid: bool = True

    curve = _curve()
    view = ViewState.from_prediction(Pred(curve[::-1], curve[0], np.zeros(4, np.float32)), (256, 256), (1.0, 2.0))
    np.testing.assert_allclose(view.curve_px[0], curve[0])
    assert view.pooled.shape == (4,)


def test_builder_history_reads_moves_off_the_encoders():
    cfg = PolicyConfig(history=2, tip_history=True)
    builder = PolicyStateBuilder(cfg)
    c0, _ = builder.build(_views(), "lcca", inserted_mm=10.0, rotation_deg=0.0)
    c1, _ = builder.build(_views(), "lcca", inserted_mm=11.0, rotation_deg=-15.0)
    assert c0.shape == c1.shape == (cfg.compact_dim,)
    hist = c1[-(2 * 2 + 2 * 2 * 2):]  # 2 moves (2 each), then 2 tip displacements (4 each)
    np.testing.assert_allclose(hist[2:4], [0.5, -1.0], atol=1e-6)  # newest move: +1 mm / 2, -15 deg / 15
    np.testing.assert_allclose(hist[0:2], [0.0, 0.0])
    builder.reset()
    c2, _ = builder.build(_views(), "lcca", inserted_mm=11.0, rotation_deg=-15.0)
    np.testing.assert_allclose(c2[-12:], 0.0)
    with pytest.raises(ValueError, match="unknown target"):
        builder.build(_views(), "aorta", 0.0, 0.0)


def test_progress_features_tell_a_stalled_wire_from_an_advancing_one():
    cfg = PolicyConfig(history=0, progress_features=True)
    assert cfg.compact_dim == PolicyConfig(history=0).compact_dim + 4
    builder = PolicyStateBuilder(cfg)
    for k in range(10):  # advancing 2 mm per step
        builder.build(_views(), "bca", inserted_mm=20.0 + 2.0 * k, rotation_deg=0.0)
    np.testing.assert_allclose(builder.progress_vector(), [0.0, 0.0, 1.0, 0.0], atol=1e-6)
    for k in range(30):  # dithering 5 mm behind the deepest point (38 mm) while rotating 7.5 deg per step
        compact, _ = builder.build(_views(), "bca", inserted_mm=33.0 + (k % 2), rotation_deg=7.5 * (k + 1))
    pulled_back, stalled, mean_advance, mean_rotate = builder.progress_vector()
    assert pulled_back == pytest.approx(4.0 / 50.0)  # 38 mm deepest, 34 mm now
    assert stalled == pytest.approx(30 / 50.0)
    assert abs(mean_advance) < 0.05 and mean_rotate == pytest.approx(0.5)
    np.testing.assert_allclose(compact[-6 - 4:-6], builder.progress_vector())  # before target one-hot, robot
    builder.build(_views(), "bca", inserted_mm=40.0, rotation_deg=0.0)  # deeper than ever: the stall ends
    assert builder.progress_vector()[1] == 0.0
    builder.reset()
    builder.build(_views(), "bca", inserted_mm=10.0, rotation_deg=0.0)
    np.testing.assert_allclose(builder.progress_vector(), 0.0)


def test_builder_falls_back_to_last_valid_view():
    cfg = PolicyConfig(history=0)
    builder = PolicyStateBuilder(cfg)
    good = builder.build(_views((100.0, 60.0)), "bca", 0.0, 0.0)[0]
    bad_views = [ViewState(_curve((10.0, 10.0)), (256, 256), np.array([150.0, 20.0]), 0.1, False) for _ in range(2)]
    stale = builder.build(bad_views, "bca", 0.0, 0.0)[0]
    np.testing.assert_allclose(stale[:2], good[:2])  # tip from the last valid prediction
    valid_flag = 2 + 2 * cfg.tip_points + 2 * cfg.body_points + 4 + 1  # after eos, before the angle features
    assert stale[valid_flag] == 0.0 and good[valid_flag] == 1.0


def _trained_like(cfg: PolicyConfig, seed: int) -> SplinePolicy:
    torch.manual_seed(seed)
    net = build_network(cfg)
    rng = np.random.default_rng(seed)
    net.set_normalisation(rng.normal(size=(50, cfg.compact_dim)).astype(np.float32))
    return SplinePolicy(cfg, net.eval(), {"episodes": 10 + seed, "shape_checkpoint_id": "abc", "data": ["/x/d1"]})


def test_ensemble_averages_member_probabilities_and_survives_a_checkpoint(tmp_path):
    from console.cli import main

    cfg = PolicyConfig(hidden=32, layers=2)
    a, b = _trained_like(cfg, 1), _trained_like(replace(cfg, dropout=0.3), 2)
    compact, pooled = PolicyStateBuilder(cfg).build(_views(), "lcca", 40.0, 10.0)
    c = torch.as_tensor(compact)[None]
    with torch.no_grad():
        t = cfg.translation_bins
        raws = [m.network(c) for m in (a, b)]
        mean_t = sum(torch.softmax(r[:, :t], 1) for r in raws) / 2  # (1, T)
        mean_r = sum(torch.softmax(r[:, t:], 1) for r in raws) / 2  # (1, R)
        from model.policy.action_head import decode_bins
        expected = np.array([decode_bins(mean_t.log())[0].item(), decode_bins(mean_r.log())[0].item()])

    a.save(tmp_path / "a")
    b.save(tmp_path / "b")
    assert main(["combine-policies", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "e")]) == 0
    ensemble = SplinePolicy.load(tmp_path / "e")
    assert ensemble.config.ensemble == 2 and [m["episodes"] for m in ensemble.meta["members"]] == [11, 12]
    assert ensemble.meta["members"][0]["data"] == ["d1"]
    np.testing.assert_allclose(ensemble.act(compact, pooled), expected, atol=1e-5)
    assert not np.allclose(ensemble.act(compact, pooled), a.act(compact, pooled), atol=1e-3)
    # an ensemble of one network twice decides exactly as that network
    np.testing.assert_allclose(combine_policies([a, a]).act(compact, pooled), a.act(compact, pooled), atol=1e-6)
    # members joining an ensemble again are flattened
    assert combine_policies([ensemble, a]).config.ensemble == 3


def test_ensemble_refuses_members_that_read_a_different_state(tmp_path, capsys):
    from console.cli import main

    cfg = PolicyConfig(hidden=32, layers=2)
    with pytest.raises(ValueError, match="route_features"):
        combine_policies([_trained_like(cfg, 1), _trained_like(replace(cfg, route_features=True), 2)])
    with pytest.raises(ValueError, match="at least two"):
        combine_policies([_trained_like(cfg, 1)])
    other = _trained_like(cfg, 3)
    other.meta["shape_checkpoint_id"] = "def"
    with pytest.raises(ValueError, match="different shape models"):
        combine_policies([_trained_like(cfg, 1), other])
    with pytest.raises(ValueError, match="not trained as a whole"):
        combine_policies([_trained_like(cfg, 1), _trained_like(cfg, 2)]).network.loss(None, None)
    assert main(["combine-policies", str(tmp_path / "nope"), str(tmp_path / "nope2"), "--out", str(tmp_path / "e")]) == 2
    assert "config not found" in capsys.readouterr().err


def test_checkpoint_roundtrip_and_errors(tmp_path):
    cfg = PolicyConfig(pooled_dim=8, hidden=32, layers=2)
    net = build_network(cfg)
    rng = np.random.default_rng(0)
    net.set_normalisation(rng.normal(size=(50, cfg.compact_dim)).astype(np.float32),
                          rng.normal(size=(50, cfg.pooled_total)).astype(np.float32))
    net.eval()
    policy = SplinePolicy(cfg, net, {"note": "test"})
    policy.save(tmp_path / "p")
    loaded = SplinePolicy.load(tmp_path / "p.safetensors")
    compact, pooled = PolicyStateBuilder(cfg).build(_views(pooled=np.ones(8, np.float32)), "bca", 5.0, 30.0)
    np.testing.assert_allclose(policy.act(compact, pooled), loaded.act(compact, pooled), atol=1e-6)
    action = loaded.act(compact, pooled)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
    assert loaded.meta["note"] == "test"

    with pytest.raises(FileNotFoundError, match="config not found"):
        SplinePolicy.load(tmp_path / "missing")
    # a config that does not match the weights
    payload = json.loads((tmp_path / "p.json").read_text())
    payload["config"]["hidden"] = 64
    (tmp_path / "p.json").write_text(json.dumps(payload))
    with pytest.raises(ValueError, match="shape"):
        SplinePolicy.load(tmp_path / "p")
    payload["model"] = "something-else"  # the kind field of the versioned format
    (tmp_path / "p.json").write_text(json.dumps(payload))
    with pytest.raises(ValueError, match="kind"):
        SplinePolicy.load(tmp_path / "p")
    (tmp_path / "p.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        SplinePolicy.load(tmp_path / "p")
    (tmp_path / "q.json").write_text(json.dumps({"kind": "splineformer-policy", "config": {}}))
    (tmp_path / "q.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="safetensors"):
        SplinePolicy.load(tmp_path / "q")


def test_image_bc_builder_network_and_checkpoint(tmp_path):
    cfg = ImageBCConfig(image_px=32, channels=(8, 8), hidden=16, history=2)
    builder = ImageBCStateBuilder(cfg)
    rng = np.random.default_rng(1)
    images = {v: rng.integers(0, 255, size=(128, 128), dtype=np.uint8) for v in cfg.views}
    target_px = {v: np.array([64.0, 0.0]) for v in cfg.views}
    builder.build(images, target_px, "bca", 0.0, 0.0)
    frames, side = builder.build(images, target_px, "bca", 2.0, 15.0)
    assert frames.shape == (2, 32, 32) and frames.min() >= -1.0 and frames.max() <= 1.0
    assert side.shape == (cfg.side_dim,)
    np.testing.assert_allclose(side[-2:], [1.0, 1.0])  # newest move: full advance, full rotation
    np.testing.assert_allclose(side[3:5], [0.0, -1.0])  # target (64, 0) in a 128 frame: top centre
    net = build_cnn(cfg)
    net.eval()
    policy = ImageBCPolicy(cfg, net, {})
    policy.save(tmp_path / "cnn")
    loaded = ImageBCPolicy.load(tmp_path / "cnn")
    np.testing.assert_allclose(policy.act(frames, side), loaded.act(frames, side), atol=1e-6)
    with pytest.raises(ValueError, match="kind"):
        SplinePolicy.load(tmp_path / "cnn")
    with pytest.raises(ValueError, match="lacks views"):
        builder.build({"ap": images["ap"]}, target_px, "bca", 0.0, 0.0)


def _route_views(tip_ap, tip_lat, route_ap, route_lat):
    return [ViewState(_curve(tip_ap), (256, 256), np.array([150.0, 20.0]), 0.9, True, None, route_ap),
            ViewState(_curve(tip_lat), (256, 256), np.array([150.0, 20.0]), 0.9, True, None, route_lat)]


def test_route_features_find_the_nearest_route_point_in_both_views_at_once():
    from model.policy.features import route_features

    cfg = PolicyConfig(route_features=True, route_lookahead_mm=(5.0, 10.0))
    s = np.arange(100, dtype=float)  # 100 route points, 1 mm apart
    # AP: the route runs straight up; lateral: it goes up, then back down (points 40-59 overlap points 20-39).
    route_ap = np.stack([np.full(100, 100.0), 200.0 - s], axis=1)
    lat_y = np.where(s < 40, 200.0 - s, np.where(s < 60, 160.0 + (s - 40), 180.0 - (s - 60)))
    route_lat = np.stack([np.full(100, 50.0), lat_y], axis=1)
    # Tip exactly on route point 50: in the lateral view point 30 looks the same; the AP view tells them apart.
    f = route_features(_route_views(route_ap[50], route_lat[50], route_ap, route_lat), cfg)
    assert f.shape == (cfg.route_dim,)
    per_view = 4 + 2 * 2
    np.testing.assert_allclose(f[0:2], 0.0, atol=1e-9)  # on the route in AP
    np.testing.assert_allclose(f[per_view:per_view + 2], 0.0, atol=1e-9)  # and in lateral
    np.testing.assert_allclose(f[4:6], np.array([0.0, -5.0]) / 256 * 2, atol=1e-6)  # 5 mm ahead in AP
    assert f[-3] == pytest.approx(0.0, abs=1e-9)  # joint distance
    assert f[-2] == pytest.approx(50 / 99) and f[-1] == pytest.approx(0.49)  # progress, 49 mm left
    # Off the route by 20 px in the lateral view only (a tip dropped into a side branch seen end-on in AP).
    off = route_features(_route_views(route_ap[50], route_lat[50] + [20.0, 0.0], route_ap, route_lat), cfg)
    assert off[-3] == pytest.approx(20.0 / 256 * 2, rel=1e-6)
    np.testing.assert_allclose(off[per_view:per_view + 2], [20.0 / 256 * 2, 0.0], atol=1e-9)


def test_route_policy_builds_its_state_and_refuses_a_missing_route():
    cfg = PolicyConfig(route_features=True)
    route = np.stack([np.full(60, 100.0), 200.0 - np.arange(60.0)], axis=1)
    builder = PolicyStateBuilder(cfg)
    compact, _ = builder.build(_route_views((100.0, 160.0), (100.0, 160.0), route, route), "bca", 0.0, 0.0)
    assert compact.shape == (cfg.compact_dim,) == (PolicyConfig().compact_dim + cfg.route_dim,)
    with pytest.raises(ValueError, match="planned route"):
        builder.build(_views(), "bca", 0.0, 0.0)
    net = build_network(cfg)
    assert net.actions(torch.as_tensor(compact)[None]).shape == (1, 2)


def test_console_policy_agent_feeds_the_route_and_refuses_frames_without_one():
    from console.inference_worker import policy_answer
    from console.messages import FrameMsg
    from model.policy.agents import SplineAgent

    cfg = PolicyConfig(route_features=True, hidden=16, layers=1)
    runner = SplineAgent(SplinePolicy(cfg, build_network(cfg).eval(), {}))
    runner.reset("bca")
    from policy_standins import StandInPrediction

    curve = _curve((100.0, 120.0), n=8)
    raw = {v: StandInPrediction(curve, curve[0], np.zeros(0, np.float32)) for v in ("ap", "lat")}
    images = {v: np.zeros((256, 256), np.uint8) for v in ("ap", "lat")}
    target = {v: np.array([150.0, 20.0]) for v in ("ap", "lat")}
    route = np.stack([np.full(80, 100.0), 200.0 - np.arange(80.0)], axis=1)
    no_route = FrameMsg(1, 0.0, images, "bca", target, inserted_mm=30.0, rotation_deg=0.0)
    assert policy_answer(runner, no_route, raw, None) == "planned route not drawn in plane(s) ['ap', 'lat']"
    with_route = FrameMsg(2, 0.0, images, "bca", target, {"ap": route, "lat": route}, inserted_mm=30.0,
                          rotation_deg=0.0)
    action = policy_answer(runner, with_route, raw, None)
    assert isinstance(action, np.ndarray) and action.shape == (2,) and np.all(np.abs(action) <= 1.0)
