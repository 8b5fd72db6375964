"""benchmarks.validity_on_dataset: every wire frame lands in one of good / between / wrong, no-wire frames are
counted apart, and the score is the tip error and the curve's median distance to the true wire."""

import numpy as np

from benchmarks.validity_on_dataset import run, score
from model.shape.synthetic_curves import write_dataset


def test_score_measures_against_the_whole_true_wire_not_only_its_vertices():
    truth = np.array([[50.0, 0.0], [50.0, 100.0]])  # two vertices, a 100 px wire
    curve = np.stack([np.full(11, 53.0), np.linspace(0.0, 100.0, 11)], axis=1)
    tip, median = score(curve, curve[0], truth)
    assert np.isclose(tip, 3.0) and abs(median - 3.0) < 0.1


def test_run_counts_every_frame_once(tmp_path):
    data = write_dataset(tmp_path / "data", frames=6, size_px=64, seed=1, videos=2, no_wire=2)
    result = run(data, None, None)
    assert result["good"] + result["between"] + result["wrong"] == result["wire_frames"] == 6
    assert result["nowire_frames"] == 2 and result["nowire_called_invalid"] is not None
    assert sum(result["invalid_reasons"].values()) <= result["wire_frames"]
