"""`splineformer finetune`: a lab's own frames in Guide3D's layout (one CVAT XML, 1024x1024 bi-planar images named
TASK/NNN.png) fine-tune the shipped shape model end to end; the result loads and predicts."""

import json

import cv2
import numpy as np
import pytest

from common.formats.cvat import Annotation, write_cvat
from console.cli import main
from model.checkpoint import load_checkpoint
from model.defaults import SHAPE_CHECKPOINT
from model.shape.synthetic_curves import random_polyline, render_frame


@pytest.fixture(scope="module")
def lab_set(tmp_path_factory):
    """2 videos x 2 cameras x 2 frames of 1024x1024 with a drawn wire, plus one frame without a wire."""
    root = tmp_path_factory.mktemp("lab")
    rng = np.random.default_rng(3)
    annotations = []
    for video in (1, 2):
        for camera in (1, 2):
            task = f"0-bca-angle-{video}-{camera}"
            (root / task).mkdir()
            for frame in range(2):
                points = random_polyline(rng, 256)
                image = cv2.resize(render_frame(rng, points, 256), (1024, 1024), interpolation=cv2.INTER_LINEAR)
                name = f"{task}/{frame:03d}.png"
                cv2.imwrite(str(root / name), image)
                annotations.append(Annotation(name=name, width=1024, height=1024, points_px=points * 4.0, task=task))
    empty = "0-bca-angle-2-1/002.png"
    cv2.imwrite(str(root / empty), np.full((1024, 1024), 140, np.uint8))
    annotations.append(Annotation(name=empty, width=1024, height=1024, points_px=np.zeros((0, 2)),
                                  task="0-bca-angle-2-1"))
    write_cvat(root / "cvat.xml", annotations)
    return root


def test_finetune_on_a_guide3d_layout_writes_a_checkpoint_that_predicts(lab_set, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["finetune", "--data", str(lab_set / "cvat.xml"), "--out", str(out), "--epochs", "1",
                 "--batch-size", "4", "--threads", "1", "--val-fraction", "0.4", "--no-progress"])
    printed = capsys.readouterr().out
    assert code == 0
    summary = json.loads(printed.strip().splitlines()[-1])
    assert summary["frames"] > 0
    model, document = load_checkpoint(out / "last.safetensors")
    shipped, shipped_document = load_checkpoint(SHAPE_CHECKPOINT)
    assert model.config == shipped.config  # the shipped architecture, fine-tuned
    meta = document["meta"]
    assert meta["init"] == str(SHAPE_CHECKPOINT)
    assert meta["train_config"]["data_dirs"] == [str(lab_set / "cvat.xml")]
    trained_with = shipped_document["meta"]["train_config"]
    assert meta["train_config"]["control_spacing_px"] == trained_with["control_spacing_px"]
    code = main(["predict", "--json", "--checkpoint", str(out / "last.safetensors"), str(lab_set / "0-bca-angle-1-1/000.png")])
    line = json.loads(capsys.readouterr().out.strip())
    assert code == 0 and line["width"] == 1024 and len(line["curve_px"]) > 2


def test_finetune_names_a_missing_annotation_file(tmp_path, capsys):
    code = main(["finetune", "--data", str(tmp_path), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and "annotations.xml" in err and str(tmp_path) in err


def test_finetune_of_a_wire_map_model_trains_its_cnn_alone(lab_set, tmp_path, capsys):
    import torch

    from model.checkpoint import save_checkpoint
    from model.shape.network import SplineFormer, SplineFormerConfig

    torch.manual_seed(0)
    config = SplineFormerConfig(image_size_px=64, patch_size_px=16, d_model=32, num_heads=2, encoder_layers=1,
                                decoder_layers=1, ffn_dim=32, max_tokens=10, tip_channels=8, stem="conv",
                                stem_channels=4, wire_head=True, curve_source="wire_map")
    start = tmp_path / "map.safetensors"
    save_checkpoint(start, SplineFormer(config), {"train_config": {"preset": "real", "loss": {"lambda_wire": 4}}})
    out = tmp_path / "run"
    assert main(["finetune", "--data", str(lab_set / "cvat.xml"), "--out", str(out), "--checkpoint", str(start),
                 "--epochs", "1", "--batch-size", "4", "--threads", "1", "--val-fraction", "0.4",
                 "--no-progress"]) == 0
    capsys.readouterr()
    before, _ = load_checkpoint(start)
    after, document = load_checkpoint(out / "last.safetensors")
    moved = [k for k, v in before.state_dict().items() if not torch.equal(v, after.state_dict()[k])]
    assert moved and all(k.startswith("tip.") for k in moved)
    assert document["meta"]["train_config"]["parts"] == "wire"
    assert document["meta"]["train_config"]["loss"] == {"lambda_wire": 4}
