"""benchmarks/console.py's suite reports every number it promises, on the simulator and on a bi-planar video,
with stand-in model and plant and no browser; and the model's own rate and stage times for scale.

Only the report's keys and consistency are checked, never a speed (speeds belong to the benchmark)."""

from __future__ import annotations

import os

from console_standins import TOY_FACTORIES

from benchmarks.console import (
    SCENARIOS,
    TABLE_ROWS,
    combine_rounds,
    format_table,
    model_scale,
    round_spread,
    run_suite,
)
from model.shape.bench import STAGES

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

SCENARIO_KEYS = (
    "source", "seconds", "source_frames", "source_fps", "frames", "overlay_results_per_s", "model_latency_ms",
    "frame_to_server_ms", "live_frame_to_server_ms", "stop_to_control_process_ms", "stop_to_motion_ended_ms",
    "cpu_idle_share", "cpu_idle_cores", "live_counters", "overlay_results_per_bench_fps", "stale_frame_stops",
)


def test_suite_reports_every_key_for_the_simulator_and_a_biplanar_video():
    out = run_suite(seconds=2.0, stops=1, scenarios=("sim", "biplanar"), browser=False, factories=TOY_FACTORIES,
                    video_fps=30.0, video_px=128, model_bench=False)
    assert set(out["scenarios"]) == {"sim", "biplanar"}
    for name, result in out["scenarios"].items():
        missing = [key for key in SCENARIO_KEYS if key not in result]
        assert not missing, (name, missing)
        assert result["frames"] > 0 and result["overlay_results_per_s"] > 0
        assert result["stop_to_control_process_ms"]["n"] == 1
        assert 0.0 <= result["cpu_idle_share"] <= 1.0
        cores = result["cpu_cores_by_role"]  # where the CPU went, per process role
        assert {"web server + live view", "control (robot, simulator)", "inference (model)"} <= set(cores)
        assert cores["web server + live view"] > 0 and all(v >= 0 for v in cores.values())
        assert sum(cores.values()) <= (os.cpu_count() or 1) * 1.1
        if result["live_counters"] is not None:  # the console's live view counts what it showed
            assert result["live_frames_shown"] >= 0 and "display_bytes_per_s_per_browser" in result
    video = out["scenarios"]["biplanar"]
    assert video["source"].startswith("loop:") and video["source_nominal_fps"] == 30.0
    assert video["source_frames"] > 0  # the looped video kept numbering its frames
    table = format_table(out)
    assert all(label in table for label, _, _ in TABLE_ROWS)
    assert "cores: inference (model)" in table
    assert set(SCENARIOS) >= set(out["scenarios"])


def test_model_scale_reports_the_one_plane_bench_rate_and_every_stage_float_and_fast():
    out = model_scale(frames=3, stage_pairs=2)
    assert out["splineformer_bench_fps_one_plane"] > 0
    for name in ("float", "fast", "ratio"):
        assert set(out["model_stages_ms"][name]) == set(STAGES)
        assert all(value > 0 for value in out["model_stages_ms"][name].values())


def test_rounds_combine_into_medians_field_by_field_with_their_range():
    rounds = [{"overlay_results_per_s": v, "browser_live_per_source_frame": d, "source": "sim",
               "live_frame_to_browser_ms": {"median": m, "p95": p, "max": p + 10, "n": 100},
               "cpu_cores_by_role": {"browser": c}}
              for v, d, m, p, c in ((10.0, 0.8, 40.0, 120.0, 0.9), (16.0, 0.9, 30.0, 80.0, 0.7),
                                    (12.0, 0.95, 35.0, 100.0, 0.8))]
    combined = combine_rounds(rounds)
    assert combined["overlay_results_per_s"] == 12.0 and combined["browser_live_per_source_frame"] == 0.9
    assert combined["live_frame_to_browser_ms"] == {"median": 35.0, "p95": 100.0, "max": 110.0, "n": 300}
    assert combined["cpu_cores_by_role"] == {"browser": 0.8} and combined["source"] == "sim"
    assert combined["source_fps"] is None  # a number no round had
    spread = round_spread(rounds)
    assert spread["overlay_results_per_s"] == [10.0, 16.0]
    assert spread["live_frame_to_browser_ms"] == [80.0, 120.0]  # the p95s
    assert "overlay_frame_to_browser_ms" not in spread


def test_suite_in_two_rounds_reports_medians_and_ranges():
    out = run_suite(seconds=1.0, stops=1, scenarios=("sim",), browser=False, factories=TOY_FACTORIES,
                    model_bench=False, rounds=2)
    assert out["rounds"] == 2 and out["scenarios"]["sim"]["overlay_results_per_s"] > 0
    low, high = out["spread"]["sim"]["overlay_results_per_s"]
    assert low <= out["scenarios"]["sim"]["overlay_results_per_s"] <= high
    assert "median over 2 rounds" in format_table(out)
