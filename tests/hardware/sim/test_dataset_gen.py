import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.formats.cvat import read_cvat
from common.formats.demos import read_episodes
from console.cli import main
from hardware.sim.dataset import SimulateConfig, episode_plan, simulate, task_name
from model.shape.dataset_stats import compute_stats

cv2.setNumThreads(1)


def test_episode_plan_covers_targets_wires_and_contrast_early():
    config = SimulateConfig(out_dir="/tmp/unused", episodes=8, seed=100)
    plan = episode_plan(config)
    assert [p.anatomy_seed for p in plan] == list(range(100, 108))
    first4 = plan[:4]
    assert {p.target for p in first4} == {"bca", "lcca"}
    assert {p.wire for p in first4} == {"angled", "straight"}
    assert {p.contrast for p in first4} == {True, False}
    assert len({(p.target, p.wire, p.contrast) for p in plan}) == 8
    only_on = episode_plan(SimulateConfig(out_dir="/tmp/unused", episodes=3, contrast="on", wires=("straight",)))
    assert all(p.contrast and p.wire == "straight" for p in only_on)
    assert task_name(plan[1], "lat") == f"{int(plan[1].contrast)}-lcca-angled-1-lat"


@pytest.mark.parametrize("kwargs, match", [
    ({"episodes": 0}, "--episodes"),
    ({"targets": ("aorta",)}, "--targets"),
    ({"wires": ("curly",)}, "--wires"),
    ({"views": ("pa",)}, "--views"),
    ({"contrast": "sometimes"}, "--contrast"),
    ({"size_px": 4096}, "--size"),
    ({"every": 0}, "--every"),
])
def test_bad_settings_raise_clear_errors(kwargs, match):
    base = {"out_dir": "/tmp/unused", "episodes": 1}
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        SimulateConfig(**base)


def _tree_bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != "simulate.json"}


@pytest.fixture(scope="module")
def push_dataset(tmp_path_factory):
    """Two short episodes driven by the advance-only policy, once with 1 worker and once with 2."""
    folders = {}
    for workers in (1, 2):
        out = tmp_path_factory.mktemp(f"sim_w{workers}")
        config = SimulateConfig(out_dir=str(out), episodes=2, max_steps=10, seed=11, policy="push")
        summary = simulate(config, workers=workers, progress=False)
        folders[workers] = (out, summary)
    return folders


def test_dataset_is_identical_for_any_worker_count(push_dataset):
    (a, _), (b, _) = push_dataset[1], push_dataset[2]
    files_a, files_b = _tree_bytes(a), _tree_bytes(b)
    assert files_a.keys() == files_b.keys()
    assert any(name.endswith(".png") for name in files_a)
    for name in files_a:
        assert files_a[name] == files_b[name], name


def test_cvat_file_names_frames_tip_first_and_fits(push_dataset):
    out, summary = push_dataset[1]
    annotations = read_cvat(out / "annotations.xml")
    assert len(annotations) == summary["frames_annotated"] > 20
    assert summary["frames_written"] == 2 * 2 * 11  # 2 episodes x 2 views x (10 steps + final frame)
    pattern = re.compile(r"^[01]-(bca|lcca)-(angled|straight)-\d+-(ap|lat)$")
    for a in annotations:
        assert pattern.match(a.task), a.task
        assert a.task.endswith(a.name.split("/")[-1].split("_")[0])
        image = cv2.imread(str(out / a.name), cv2.IMREAD_UNCHANGED)
        assert image is not None and image.shape == (a.height, a.width) == (256, 256) and image.dtype == np.uint8
        assert (a.points_px >= 0).all() and (a.points_px <= 256).all()
        # The drawn wire is under the ground truth near the tip (darker than the local surroundings).
        tip = a.points_px[0]
        x, y = int(tip[0]), int(tip[1])
        assert image[max(0, y - 1):y + 2, max(0, x - 1):x + 2].min() < np.median(image)
    stats = compute_stats(out / "annotations.xml")
    assert not stats.failed
    assert stats.fit_error_px["p95"] < 1.0


def test_demonstrations_reference_written_frames(push_dataset):
    out, summary = push_dataset[1]
    demos = read_episodes(out)
    assert [d.episode for d in demos] == [0, 1]
    assert [d.seed for d in demos] == [11, 12]
    assert {d.wire for d in demos} == {"angled"}
    for demo in demos:
        assert len(demo.steps) == 10
        assert demo.meta["contrast"] in (True, False)
        assert set(demo.meta["target_px"]) == {"ap", "lat"} and len(demo.meta["target_mm"]) == 3
        for step in demo.steps:
            assert -1.0 <= step.action[0] <= 1.0 and -1.0 <= step.action[1] <= 1.0
            assert set(step.frame_ids) == {"ap", "lat"}
            assert all((out / name).is_file() for name in step.frame_ids.values())
        inserted = [s.inserted_mm for s in demo.steps]
        assert inserted[-1] > inserted[0] + 8.0  # the wire advanced
    saved = json.loads((out / "simulate.json").read_text())
    assert saved["anatomy_seeds"] == [11, 12]


def test_existing_dataset_is_not_overwritten(push_dataset):
    out, _ = push_dataset[1]
    with pytest.raises(ValueError, match="already exists"):
        simulate(SimulateConfig(out_dir=str(out), episodes=1, max_steps=1, policy="push"), progress=False)


def test_cli_runs_an_expert_episode(tmp_path, capsys):
    out = tmp_path / "d"
    code = main(["simulate", "--out", str(out), "--episodes", "1", "--max-steps", "8", "--every", "4",
                 "--views", "ap", "--size", "128", "--targets", "lcca", "--wires", "straight",
                 "--contrast", "off", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames_written"] == 3  # steps 0 and 4, plus the final frame
    demo = read_episodes(out)[0]
    assert demo.target == "lcca" and demo.wire == "straight" and demo.meta["contrast"] is False
    assert [bool(s.frame_ids) for s in demo.steps] == [True, False, False, False, True, False, False, False]
    assert all(s.source == "expert" for s in demo.steps)


def test_cli_reports_bad_arguments_in_one_line(tmp_path, capsys):
    code = main(["simulate", "--out", str(tmp_path / "x"), "--episodes", "1", "--targets", "liver"])
    assert code == 2
    assert "--targets" in capsys.readouterr().err
