"""benchmarks.trace_choice: whether a wire-map model's map holds a path on the true wire, and whether the
tracer chose it."""

import numpy as np
import pytest
import torch

from benchmarks.trace_choice import median_distance_px, run, wire_rank
from model.checkpoint import save_checkpoint
from model.shape.network import SplineFormer, SplineFormerConfig
from model.shape.synthetic_curves import write_dataset

MAP_MODEL = SplineFormerConfig(
    image_size_px=64, patch_size_px=16, d_model=32, num_heads=2, encoder_layers=1, decoder_layers=1, ffn_dim=32,
    max_tokens=12, tip_channels=8, stem="conv", stem_channels=4, wire_head=True, curve_source="wire_map",
)


def test_a_candidate_is_on_the_wire_by_its_median_distance_and_the_first_such_is_ranked():
    truth = np.array([[0.0, 50.0], [100.0, 50.0]])
    beside = np.stack([np.linspace(0, 100, 11), np.full(11, 58.0)], axis=1)  # 8 px off all along
    far = np.stack([np.linspace(0, 100, 11), np.full(11, 90.0)], axis=1)
    assert median_distance_px(beside, truth) == pytest.approx(8.0, abs=0.05)
    assert wire_rank([far, beside], truth, on_wire_px=10.0) == 1
    assert wire_rank([far, beside], truth, on_wire_px=5.0) is None


def test_run_counts_frames_consistently_for_a_wire_map_model(tmp_path):
    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / "map.safetensors", SplineFormer(MAP_MODEL))
    data = write_dataset(tmp_path / "data", frames=6, size_px=64, seed=1, videos=2)
    result = run(data, str(checkpoint), None)
    assert result["wire_frames"] == 6
    assert result["chosen_on_wire"] <= result["map_holds_wire"] <= result["wire_frames"] - result["no_trace"]
    assert sum(result["rank_of_wire"].values()) == result["map_holds_wire"]


def test_run_refuses_a_model_whose_curve_does_not_come_from_a_map(tmp_path):
    with pytest.raises(ValueError, match="does not come from a wire map"):
        run(tmp_path, None, None)  # the shipped model: its decoder draws the curve
