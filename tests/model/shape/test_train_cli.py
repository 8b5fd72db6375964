"""`splineformer train` end to end on a tiny CVAT dataset: 1 epoch, resume, U-Net, evaluate and bench."""

import json

import pytest
import torch

from console.cli import main
from model.shape.synthetic_curves import write_dataset

torch.set_num_threads(1)

TINY = ["--set", "image_size_px=32", "--set", "patch_size_px=8", "--set", "d_model=32", "--set", "num_heads=2",
        "--set", "encoder_layers=1", "--set", "decoder_layers=1", "--set", "ffn_dim=32", "--set", "tip_channels=8",
        "--set", "max_tokens=10"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data") / "tiny", frames=24, size_px=32, seed=3, videos=6)


def test_train_resume_evaluate_bench(data, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--data", str(data), "--out", str(run), "--epochs", "1", "--batch-size", "8", "--val-fraction", "0.3",
            "--threads", "1", "--no-progress", *TINY]
    assert main(args) == 0
    for name in ("best.safetensors", "best.json", "last.safetensors", "last.json", "last_state.pt", "log.jsonl"):
        assert (run / name).is_file(), name
    assert (data / ".splineformer_cache_32px_10tok.pt").is_file()  # frames cached beside the data
    first = json.loads((run / "last.json").read_text())
    assert first["meta"]["epoch"] == 1 and first["config"]["d_model"] == 32
    # Resume to 2 epochs: continues from the saved step instead of starting over.
    assert main(["train", "--out", str(run), "--resume", "--epochs", "2", "--no-progress"]) == 0
    second = json.loads((run / "last.json").read_text())
    assert second["meta"]["epoch"] == 2 and second["meta"]["step"] == 2 * first["meta"]["step"]
    assert len((run / "log.jsonl").read_text().splitlines()) == 2

    # Fine-tuning from a checkpoint: the network comes from its JSON (no --set needed), a fresh schedule.
    tuned = tmp_path / "tuned"
    assert main(["train", "--data", str(data), "--out", str(tuned), "--init", str(run / "last.safetensors"),
                 "--epochs", "1", "--batch-size", "8", "--val-fraction", "0.3", "--warmup-steps", "2", "--threads", "1",
                 "--no-progress", "--token-noise-px", "1", "--control-spacing-px", "8"]) == 0
    tuned_doc = json.loads((tuned / "last.json").read_text())
    assert tuned_doc["config"]["d_model"] == 32 and tuned_doc["meta"]["step"] == first["meta"]["step"]
    assert tuned_doc["meta"]["train_config"]["token_noise_px"] == 1.0
    assert tuned_doc["meta"]["train_config"]["control_spacing_px"] == 8.0
    assert (data / ".splineformer_cache_32px_10tok_8sp.pt").is_file()  # spaced targets cached apart
    assert tuned_doc["meta"]["init"] == str(run / "last.safetensors")
    assert main(["train", "--out", str(tuned), "--resume", "--epochs", "2", "--no-progress"]) == 0
    resumed_doc = json.loads((tuned / "last.json").read_text())
    assert resumed_doc["meta"]["epoch"] == 2 and resumed_doc["meta"]["init"] == str(run / "last.safetensors")

    unet_run = tmp_path / "unet"
    assert main(["train", "--model", "unet", "--data", str(data), "--out", str(unet_run), "--epochs", "1",
                 "--batch-size", "8", "--val-fraction", "0.3", "--threads", "1", "--no-progress",
                 "--set", "image_size_px=32", "--set", "base_channels=4", "--set", "levels=3"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(run / "best.safetensors"), "--data", str(data), "--baseline", "unet",
                 "--baseline-checkpoint", str(unet_run / "last.safetensors"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for method in (result, result["baseline"]):
        assert method["frames"] == 24
        for key in ("tip_error_px", "tip_error_mm", "curve_distance_px", "hausdorff_px", "fragments"):
            assert "median" in method[key] or "mean" in method[key]
        assert 0.0 <= method["tip_under_2mm"] <= 1.0
    assert result["fragments"] == {"mean": 1.0, "max": 1}  # one spline per frame
    assert result["refined"] is True  # scored as the console sees it: snapped onto the wire
    assert main(["evaluate", "--checkpoint", str(run / "best.safetensors"), "--data", str(data), "--no-refine",
                 "--json"]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert raw["refined"] is False and raw["frames"] == 24 and "baseline" not in raw
    assert main(["bench", "--checkpoint", str(run / "best.safetensors"), "--frames", "3", "--threads", "1", "--json"]) == 0
    bench = json.loads(capsys.readouterr().out)
    assert bench["fps"] > 0 and bench["latency_ms"]["median"] > 0 and bench["cache_speedup"] > 0


def test_resume_without_a_run_is_a_clear_error(tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "cannot resume" in capsys.readouterr().err


def test_missing_data_folder_is_a_clear_error(tmp_path, capsys):
    assert main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 2
    assert "not found" in capsys.readouterr().err
