"""Where the X-ray field is in a frame: the round detector field (black outside) or, where the corners are not
black, the whole frame. A guidewire enters the image from outside the field, so the tracer
(model/shape/wire_trace.py) asks how far each end of a candidate lies from the field's edge.
"""

from __future__ import annotations

import cv2
import numpy as np

CORNER_FRACTION = 1 / 64  # corner blocks of this share of the side tell the level outside the field
DARK_CORNER_LEVEL = 0.15  # corners darker than this (frame in [0, 1]): a field edge inside the frame
OUTSIDE_SHARE = 0.35  # the outside is below corner level + this share of (median - corner level)
SMOOTH_FRACTION = 1 / 256  # Gaussian sigma (share of the side) before thresholding: noise does not cut the edge


def field_mask(gray: np.ndarray) -> np.ndarray:
    """(H, W) frame in [0, 1] -> (H, W) bool, True inside the X-ray field: everything but the dark region joined
    to the frame's corners (the collimated outside of a round detector field); the whole frame when the corners
    are not dark."""
    gray = np.asarray(gray, np.float32)
    height, width = gray.shape
    block = max(2, int(round(CORNER_FRACTION * min(height, width))))
    corners = [gray[:block, :block], gray[:block, -block:], gray[-block:, :block], gray[-block:, -block:]]
    corner_level = float(np.median([np.median(c) for c in corners]))
    if corner_level > DARK_CORNER_LEVEL:
        return np.ones((height, width), bool)
    sigma = max(0.5, SMOOTH_FRACTION * max(height, width))
    smooth = cv2.GaussianBlur(gray, (0, 0), sigma)
    threshold = corner_level + OUTSIDE_SHARE * (float(np.median(gray)) - corner_level)
    dark = (smooth < threshold).astype(np.uint8)
    _, labels = cv2.connectedComponents(dark, connectivity=4)
    corner_labels = {int(labels[0, 0]), int(labels[0, -1]), int(labels[-1, 0]), int(labels[-1, -1])}
    inside = ~np.isin(labels, [label for label in corner_labels if label > 0])  # label 0: the pixels not dark
    return inside if inside.any() else np.ones((height, width), bool)


def edge_distance_px(inside: np.ndarray) -> np.ndarray:
    """(H, W) bool field -> (H, W) float32 distance (px) of every pixel to the field's edge or the frame's
    border, whichever is nearer (0 outside the field)."""
    padded = np.pad(inside.astype(np.uint8), 1)  # the frame's border counts as an edge
    return cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
