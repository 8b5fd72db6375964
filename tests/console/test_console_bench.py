"""The console benchmark runs end to end (stand-in model and plant, no browser) and reports every number.

Only the report's shape and consistency are checked, never a speed (speed is documented in the README).
"""

from __future__ import annotations

from console_standins import TOY_FACTORIES

from benchmarks.console import PATH_PARTS, run


def test_benchmark_reports_every_part_of_the_frame_path_and_every_stop():
    out = run(seconds=2.0, stops=2, browser=False, factories=TOY_FACTORIES)
    assert out["frames"] > 0 and out["fps_end_to_end"] > 0
    assert out["frame_gap_ms"]["n"] >= out["frames"] - 1 and out["frame_gap_ms"]["median"] > 0
    assert out["stale_frame_limit_ms"] == 500.0 and isinstance(out["stale_frame_stops"], int)
    assert out["stop_to_control_process_ms"]["n"] == 2 and out["stop_to_motion_ended_ms"]["n"] == 2
    assert out["stop_to_control_process_ms"]["median"] <= out["stop_to_motion_ended_ms"]["median"]
    for name in PATH_PARTS:
        assert f"path_{name}_ms" in out
    assert "frame_to_browser_ms" not in out  # no browser asked for
