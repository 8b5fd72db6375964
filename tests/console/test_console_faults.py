"""The fault suite (console.faults) at a small size: a few faults on the simulator and on the fake GRBL board,
with the stand-in shape model and policy (the robot, the browser process, the proxy and the pty are real)."""

from __future__ import annotations

import os

import pytest
from console_standins import make_toy_policy, make_toy_predictor

from console.faults.__main__ import main as faults_main
from console.faults.__main__ import table
from console.faults.cases import FAULTS
from console.faults.run import run_fault

STANDINS = {"predictor": make_toy_predictor, "policy": make_toy_policy}


def _fault(name: str, world: str):
    return next(f for f in FAULTS if f.name == name and f.world == world)


@pytest.mark.parametrize(("name", "world"), [
    ("STOP press", "grbl"),
    ("board reset mid-jog", "grbl"),
    ("browser network cut", "sim"),
    ("NaN prediction", "sim"),
    ("disk full", "sim"),
])
def test_fault_leaves_the_robot_still_names_it_and_keeps_the_recording(tmp_path, name, world):
    if name == "disk full" and os.geteuid() != 0:
        pytest.skip("the disk-full fault mounts a small tmpfs: needs root")
    row = run_fault(_fault(name, world), tmp_path, factories=STANDINS)
    assert row.still_after_ms is not None, row.note
    assert row.passed, row
    assert row.still_after_ms <= _fault(name, world).limit_s * 1e3
    assert row.shown, "the operator was told nothing"
    assert row.frames_kept >= row.frames_before > 0
    assert name in table([row])


def test_a_fault_that_cannot_run_is_a_failed_row_not_a_crash(tmp_path):
    broken = _fault("STOP press", "grbl")
    from dataclasses import replace

    row = run_fault(replace(broken, world="nowhere"), tmp_path, factories=STANDINS)
    assert not row.passed and row.note.startswith("could not run: KeyError")


def test_faults_cli_lists_every_fault_and_rejects_an_unknown_one(capsys):
    assert faults_main(["--list"]) == 0
    listed = capsys.readouterr().out
    assert all(f.name in listed for f in FAULTS)
    with pytest.raises(SystemExit):
        faults_main(["--faults", "no such fault"])
