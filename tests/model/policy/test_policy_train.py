"""Behaviour cloning end to end on a tiny synthetic demonstration folder (model/policy/:
episodes, frame_states, samples, train; train-policy)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.formats.cvat import Annotation, write_cvat
from common.formats.demos import DemoEpisode, DemoStep, write_episode
from console.cli import main
from model.policy.episodes import load_episode_records
from model.policy.frame_states import cached_states
from model.policy.spline_policy import SplinePolicy

torch.set_num_threads(1)
SIZE = 64
TARGET = np.array([40.0, 8.0])


def _rule(tip: np.ndarray) -> tuple[float, float]:
    """The toy expert: move the tip toward the target, proportionally."""
    d = (TARGET - tip) / 30.0
    return float(np.clip(d[0], -1, 1)), float(np.clip(d[1], -1, 1))


ROUTE = np.stack([np.full(60, 40.0), np.linspace(70.0, 8.0, 60)], axis=1)  # from below the frame up to the target


def make_dataset(folder: Path, episodes: int = 24, steps: int = 8, seed: int = 0, route: bool = False) -> Path:
    rng = np.random.default_rng(seed)
    annotations = []
    for e in range(episodes):
        demo_steps = []
        for k in range(steps):
            tip = rng.uniform(8, SIZE - 8, size=2)
            frames = {}
            for view in ("ap", "lat"):
                name = f"images/{e:05d}/{view}_{k:04d}.png"
                image = np.zeros((SIZE, SIZE), np.uint8)
                cv2.line(image, (int(tip[0]), int(tip[1])), (int(tip[0]), SIZE - 1), 120, 1)
                image[int(tip[1]), int(tip[0])] = 255  # brightest pixel = the tip (read by the fake model)
                (folder / name).parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(folder / name), image)
                points = np.array([[int(tip[0]), int(tip[1])], [int(tip[0]), SIZE - 1]], float)
                annotations.append(Annotation(name, SIZE, SIZE, points, f"0-bca-angled-{e}-{view}"))
                frames[view] = name
            demo_steps.append(DemoStep(k * 0.2, frames, _rule(np.floor(tip)), 2.0 * k, 0.0))
        meta = {"target_px": {"ap": TARGET.tolist(), "lat": TARGET.tolist()}}
        if route:
            meta["route_px"] = {"ap": ROUTE.tolist(), "lat": ROUTE.tolist()}
        write_episode(folder, DemoEpisode(e, "bca", "angled", True, demo_steps, seed=1000 + e, meta=meta))
    write_cvat(folder / "annotations.xml", annotations)
    return folder


@dataclass
class FakePrediction:
    curve_px: np.ndarray
    tip_px: np.ndarray
    pooled_features: np.ndarray
    eos_confidence: float = 0.9
    valid: bool = True


class FakePredictor:
    """Finds the brightest pixel (the tip) and returns a vertical curve from it; counts frames seen."""

    def __init__(self) -> None:
        self.frames_seen = 0

    def predict_batch(self, images, attention=True):
        out = []
        for image in images:
            self.frames_seen += 1
            y, x = np.unravel_index(int(np.argmax(image)), image.shape)
            curve = np.stack([np.full(10, float(x)), np.linspace(float(y), SIZE - 1, 10)], axis=1)
            out.append(FakePrediction(curve, curve[0], np.full(4, image.mean(), np.float32)))
        return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("demos"))


def test_records_need_target_pixels(tmp_path):
    write_episode(tmp_path, DemoEpisode(0, "bca", "angled", True, [DemoStep(0.0, {"ap": "a", "lat": "b"},
                                                                             (0.0, 0.0), 0.0, 0.0)] * 3))
    with pytest.raises(ValueError, match="target_px"):
        load_episode_records([tmp_path], ("ap", "lat"))
    with pytest.raises(FileNotFoundError, match="not found"):
        load_episode_records([tmp_path / "nope"], ("ap", "lat"))


def test_predictions_are_computed_once_and_cached(dataset):
    records = load_episode_records([dataset], ("ap", "lat"))
    predictor = FakePredictor()
    states = cached_states(records, ("ap", "lat"), state="predicted", predictor=predictor, checkpoint_id="fake",
                           progress=False)
    assert predictor.frames_seen == 24 * 8 * 2
    assert (dataset / "cache" / "states_fake.npz").exists()
    again = FakePredictor()
    states2 = cached_states(records, ("ap", "lat"), state="predicted", predictor=again, checkpoint_id="fake",
                            progress=False)
    assert again.frames_seen == 0
    name = records[3].steps[2].frame_names["ap"]
    np.testing.assert_allclose(states[dataset].curves[states[dataset].index[name]],
                               states2[dataset].curves[states2[dataset].index[name]])
    assert states2[dataset].pooled.shape[1] == 4


def test_train_policy_cli_learns_the_rule_from_predictions(dataset, tmp_path, monkeypatch, capsys):
    import console.cli.train_policy as cli_policy

    monkeypatch.setattr(cli_policy, "load_shape_model", lambda checkpoint: (FakePredictor(), "fake2"))
    out = tmp_path / "run"
    code = main(["train-policy", "--data", str(dataset), "--out", str(out), "--epochs", "60", "--json",
                 "--batch-size", "32", "--val-fraction", "0.2"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["train_steps"] + summary["val_steps"] == 24 * 8
    assert summary["val_steps"] > 0
    first = summary["history"][0]["val_loss"]
    assert summary["best_val_loss"] < 0.5 * first  # it learned something on unseen anatomy seeds
    policy = SplinePolicy.load(out / "policy")
    assert policy.config.pooled_dim == 4
    assert policy.meta["shape_checkpoint_id"] == "fake2"
    assert policy.meta["anatomy_seeds"] == {"min": 1000, "max": 1023, "count": 24}
    assert (out / "train.log").read_text().count("epoch") >= 60


def test_train_policy_cli_image_bc_and_gt_state(dataset, tmp_path, capsys):
    out = tmp_path / "cnn"
    code = main(["train-policy", "--data", str(dataset), "--out", str(out), "--kind", "image-bc", "--epochs", "2",
                 "--image-px", "32", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(summary["history"]) == 2
    assert (out / "policy.safetensors").exists() and (dataset / "cache" / "frames_32.npz").exists()
    code = main(["train-policy", "--data", str(dataset), "--out", str(tmp_path / "gt"), "--state", "gt",
                 "--epochs", "2", "--hidden", "32", "--layers", "2", "--dropout", "0.3", "--val-fraction", "0"])
    assert code == 0
    assert "val loss -" in capsys.readouterr().out  # no held-out anatomies: no validation loss
    payload = json.loads((tmp_path / "gt" / "policy.json").read_text())
    assert (payload["config"]["hidden"], payload["config"]["layers"], payload["config"]["dropout"]) == (32, 2, 0.3)
    assert payload["meta"]["val_loss"] is None


def test_train_policy_cli_reports_bad_input(tmp_path, capsys):
    code = main(["train-policy", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), "--state", "gt"])
    assert code == 2
    assert "not found" in capsys.readouterr().err


def test_frame_stride_keeps_the_full_move_history(dataset):
    from model.policy.config import PolicyConfig
    from model.policy.samples import build_policy_arrays

    records = load_episode_records([dataset], ("ap", "lat"))
    states = cached_states(records, ("ap", "lat"), state="gt")
    cfg = PolicyConfig(history=3)
    full = build_policy_arrays(records, states, cfg)
    half = build_policy_arrays(records, states, cfg, stride=2)
    assert len(half.actions) == len(full.actions) // 2
    np.testing.assert_allclose(half.compact, full.compact[::2])  # same inputs at the kept steps
    with pytest.raises(ValueError, match="tip_history"):
        build_policy_arrays(records, states, PolicyConfig(tip_history=True), stride=2)


def _record_of(labels: list[float], inserted_mm: list[float]):
    from model.policy.episodes import EpisodeRecord, StepRecord

    steps = [StepRecord({"ap": f"{k}.png", "lat": f"{k}.png"}, np.array([t, 0.0], np.float32), mm, 0.0)
             for k, (t, mm) in enumerate(zip(labels, inserted_mm, strict=True))]
    return EpisodeRecord(Path("."), 0, "bca", 1, {}, steps, "dagger")


def test_pull_back_labels_the_driver_kept_ignoring_are_left_out():
    from model.policy.samples import unfollowed_retreat_steps

    # The expert says "pull back" from step 2 on; the policy pushes on (2 mm per step) until step 6,
    # then follows it (pulls back 2 mm per step).
    labels = [1.0, 1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 1.0]
    inserted = [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 10.0, 8.0, 6.0]
    record = _record_of(labels, inserted)
    # ignored at steps 2-5 (the move after each is +2 mm); steps 5 and 6 come after 3 or more ignored ones,
    # step 7 after the policy followed
    assert unfollowed_retreat_steps(record, 3) == {5, 6}
    assert unfollowed_retreat_steps(record, 1) == {3, 4, 5, 6}
    assert unfollowed_retreat_steps(record, 0) == set()
    # a pull-back the driver follows at once keeps every label
    followed = _record_of(labels, [0.0, 2.0, 4.0, 2.0, 0.0, -2.0, -4.0, -6.0, -8.0, -6.0])
    assert unfollowed_retreat_steps(followed, 1) == set()
    # a wire turning in place (standing still) did not follow it either
    stalled = _record_of(labels, [0.0, 2.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0])
    assert unfollowed_retreat_steps(stalled, 3) == {5, 6, 7, 8}


def test_train_policy_cli_leaves_out_the_unfollowed_pull_backs(tmp_path, capsys, monkeypatch):
    # every label says "pull back" while the toy wire advances 2 mm a step: from step 1 on, each follows an
    # unfollowed one
    monkeypatch.setitem(globals(), "_rule", lambda tip: (-1.0, 0.0))
    data = make_dataset(tmp_path / "demos", episodes=4, steps=8)
    code = main(["train-policy", "--data", str(data), "--out", str(tmp_path / "d"), "--state", "gt", "--epochs",
                 "1", "--hidden", "16", "--layers", "1", "--val-fraction", "0", "--drop-unfollowed-retreats", "1",
                 "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["train_steps"] == 4  # the first step of each episode
    meta = json.loads((tmp_path / "d" / "policy.json").read_text())["meta"]
    assert (meta["drop_unfollowed_retreats"], meta["dropped_labels"]) == (1, 4 * 7)


def test_operator_copies_of_the_episodes_carry_clicked_marks_near_the_true_route(tmp_path):
    from hardware.sim.operator_marks import with_operator_marks

    records = load_episode_records([make_dataset(tmp_path, episodes=3, steps=2, route=True)], ("ap", "lat"))
    sizes = lambda record: {"ap": (SIZE, SIZE), "lat": (SIZE, SIZE)}  # noqa: E731
    copies = with_operator_marks(records, sizes, copies=2)
    assert len(copies) == 6 and {c.source for c in copies} == {f"{records[0].source}+operator"}
    assert [c.steps for c in copies[:2]] == [records[0].steps] * 2  # the same steps, other marks
    again = with_operator_marks(records, sizes, copies=2)
    assert all(np.array_equal(a.route_px["ap"], b.route_px["ap"]) for a, b in zip(copies, again, strict=True))
    assert not np.array_equal(copies[0].route_px["ap"], copies[1].route_px["ap"])  # each copy its own operator
    for copy in copies:
        route = copy.route_px["ap"]
        assert len(route) == len(copy.route_px["lat"]) and route[:, 1].max() <= SIZE  # clicked in the frame
        assert np.abs(route[:, 0] - 40.0).max() < 3.0  # a few px of click error off the true (vertical) route
        assert 0.5 < np.linalg.norm(copy.target_px["ap"] - TARGET) < 6.0  # near, not on, the site
    assert with_operator_marks([r.__class__(**{**r.__dict__, "route_px": None}) for r in records], sizes) == []


def test_train_policy_on_simulator_and_operator_marks(tmp_path, capsys):
    data = make_dataset(tmp_path / "data", episodes=6, steps=4, route=True)
    code = main(["train-policy", "--data", str(data), "--out", str(tmp_path / "both"), "--state", "gt", "--route",
                 "--marks", "both", "--operator-copies", "2", "--epochs", "2", "--val-fraction", "0", "--json"])
    assert code == 0
    meta = json.loads((tmp_path / "both" / "policy.json").read_text())["meta"]
    assert meta["marks"] == "both" and meta["episodes"] == 6 * 3
    assert sum(n for source, n in meta["episode_sources"].items() if source.endswith("+operator")) == 12
    capsys.readouterr()
    code = main(["train-policy", "--data", str(data), "--out", str(tmp_path / "o"), "--state", "gt", "--marks",
                 "operator", "--epochs", "1"])
    assert code == 2 and "needs --route" in capsys.readouterr().err
