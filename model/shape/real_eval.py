"""Shape metrics on real X-ray frames whose wire is given as a mask (`splineformer evaluate --real DIR`).

Layout (the one of shared/data/real/, see its README.md): DIR/wire/NAME_image.png + NAME_mask.png (the wire as
white pixels: a 1-px polyline that may be dashed, or a label a few px thick) and DIR/nowire/*.png (real frames
without a wire; a prediction there should be called invalid).

Ground truth per wire frame: the mask's skeleton. Its two ends are the ends of the longest path through it,
bridging gaps up to 2 % of the frame width: skeleton components whose nearest end pixels lie within that
distance are joined by a straight edge (the shortest such edges that join them all, a minimum spanning tree over
the components, so no loop of bridges cuts a corner), then the longest shortest path of the pixel graph
(8-neighbours, steps of 1 or sqrt 2, plus the bridges) is found with two Dijkstra sweeps per connected group. The tip is the end
farther from the image border (the wire leaves the field of view at its far end).

Every length is in px of a 1024-wide frame (px x 1024 / width), so frames of every size compare. Per frame:
- tip: predicted tip to the true tip;
- curve_to_wire: mean distance of 200 points spread evenly along the predicted curve to the skeleton;
- wire_to_curve: mean distance of the skeleton pixels to the predicted curve (densified to 0.25 px);
- wire_covered: share of skeleton pixels within 10 px (of 1024) of the predicted curve;
- valid: the method's own verdict. An invalid prediction still counts in the geometric metrics.
Distances are exact Euclidean distances to the skeleton's pixel centres (the same numbers as a distance
transform of the inverted skeleton, also for curve points between pixel centres or outside the frame).

Coordinates follow the annotations' convention (model/shape/bspline.rasterize_curve): pixel (col, row) covers
[col, col + 1), so a skeleton pixel stands for the point (col + 0.5, row + 0.5).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

REFERENCE_WIDTH_PX = 1024.0  # every length is reported in px of a frame this wide
BRIDGE_FRACTION = 0.02  # gaps up to 2 % of the frame width are bridged
CURVE_SAMPLES = 200
COVERED_PX1024 = 10.0  # a skeleton pixel this close to the curve is covered
TIP_WITHIN_PX1024 = 20.0
MIN_WIRE_FRACTION = 0.02  # the U-Net's "valid": a wire at least this share of the frame width long
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


# ---------------------------------------------------------------- reading


def read_image(path: Path | str) -> np.ndarray:
    """An image file as it is stored (8 or 16 bit, 1 to 4 channels); OSError / ValueError naming the problem."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, not an image")
    data = np.fromfile(path, dtype=np.uint8)  # imdecode: also for non-ASCII paths, and silent on bad files
    if data.size == 0:
        raise ValueError(f"{path}: file is empty")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
    if image is None or image.size == 0:
        raise ValueError(f"{path}: not an image OpenCV can read (corrupt, truncated or another format)")
    return image


def mask_pixels(mask: np.ndarray) -> np.ndarray:
    """A wire mask (white on black, any depth and channels) -> (H, W) bool."""
    values = np.asarray(mask)
    if values.ndim == 3:
        values = values[..., :3].max(axis=2)
    if values.ndim != 2:
        raise ValueError(f"mask must be (H, W) or (H, W, C), got shape {mask.shape}")
    if np.issubdtype(values.dtype, np.integer):
        return values > np.iinfo(values.dtype).max // 2
    return values > 0.5 * float(values.max() or 1.0)


# ---------------------------------------------------------------- skeleton


def skeletonize(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> 1-px skeleton: cv2.ximgproc (opencv-contrib) when present, else scikit-image, else
    the numpy Zhang-Suen thinning below."""
    mask = np.asarray(mask, dtype=bool)
    if hasattr(cv2, "ximgproc"):
        thin = cv2.ximgproc.thinning(mask.astype(np.uint8) * 255, thinningType=cv2.ximgproc.THINNING_ZHANGSUEN)
        return thin > 0
    try:
        from skimage.morphology import skeletonize as skimage_skeletonize
    except ImportError:
        return zhang_suen(mask)
    return skimage_skeletonize(mask)


def zhang_suen(mask: np.ndarray) -> np.ndarray:
    """Zhang-Suen thinning (Comm. ACM 1984) of an (H, W) bool mask, vectorised over the image."""
    image = np.pad(np.asarray(mask, dtype=np.uint8), 1)
    while True:
        changed = False
        for step in (0, 1):
            p = image
            # Neighbours P2..P9, clockwise from north.
            n = [p[:-2, 1:-1], p[:-2, 2:], p[1:-1, 2:], p[2:, 2:], p[2:, 1:-1], p[2:, :-2], p[1:-1, :-2], p[:-2, :-2]]
            count = sum(x.astype(np.int32) for x in n)
            transitions = sum(((n[i] == 0) & (n[(i + 1) % 8] == 1)).astype(np.int32) for i in range(8))
            p2, p4, p6, p8 = n[0], n[2], n[4], n[6]
            if step == 0:
                cond = (p2 * p4 * p6 == 0) & (p4 * p6 * p8 == 0)
            else:
                cond = (p2 * p4 * p8 == 0) & (p2 * p6 * p8 == 0)
            remove = (p[1:-1, 1:-1] == 1) & (count >= 2) & (count <= 6) & (transitions == 1) & cond
            if remove.any():
                image = image.copy()
                image[1:-1, 1:-1][remove] = 0
                changed = True
        if not changed:
            return image[1:-1, 1:-1].astype(bool)


# ---------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class WireTruth:
    """A mask's ground truth, in the mask's pixels (x, y), pixel centres at index + 0.5."""

    width: int
    height: int
    skeleton_px: np.ndarray  # (N, 2) every skeleton pixel centre
    path_px: np.ndarray  # (K, 2) the longest path, tip first (bridged gaps are straight steps)
    bridges: int  # gaps bridged on the path

    @property
    def tip_px(self) -> np.ndarray:
        return self.path_px[0]

    @property
    def end_px(self) -> np.ndarray:
        return self.path_px[-1]

    @property
    def scale_to_1024(self) -> float:
        return REFERENCE_WIDTH_PX / self.width


_STEPS = ((0, 1), (1, 0), (1, 1), (1, -1))  # half of the 8-neighbourhood: every pair once


def _pixel_graph(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]):
    """Edges (i, j, length) between 8-neighbouring skeleton pixels, and each pixel's neighbour count."""
    index = np.full(shape, -1, dtype=np.int64)
    index[rows, cols] = np.arange(len(rows))
    src, dst, weight = [], [], []
    degree = np.zeros(len(rows), dtype=np.int64)
    for dr, dc in _STEPS:
        r, c = rows + dr, cols + dc
        inside = (r >= 0) & (r < shape[0]) & (c >= 0) & (c < shape[1])
        other = np.full(len(rows), -1, dtype=np.int64)
        other[inside] = index[r[inside], c[inside]]
        has = other >= 0
        src.append(np.nonzero(has)[0])
        dst.append(other[has])
        weight.append(np.full(int(has.sum()), np.hypot(dr, dc)))
        np.add.at(degree, np.nonzero(has)[0], 1)
        np.add.at(degree, other[has], 1)
    return np.concatenate(src), np.concatenate(dst), np.concatenate(weight), degree


def _graph(n: int, src: np.ndarray, dst: np.ndarray, weight: np.ndarray):
    return coo_matrix((weight, (src, dst)), shape=(n, n)).tocsr()


def _double_sweep(graph, start: int) -> tuple[int, int, float, np.ndarray]:
    """(end a, end b, length, predecessors from a): the longest shortest path of start's connected group."""
    first = dijkstra(graph, directed=False, indices=start)
    a = int(np.argmax(np.where(np.isfinite(first), first, -1.0)))
    second, predecessors = dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    reach = np.where(np.isfinite(second), second, -1.0)
    b = int(np.argmax(reach))
    return a, b, float(reach[b]), predecessors


def _walk(predecessors: np.ndarray, a: int, b: int) -> list[int]:
    path = [b]
    while path[-1] != a:
        path.append(int(predecessors[path[-1]]))
    return path[::-1]


def wire_truth(mask: np.ndarray, bridge_fraction: float = BRIDGE_FRACTION) -> WireTruth:
    """The ground truth of one wire mask ((H, W) bool or a white-on-black image); ValueError when it is empty."""
    wire = mask if np.asarray(mask).dtype == np.bool_ else mask_pixels(mask)
    height, width = wire.shape
    skeleton = skeletonize(wire)
    rows, cols = np.nonzero(skeleton)
    if len(rows) == 0:
        raise ValueError("mask has no wire pixels")
    points = np.column_stack([cols, rows]).astype(np.float64) + 0.5
    n = len(points)
    src, dst, weight, degree = _pixel_graph(rows, cols, skeleton.shape)
    pixel_graph = _graph(n, src, dst, weight)
    labels_count, labels = connected_components(pixel_graph, directed=False)

    # Bridge candidates: each component's end pixels (one neighbour or none) and the two ends of its own
    # longest path (a component's ends need not have a single neighbour, e.g. on a staircase).
    candidates = set(np.nonzero(degree <= 1)[0].tolist())
    if labels_count > 1:
        _, first_of = np.unique(labels, return_index=True)
        for start in first_of:
            a, b, _, _ = _double_sweep(pixel_graph, int(start))
            candidates.update((a, b))
    gap = bridge_fraction * width
    bridge_src, bridge_dst, bridge_w = [], [], []
    if labels_count > 1 and gap > 0:
        ends = np.array(sorted(candidates), dtype=np.int64)
        tree = cKDTree(points[ends])
        best: dict[tuple[int, int], tuple[float, int, int]] = {}
        for i, j in tree.query_pairs(r=gap):
            p, q = int(ends[i]), int(ends[j])
            la, lb = int(labels[p]), int(labels[q])
            if la == lb:
                continue
            key = (min(la, lb), max(la, lb))
            d = float(np.linalg.norm(points[p] - points[q]))
            if key not in best or d < best[key][0]:
                best[key] = (d, p, q)
        # Only the bridges of a minimum spanning tree over the components: the same components end up joined,
        # but no loop of bridges offers a shortcut past a stretch of wire (on a tree the double sweep is exact).
        if best:
            keys = list(best)
            pair_graph = coo_matrix(([best[k][0] for k in keys], ([k[0] for k in keys], [k[1] for k in keys])),
                                    shape=(labels_count, labels_count))
            tree_edges = minimum_spanning_tree(pair_graph).tocoo()
            for la, lb in zip(tree_edges.row.tolist(), tree_edges.col.tolist(), strict=True):
                d, p, q = best[(min(la, lb), max(la, lb))]
                bridge_src.append(p)
                bridge_dst.append(q)
                bridge_w.append(d)
    all_src = np.concatenate([src, np.asarray(bridge_src, dtype=np.int64)])
    all_dst = np.concatenate([dst, np.asarray(bridge_dst, dtype=np.int64)])
    all_w = np.concatenate([weight, np.asarray(bridge_w, dtype=np.float64)])
    graph = _graph(n, all_src, all_dst, all_w)
    groups, group_of = connected_components(graph, directed=False)

    # Longest path over the bridged groups; a group's total edge length bounds its longest path, so the
    # groups are tried largest first and the search stops once no other group can beat the best.
    total = np.zeros(groups)
    np.add.at(total, group_of[all_src], all_w)
    best_path, best_length = [0], -1.0
    for group in np.argsort(-total):
        if total[group] <= best_length:
            break
        start = int(np.nonzero(group_of == group)[0][0])
        a, b, length, predecessors = _double_sweep(graph, start)
        if length > best_length:
            best_path, best_length = _walk(predecessors, a, b), length
    bridged = {(p, q) for p, q in zip(bridge_src, bridge_dst, strict=True)}
    bridges = sum((p, q) in bridged or (q, p) in bridged for p, q in zip(best_path[:-1], best_path[1:], strict=False))
    path = points[best_path]
    if _border_distance(path[0], width, height) < _border_distance(path[-1], width, height):
        path = path[::-1].copy()
    return WireTruth(width=width, height=height, skeleton_px=points, path_px=path, bridges=int(bridges))


def _border_distance(point: np.ndarray, width: int, height: int) -> float:
    x, y = float(point[0]), float(point[1])
    return min(x, y, width - x, height - y)


# ---------------------------------------------------------------- per-frame metrics


def resample_polyline(points_px: np.ndarray, num: int = CURVE_SAMPLES) -> np.ndarray:
    """(K, 2) -> (num, 2) points evenly spaced along the polyline's arc length (ends kept)."""
    points = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        raise ValueError("polyline is empty")
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    if arc[-1] <= 0:
        return np.repeat(points[:1], num, axis=0)
    where = np.linspace(0.0, arc[-1], num)
    return np.column_stack([np.interp(where, arc, points[:, 0]), np.interp(where, arc, points[:, 1])])


def _densify(points: np.ndarray, spacing_px: float = 0.25) -> np.ndarray:
    from model.shape.metrics import densify

    return densify(points, spacing_px)


@dataclass(frozen=True)
class FramePrediction:
    """What a method drew on one frame, in the frame's pixels."""

    curve_px: np.ndarray  # (M, 2) tip first
    tip_px: np.ndarray  # (2,)
    valid: bool
    reason: str = ""


@dataclass(frozen=True)
class FrameScore:
    name: str
    tip_px1024: float
    curve_to_wire_px1024: float
    wire_to_curve_px1024: float
    wire_covered: float
    valid: bool
    reason: str


def finite_curve(curve_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """The curve's finite points; the frame centre when it has none (an empty prediction counts as drawn there)."""
    curve = np.asarray(curve_px, dtype=np.float64).reshape(-1, 2)
    curve = curve[np.all(np.isfinite(curve), axis=1)]
    return curve if len(curve) else np.array([[width / 2.0, height / 2.0]])


def score_frame(name: str, truth: WireTruth, prediction: FramePrediction) -> FrameScore:
    """One frame's metrics, lengths in px of a 1024-wide frame."""
    scale = truth.scale_to_1024
    curve = finite_curve(prediction.curve_px, truth.width, truth.height)
    tip = np.asarray(prediction.tip_px, dtype=np.float64)
    if not np.all(np.isfinite(tip)):
        tip = curve[0]
    samples = resample_polyline(curve, CURVE_SAMPLES)
    to_wire, _ = cKDTree(truth.skeleton_px).query(samples)
    to_curve, _ = cKDTree(_densify(curve)).query(truth.skeleton_px)
    return FrameScore(
        name=name,
        tip_px1024=float(np.linalg.norm(tip - truth.tip_px) * scale),
        curve_to_wire_px1024=float(to_wire.mean() * scale),
        wire_to_curve_px1024=float(to_curve.mean() * scale),
        wire_covered=float(np.mean(to_curve * scale <= COVERED_PX1024)),
        valid=bool(prediction.valid),
        reason=prediction.reason,
    )


def summarize_real(scores: list[FrameScore], nowire: list[tuple[str, FramePrediction]]) -> dict:
    """The `evaluate --real --json` object of one method (its "real" key)."""
    result: dict = {"frames": len(scores), "nowire_frames": len(nowire)}
    if scores:
        tip = np.array([s.tip_px1024 for s in scores])
        result.update({
            "tip_px1024": {"median": float(np.median(tip)), "mean": float(tip.mean()),
                           "p95": float(np.percentile(tip, 95))},
            "tip_within_20px1024": float(np.mean(tip <= TIP_WITHIN_PX1024)),
            "curve_to_wire_px1024": {"median": float(np.median([s.curve_to_wire_px1024 for s in scores]))},
            "wire_to_curve_px1024": {"median": float(np.median([s.wire_to_curve_px1024 for s in scores]))},
            "wire_covered": {"median": float(np.median([s.wire_covered for s in scores]))},
            "valid_on_wire": float(np.mean([s.valid for s in scores])),
        })
    else:
        result.update({"tip_px1024": None, "tip_within_20px1024": None, "curve_to_wire_px1024": None,
                       "wire_to_curve_px1024": None, "wire_covered": None, "valid_on_wire": None})
    result["nowire_flagged_invalid"] = float(np.mean([not p.valid for _, p in nowire])) if nowire else None
    per_frame = [{"name": s.name, "wire": True, "tip": round(s.tip_px1024, 2), "covered": round(s.wire_covered, 4),
                  "curve_to_wire": round(s.curve_to_wire_px1024, 2), "wire_to_curve": round(s.wire_to_curve_px1024, 2),
                  "valid": s.valid, "reason": s.reason} for s in scores]
    per_frame += [{"name": name, "wire": False, "tip": None, "covered": None, "valid": bool(p.valid),
                   "reason": p.reason} for name, p in nowire]
    result["per_frame"] = per_frame
    return result


# ---------------------------------------------------------------- a folder of real frames


@dataclass(frozen=True)
class WireFrame:
    name: str
    image: np.ndarray
    truth: WireTruth


@dataclass(frozen=True)
class RealSet:
    folder: Path
    wire: list[WireFrame]
    nowire: list[tuple[str, np.ndarray]]
    skipped: list[str]  # "NAME: why" for every frame left out


def load_real_set(folder: Path | str, warn: Callable[[str], None] | None = None) -> RealSet:
    """Read DIR/wire/ and DIR/nowire/; a frame that cannot be used is reported through `warn` and skipped.

    FileNotFoundError when DIR is missing or has neither wire/ nor nowire/, ValueError when no frame is left."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"real-frame folder {folder} not found")
    wire_dir, nowire_dir = folder / "wire", folder / "nowire"
    if not wire_dir.is_dir() and not nowire_dir.is_dir():
        raise FileNotFoundError(f"real-frame folder {folder} has neither wire/ nor nowire/ (see shared/data/real/README.md)")
    skipped: list[str] = []

    def skip(message: str) -> None:
        skipped.append(message)
        if warn is not None:
            warn(message)

    wire: list[WireFrame] = []
    if wire_dir.is_dir():
        masks = {p.name[: -len("_mask" + p.suffix)]: p for p in wire_dir.iterdir()
                 if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.endswith("_mask")}
        images = {p.name[: -len("_image" + p.suffix)]: p for p in wire_dir.iterdir()
                  if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.endswith("_image")}
        for name in sorted(set(images) - set(masks)):
            skip(f"{images[name]}: image without a mask ({name}_mask.png), skipped")
        for name in sorted(masks):
            if name not in images:
                skip(f"{masks[name]}: mask without an image ({name}_image.png), skipped")
                continue
            try:
                image = read_image(images[name])
                mask = read_image(masks[name])
                if mask.shape[:2] != image.shape[:2]:
                    raise ValueError(f"{masks[name]}: mask is {mask.shape[1]}x{mask.shape[0]}, image "
                                     f"{image.shape[1]}x{image.shape[0]}")
                truth = wire_truth(mask_pixels(mask))
            except (OSError, ValueError) as error:
                skip(f"{name}: {error}; skipped")
                continue
            wire.append(WireFrame(name, image, truth))
    nowire: list[tuple[str, np.ndarray]] = []
    if nowire_dir.is_dir():
        for path in sorted(p for p in nowire_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            try:
                nowire.append((path.stem, read_image(path)))
            except (OSError, ValueError) as error:
                skip(f"{error}; skipped")
    if not wire and not nowire:
        raise ValueError(f"real-frame folder {folder}: no usable frame in wire/ or nowire/")
    return RealSet(folder, wire, nowire, skipped)


Predict = Callable[[np.ndarray], FramePrediction]


def evaluate_real(real: RealSet, predict: Predict, warn: Callable[[str], None] | None = None) -> dict:
    """Run `predict` on every frame of the set and summarise (summarize_real). A frame the method refuses
    (ValueError, e.g. a constant image) is reported through `warn` and left out."""
    scores: list[FrameScore] = []
    nowire: list[tuple[str, FramePrediction]] = []
    refused: list[str] = []
    for frame in real.wire:
        try:
            scores.append(score_frame(frame.name, frame.truth, predict(frame.image)))
        except ValueError as error:
            refused.append(f"{frame.name}: {error}")
    for name, image in real.nowire:
        try:
            nowire.append((name, predict(image)))
        except ValueError as error:
            refused.append(f"{name}: {error}")
    for message in refused:
        if warn is not None:
            warn(f"{message}; left out")
    result = summarize_real(scores, nowire)
    if refused:
        result["refused_frames"] = refused
    return result


# ---------------------------------------------------------------- the methods


def shape_predict(predictor) -> Predict:
    """A model.shape.predictor.ShapePredictor as a Predict function."""

    def predict(image: np.ndarray) -> FramePrediction:
        p = predictor.predict(image, attention=False)
        return FramePrediction(p.curve_px, p.tip_px, bool(p.valid), p.reason)

    return predict


def unet_predict(unet) -> Predict:
    """The U-Net baseline (model/shape/unet.py) on a frame of any size: the predictor's preprocessing, the
    mask's longest skeleton path as the curve (tip = end farther from the border, as in the sim evaluation).
    The U-Net has no notion of validity: valid means a wire at least 2 % of the frame width long was found."""
    import torch

    from model.shape.predictor import to_gray_unit
    from model.shape.unet import mask_to_polyline

    unet = unet.eval()
    size = unet.config.image_size_px

    def predict(image: np.ndarray) -> FramePrediction:
        gray = to_gray_unit(image)
        height, width = gray.shape
        if gray.shape != (size, size):
            shrink = height > size or width > size
            gray = cv2.resize(gray, (size, size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        with torch.inference_mode():
            logits = unet(torch.from_numpy((gray - 0.5) / 0.5)[None, None].float())
            prob = torch.sigmoid(logits)[0].float().cpu().numpy()
        line = mask_to_polyline(prob, unet.config.threshold, unet.config.min_fragment_px).polyline_px
        if len(line) == 0:
            centre = np.array([[width / 2.0, height / 2.0]])
            return FramePrediction(centre, centre[0], False, "U-Net found no wire")
        curve = line * np.array([width / size, height / size])
        length = float(np.linalg.norm(np.diff(curve, axis=0), axis=1).sum())
        if length < MIN_WIRE_FRACTION * width:
            return FramePrediction(curve, curve[0], False, "U-Net found no wire of at least 2% of the frame width")
        return FramePrediction(curve, curve[0], True, "")

    return predict
