"""The scripted procedure (tools.check_procedure) drives teleop then autonomy and reads its own run back.

With the stand-in plant no episode ends, so only the procedure's bookkeeping is checked: the operator's
push, the policy's moves and the frames, as Rerun's reader finds them in the recording.
"""

from __future__ import annotations

from pathlib import Path

from console_standins import TOY_FACTORIES, make_marked_target_policy

from console.rrd_reader import read_columns
from tools.check_procedure import run


def test_procedure_records_the_operator_then_the_policy(tmp_path):
    out = run(teleop_mm=5.0, autonomy_s=2.0, runs_dir=tmp_path, factories=TOY_FACTORIES)
    assert out["teleop_mm"] >= 5.0
    assert not out["target_reached"] and out["autonomy_refusals"] == 0 and out["autonomy_stops"] == 0
    assert out["recorded_moves"]["operator"] >= 1 and out["recorded_moves"]["policy"] >= 1
    assert out["recorded_moves"] == out["applied_moves"]  # every move the robot made is in the recording, once
    assert set(out["recorded_frames"]) == {"ap", "lat"}
    assert 0 < min(out["recorded_frames"].values()) <= out["frames_processed"] + 1
    assert Path(out["recording"]).parent == tmp_path and Path(out["recording"]).exists()


def test_procedure_with_operator_marks_sets_them_and_the_policy_acts_on_them(tmp_path):
    factories = {**TOY_FACTORIES, "policy": make_marked_target_policy}  # refuses unless a target is marked
    out = run(teleop_mm=5.0, autonomy_s=2.0, runs_dir=tmp_path, factories=factories, marks="operator")
    assert out["marks"] == "operator" and out["recorded_moves"]["policy"] >= 1
    marks = read_columns(Path(out["recording"]))["/marks"]["TextLog:text"]
    assert len(marks) == 1 and "simulated operator" in marks[0][0] and '"origin": "operator"' in marks[0][0]
