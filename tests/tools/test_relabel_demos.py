"""Relabelling recorded demonstrations with the expert's push past a rim: the same labels as collecting afresh."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.formats.demos import read_episodes
from model.policy.collect import CollectConfig, collect
from tools.relabel_demos import main, relabel_folder

SEED = 12244  # LCCA: the LSA's rim 9 mm before the LCCA's; the expert turns its bend in place there


@pytest.fixture(scope="module")
def labelled_twice(tmp_path_factory):
    """One trajectory (driven by the expert that turns in place at the rim), labelled by that expert and by
    one that pushes on while it turns."""
    from hardware.sim.env import EnvConfig, NavigationEnv
    from hardware.sim.expert import ExpertConfig, ScriptedExpert

    env = NavigationEnv(EnvConfig(max_steps=85))
    config = CollectConfig(seeds=(SEED,), targets=("lcca",), mode="dagger", max_steps=85)
    folders = {}
    for blind_push in (0.0, 1.0):
        folders[blind_push] = tmp_path_factory.mktemp(f"blind{blind_push}")
        driver = ScriptedExpert(env, ExpertConfig(avoid_blind_push=0.0))
        labeller = ScriptedExpert(env, ExpertConfig(avoid_blind_push=blind_push))
        collect(folders[blind_push], config, env=env, agent=driver, expert=labeller, progress=False,
                log=lambda m: None)
    return folders


def _labels(folder) -> np.ndarray:
    (demo,) = read_episodes(folder)
    return np.array([s.action for s in demo.steps])  # (T, 2)


def test_relabelling_gives_the_labels_of_the_expert_that_pushes_past_the_rim(labelled_twice, tmp_path):
    old, fresh = _labels(labelled_twice[0.0]), _labels(labelled_twice[1.0])
    assert old.shape == fresh.shape
    changed = np.flatnonzero(np.any(old != fresh, axis=1))
    assert len(changed) > 0  # the trajectory reaches the rim
    out = tmp_path / "relabelled"
    counts = relabel_folder(labelled_twice[0.0], out, blind_push=1.0)
    assert counts["relabelled"] == len(changed) and counts["episodes"] == 1
    np.testing.assert_array_equal(_labels(out), fresh)
    (demo,) = read_episodes(out)
    assert demo.meta["relabelled"]["avoid_blind_push"] == 1.0
    assert (out / demo.steps[0].frame_ids["ap"]).exists()  # frames linked, not lost
    np.testing.assert_array_equal(_labels(labelled_twice[0.0]), old)  # the source is left as it was


def test_relabel_command_names_what_it_cannot_use(labelled_twice, tmp_path, capsys):
    assert main([str(tmp_path / "missing"), str(tmp_path / "out")]) == 2
    assert "no demonstrations" in capsys.readouterr().err
    assert main([str(labelled_twice[0.0]), str(labelled_twice[0.0])]) == 2
    assert "somewhere else" in capsys.readouterr().err
    assert main([str(labelled_twice[0.0]), str(tmp_path / "out"), "--blind-push", "0"]) == 2
    assert "blind_push" in capsys.readouterr().err
    assert main([str(labelled_twice[0.0]), str(tmp_path / "out")]) == 0
    assert json.loads(capsys.readouterr().out)["relabelled"] > 0
