import cv2
import numpy as np
import pytest
import torch

from common.formats.cvat import Annotation, write_cvat
from model.shape.bspline import tokens_to_curve
from model.shape.dataset import SplineDataset, collate_samples, load_samples, split_by_video


def _write_dataset(root, videos=6, frames=3, size=128):
    annotations = []
    rng = np.random.default_rng(0)
    for v in range(videos):
        for view in ("ap", "lat"):
            for f in range(frames):
                name = f"images/{v:05d}/{view}_{f:04d}.png"
                image = rng.integers(0, 255, (size, size), dtype=np.uint8)
                (root / name).parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / name), image)
                x = np.linspace(20, 100, 12)
                points = np.stack([x, 64 + 20 * np.sin(x / 20 + v)], axis=1)
                annotations.append(Annotation(name, size, size, points, f"{v % 2}-bca-angled-{v}-{view}"))
    write_cvat(root / "annotations.xml", annotations)
    return annotations


def test_items_are_resized_and_tokens_rescaled(tmp_path):
    _write_dataset(tmp_path)
    samples = load_samples([tmp_path])
    dataset = SplineDataset(samples, image_size_px=64)
    item = dataset[0]
    assert item["image"].shape == (1, 64, 64)
    assert -1.0 <= item["image"].min() and item["image"].max() <= 1.0
    n = int(item["mask"].sum())
    assert item["eos"][n - 1] == 1 and item["eos"].sum() == 1
    curve = tokens_to_curve(item["tokens"][:n].numpy(), (64, 64))
    # The curve lives in the 64 px frame: the annotated tip (20, y) scaled by 0.5.
    np.testing.assert_allclose(curve.sample(2)[0], samples[0][0].points_px[0] * 0.5, atol=0.6)
    batch = collate_samples([dataset[0], dataset[1]])
    assert batch["image"].shape == (2, 1, 64, 64) and isinstance(batch["points_px"], list)


def test_split_keeps_videos_and_both_views_together(tmp_path):
    _write_dataset(tmp_path, videos=10)
    samples = load_samples([tmp_path])
    train, test = split_by_video(samples, test_fraction=0.3, seed=1)
    assert len(train) + len(test) == len(samples) and test
    videos = lambda part: {a.name.split("/")[1] for a, _ in part}  # noqa: E731
    assert not videos(train) & videos(test)
    for a, _ in test:  # both planes of a test video are in test
        other = a.name.replace("/ap_", "/lat_") if "/ap_" in a.name else a.name.replace("/lat_", "/ap_")
        assert other in {b.name for b, _ in test}
    # Stratified: each condition prefix ("0-bca-angled", "1-bca-angled") contributes test videos.
    assert {a.task[0] for a, _ in test} == {"0", "1"}


def test_missing_and_corrupt_images_name_the_file(tmp_path):
    _write_dataset(tmp_path, videos=1, frames=1)
    dataset = SplineDataset(load_samples([tmp_path]), image_size_px=64)
    (tmp_path / dataset.samples[0][0].name).write_bytes(b"not a png")
    with pytest.raises(ValueError, match="cannot be decoded"):
        dataset[0]
    (tmp_path / dataset.samples[0][0].name).unlink()
    with pytest.raises(FileNotFoundError, match="ap_0000.png"):
        dataset[0]
    assert isinstance(dataset[1]["image"], torch.Tensor)
