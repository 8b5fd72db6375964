"""`splineformer navigate --marks`: the policy driven from a simulated operator's marks, or from the target alone."""

from __future__ import annotations

import json

import pytest
import torch
from policy_standins import DarkestPixelPredictor

from console.cli import main
from model.policy.config import PolicyConfig
from model.policy.network import build_network
from model.policy.spline_policy import SplinePolicy

torch.set_num_threads(1)


@pytest.fixture()
def route_policy(tmp_path, monkeypatch):
    """A small untrained spline policy with route features (as the shipped one) and a stand-in shape model."""
    import model.shape.predictor

    monkeypatch.setattr(model.shape.predictor.ShapePredictor, "load",
                        classmethod(lambda cls, path=None, device="cpu", image_check=True: DarkestPixelPredictor()))
    cfg = PolicyConfig(hidden=16, layers=1, route_features=True)
    net = build_network(cfg)
    net.eval()
    SplinePolicy(cfg, net, {}).save(tmp_path / "policy")
    return ["--policy", "splineformer", "--policy-checkpoint", str(tmp_path / "policy"), "--checkpoint",
            str(tmp_path / "shape.safetensors")]


def _summary(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_navigate_with_operator_marks_runs_and_says_so(route_policy, capsys):
    code = main(["navigate", *route_policy, "--marks", "operator", "--trials", "1", "--max-steps", "5", "--json"])
    assert code == 0
    summary = _summary(capsys)
    assert summary["marks"] == "operator" and summary["trials"] == 1
    assert summary["episodes"][0]["steps"] == 5  # the policy acted on the operator's route: no refusal


def test_navigate_with_the_target_only_ends_the_trial_as_refused(route_policy, capsys):
    code = main(["navigate", *route_policy, "--marks", "target-only", "--trials", "1", "--max-steps", "5", "--json"])
    assert code == 0
    summary = _summary(capsys)
    (episode,) = summary["episodes"]
    assert summary["marks"] == "target-only" and summary["success_rate"] == 0.0
    assert not episode["success"] and episode["steps"] == 0
    assert episode["reason"].startswith("refused: planned route not drawn")


def test_navigate_table_names_the_marks(capsys):
    assert main(["navigate", "--trials", "1", "--max-steps", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.split() == ["marks", "simulator"] for line in lines)


def test_the_expert_refuses_marks_other_than_the_simulators(capsys):
    assert main(["navigate", "--policy", "expert", "--marks", "operator", "--trials", "1"]) == 2
    err = capsys.readouterr().err
    assert "--marks operator needs a learned policy" in err and "ground truth" in err
