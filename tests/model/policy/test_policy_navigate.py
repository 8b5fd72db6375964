"""The learned policies inside `splineformer navigate` (registry plugin, checkpoints options, --record)."""

from __future__ import annotations

import json
import warnings

import pytest
import torch
from policy_standins import DarkestPixelPredictor

from console.cli import main
from model.policy.config import PolicyConfig
from model.policy.image_bc import ImageBCConfig, ImageBCPolicy
from model.policy.image_bc import build_network as build_cnn
from model.policy.network import build_network
from model.policy.spline_policy import SplinePolicy

torch.set_num_threads(1)


def _entities(path) -> set[str]:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {chunk.entity_path for chunk in RrdReader(path).stream()}


def test_navigate_splineformer_runs_the_shape_model_and_records(tmp_path, monkeypatch, capsys):
    import model.shape.predictor

    seen = []
    monkeypatch.setattr(model.shape.predictor.ShapePredictor, "load",
                        classmethod(lambda cls, path=None, device="cpu", image_check=True:
                                    seen.append((path, image_check)) or DarkestPixelPredictor(pooled_dim=4)))
    cfg = PolicyConfig(hidden=16, layers=1)
    net = build_network(cfg)
    net.eval()
    SplinePolicy(cfg, net, {}).save(tmp_path / "policy")
    code = main(["navigate", "--policy", "splineformer", "--policy-checkpoint", str(tmp_path / "policy"),
                 "--checkpoint", str(tmp_path / "shape.safetensors"), "--target", "lcca", "--trials", "1",
                 "--seed", "500000", "--max-steps", "3", "--record", str(tmp_path / "rec"), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["trials"] == 1 and "success_rate" in summary and "safe_steps" in summary
    # The policy's own predictor keeps the curve-only validity rule its training states came from.
    assert [(str(p), check) for p, check in seen] == [(str(tmp_path / "shape.safetensors"), False)]
    (rrd,) = sorted((tmp_path / "rec").glob("*.rrd"))
    assert rrd.name == "trial_000_splineformer_lcca.rrd"
    entities = _entities(rrd)
    assert {"/ap/image", "/ap/predicted_spline", "/action/rotation"} <= entities


def test_navigate_image_bc_and_bad_checkpoint(tmp_path, capsys):
    cfg = ImageBCConfig(image_px=32, channels=(8, 8), hidden=16)
    net = build_cnn(cfg)
    net.eval()
    ImageBCPolicy(cfg, net, {}).save(tmp_path / "cnn")
    code = main(["navigate", "--policy", "image-bc", "--policy-checkpoint", str(tmp_path / "cnn"), "--trials", "1",
                 "--max-steps", "2", "--json"])
    assert code == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["trials"] == 1
    code = main(["navigate", "--policy", "image-bc", "--policy-checkpoint", str(tmp_path / "missing"), "--trials", "1"])
    assert code == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["splineformer", "image-bc"])
def test_learned_policies_run_with_rendered_frames(name):
    from model.policy.agents import AGENT_NEEDS_IMAGES

    assert AGENT_NEEDS_IMAGES[name]
