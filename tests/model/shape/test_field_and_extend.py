"""The X-ray field of a frame (model/shape/field_of_view.py) and following a wire past its map
(model/shape/wire_extend.py)."""

import cv2
import numpy as np

from model.shape.field_of_view import edge_distance_px, field_mask
from model.shape.line_support import LineImage
from model.shape.refine import RefineConfig
from model.shape.wire_extend import MAX_GAP_PX, continuation_px, extend_tip, settle_tip


def _circle_frame(size: int = 512, radius: float = 230.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:size, 0:size] + 0.5
    inside = (xs - size / 2) ** 2 + (ys - size / 2) ** 2 <= radius**2
    frame = np.where(inside, 0.55 + 0.1 * np.sin(xs / 40.0), 0.02) + rng.normal(0, 0.01, (size, size))
    frame[200:260, 150:400] *= np.where(inside[200:260, 150:400], 0.5, 1.0)  # a dark organ inside the field
    return np.clip(frame, 0, 1).astype(np.float32), inside


def test_field_mask_finds_a_round_detector_field_and_keeps_dark_regions_inside_it():
    frame, truth = _circle_frame()
    found = field_mask(frame)
    assert (found != truth).mean() < 0.01
    assert found[230, 300]  # the dark organ is inside the field


def test_field_mask_is_the_whole_frame_when_the_corners_are_not_dark():
    frame = np.full((300, 300), 0.6, np.float32)
    frame[100:200, 100:200] = 0.05  # dark, but not joined to a corner
    assert field_mask(frame).all()


def test_edge_distance_counts_the_frame_border_and_the_field_edge():
    inside = np.ones((100, 100), bool)
    inside[:, :20] = False
    distance = edge_distance_px(inside)
    assert distance[50, 10] == 0 and abs(distance[50, 30] - 10) <= 1.5 and abs(distance[95, 60] - 5) <= 1.5


def _line_frame(points: np.ndarray, size: int = 512, seed: int = 1, contrast: float = 0.25) -> np.ndarray:
    """(S, S) model frame in [-1, 1]: noise, and a 2-px dark line along the points."""
    rng = np.random.default_rng(seed)
    frame = np.full((size, size), 0.3, np.float32) + rng.normal(0, 0.02, (size, size)).astype(np.float32)
    canvas = np.zeros((size, size), np.uint8)
    cv2.polylines(canvas, [np.round(points * 16).astype(np.int32).reshape(-1, 1, 2)], False, 255, 2, cv2.LINE_AA,
                  shift=4)
    return frame - contrast * canvas.astype(np.float32) / 255.0


def _wire(size: int = 512, n: int = 400) -> np.ndarray:
    """A bent wire from the left border; (n, 2), border end first."""
    t = np.linspace(0, 1, n)
    return np.stack([20 + 380 * t, 250 + 80 * np.sin(2.2 * t)], axis=1)


def _image(frame: np.ndarray) -> LineImage:
    return LineImage.of(frame, RefineConfig())


def test_extension_follows_the_line_to_its_end_and_no_further():
    wire = _wire()
    image = _image(_line_frame(wire))
    known = wire[:150][::-1]  # tip first: the map saw the first 150 points only
    path = extend_tip(image, known)
    assert np.linalg.norm(path[0] - wire[-1]) < 6  # reached the real end
    nearest = np.min(np.linalg.norm(path[:, None] - wire[None], axis=2), axis=1)
    assert np.median(nearest) < 1.0 and nearest.max() < 3.0
    assert np.allclose(path[-len(known):], known)  # the map's path is kept as it was


def test_extension_bridges_a_short_gap_and_stops_at_a_long_one():
    wire = _wire()
    short = np.concatenate([wire[:200], wire[212:]])  # a 12 px gap
    frame = _line_frame(wire[:200]) + _line_frame(wire[212:], seed=2) - _line_frame(np.zeros((2, 2)) - 50, seed=3)
    path = extend_tip(_image(frame), wire[:150][::-1])
    assert np.linalg.norm(path[0] - short[-1]) < 8
    long_gap = _line_frame(wire[:200]) + _line_frame(wire[280:], seed=2) - _line_frame(np.zeros((2, 2)) - 50, seed=3)
    stopped = extend_tip(_image(long_gap), wire[:150][::-1])
    assert np.linalg.norm(stopped[0] - wire[199]) < MAX_GAP_PX / 2  # trimmed back to the last supported step


def test_extension_stops_at_the_field_edge():
    wire = _wire()
    inside = np.ones((512, 512), bool)
    inside[:, 300:] = False
    path = extend_tip(_image(_line_frame(wire)), wire[:150][::-1], inside)
    assert 290 <= path[0][0] < 300


def test_extension_adds_nothing_where_there_is_no_line():
    wire = _wire()
    known = wire[:150][::-1]
    path = extend_tip(_image(_line_frame(np.zeros((2, 2)) - 50)), known)
    assert len(path) == len(known)


def test_settle_tip_moves_a_tip_that_stops_short_or_overshoots_to_where_the_line_ends():
    wire = _wire()  # points 1 px apart or so; tip = wire[-1]
    image = _image(_line_frame(wire))
    short = wire[:-6][::-1]  # tip about 6 px before the line's end
    settled = settle_tip(image, short)
    assert np.linalg.norm(settled[0] - wire[-1]) < 2.0 < np.linalg.norm(short[0] - wire[-1])  # the round cap: ~1 px
    beyond = np.vstack([wire[-1] + (wire[-1] - wire[-2]) / np.linalg.norm(wire[-1] - wire[-2]) * 7, wire[::-1]])
    settled = settle_tip(image, beyond)
    assert np.linalg.norm(settled[0] - wire[-1]) < 2.0 < np.linalg.norm(beyond[0] - wire[-1])


def test_settle_tip_leaves_a_path_over_no_line_alone():
    wire = _wire()
    path = wire[:150][::-1]
    assert np.array_equal(settle_tip(_image(_line_frame(np.zeros((2, 2)) - 50)), path), path)


def test_continuation_measures_the_line_past_a_tip_the_tracker_stopped_at_and_nothing_past_a_real_end():
    wire = np.stack([np.linspace(20, 420, 401), np.full(401, 250.0)], axis=1)  # straight, 1 px apart
    gap = _line_frame(wire[:200]) + _line_frame(wire[226:], seed=2) - _line_frame(np.zeros((2, 2)) - 50, seed=3)
    image = _image(gap)  # a 26 px gap: more than the tracker bridges, less than the continuation does
    stopped = extend_tip(image, wire[:150][::-1])
    assert np.linalg.norm(stopped[0] - wire[199]) < MAX_GAP_PX / 2
    assert continuation_px(image, stopped) > 150  # on past the gap to the line's end (~200 px)
    whole = _image(_line_frame(wire))
    assert continuation_px(whole, wire[::-1]) < 6  # the tip is where the line ends
