"""U-Net baseline: shapes, mask -> skeleton -> longest path, fragments, learning a trivial mask."""

import numpy as np
import torch

from model.shape.bspline import rasterize_curve
from model.shape.unet import UNet, UNetConfig, longest_path, mask_to_polyline, segmentation_loss, target_masks

torch.set_num_threads(1)


def test_forward_shape():
    model = UNet(UNetConfig(image_size_px=32, base_channels=4, levels=3))
    assert model(torch.randn(2, 1, 32, 32)).shape == (2, 32, 32)


def test_mask_to_polyline_orders_tip_first_and_counts_fragments():
    # Tip at the centre of pixel (40, 30) (CVAT convention), leaves the 64 px frame at the bottom.
    line = np.array([[40.5, 30.5], [40.5, 63.5]])
    mask = rasterize_curve(line, (64, 64), 3).astype(np.float32) / 255
    result = mask_to_polyline(mask)
    assert result.fragments == 1
    assert abs(result.polyline_px[0][0] - 40.5) < 1e-9  # no half-pixel offset across the line
    # Skeletonising a 3 px wide line shortens it by about its half width at each end.
    assert np.linalg.norm(result.polyline_px[0] - [40.5, 30.5]) <= 2.0
    assert np.linalg.norm(result.polyline_px[-1] - [40.5, 63.5]) <= 2.0
    mask[45:47] = 0  # break the wire: two fragments; the longest piece is the lower one
    broken = mask_to_polyline(mask)
    assert broken.fragments == 2
    assert broken.polyline_px[:, 1].min() >= 45


def test_empty_mask_gives_no_polyline():
    result = mask_to_polyline(np.zeros((32, 32)))
    assert result.fragments == 0 and result.polyline_px.shape == (0, 2)


def test_longest_path_on_a_branch():
    skeleton = np.zeros((20, 20), bool)
    skeleton[10, 2:18] = True
    skeleton[3:10, 5] = True  # a short side branch
    path = longest_path(skeleton)
    ends = {tuple(path[0]), tuple(path[-1])}
    assert len(path) >= 16 and (17.0, 10.0) in ends


def test_training_reduces_the_loss():
    torch.manual_seed(0)
    model = UNet(UNetConfig(image_size_px=32, base_channels=4, levels=3))
    lines = [np.array([[5.0, 5.0 + 4 * i], [28.0, 20.0]]) for i in range(4)]
    target = target_masks(lines, 32, 3)
    images = (1 - 2 * target)[:, None] * 0.5
    opt = torch.optim.Adam(model.parameters(), 1e-2)
    first = None
    for _ in range(30):
        loss = segmentation_loss(model(images), target)
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.7 * first
