"""Ground truth of a real X-ray frame whose wire is given as a mask (model/shape/real_eval.py scores against it).

Ground truth per wire frame: the mask's skeleton. Its two ends are the ends of the longest path through it,
bridging gaps up to 2 % of the frame width: skeleton components whose nearest end pixels lie within that
distance are joined by a straight edge (the shortest such edges that join them all, a minimum spanning tree over
the components, so no loop of bridges cuts a corner), then the longest shortest path of the pixel graph
(8-neighbours, steps of 1 or sqrt 2, plus the bridges) is found with two Dijkstra sweeps per connected group. The tip is the end
farther from the image border (the wire leaves the field of view at its far end).

Coordinates follow the annotations' convention (model/shape/bspline.rasterize_curve): pixel (col, row) covers
[col, col + 1), so a skeleton pixel stands for the point (col + 0.5, row + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

REFERENCE_WIDTH_PX = 1024.0  # every length is reported in px of a frame this wide
BRIDGE_FRACTION = 0.02  # gaps up to 2 % of the frame width are bridged


# ---------------------------------------------------------------- the mask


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


@dataclass(frozen=True)
class _Bridged:
    """A mask's skeleton as a graph whose gaps up to the bridge distance are joined."""

    points: np.ndarray  # (N, 2) skeleton pixel centres
    graph: object  # (N, N) scipy CSR: pixel steps and bridges
    group_of: np.ndarray  # (N,) bridged group of each pixel
    total: np.ndarray  # (groups,) total edge length of each group
    bridged: set  # {(p, q)} the bridges


def _bridged(mask: np.ndarray, bridge_fraction: float) -> _Bridged:
    wire = mask if np.asarray(mask).dtype == np.bool_ else mask_pixels(mask)
    width = wire.shape[1]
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
    total = np.zeros(groups)
    np.add.at(total, group_of[all_src], all_w)
    return _Bridged(points, graph, group_of, total, set(zip(bridge_src, bridge_dst, strict=True)))


def _group_path(bridged: _Bridged, group: int) -> tuple[list[int], float]:
    start = int(np.nonzero(bridged.group_of == group)[0][0])
    a, b, length, predecessors = _double_sweep(bridged.graph, start)
    return _walk(predecessors, a, b), length


def wire_truth(mask: np.ndarray, bridge_fraction: float = BRIDGE_FRACTION) -> WireTruth:
    """The ground truth of one wire mask ((H, W) bool or a white-on-black image); ValueError when it is empty."""
    height, width = np.asarray(mask).shape[:2]
    bridged = _bridged(mask, bridge_fraction)
    # Longest path over the bridged groups; a group's total edge length bounds its longest path, so the
    # groups are tried largest first and the search stops once no other group can beat the best.
    best_path, best_length = [0], -1.0
    for group in np.argsort(-bridged.total):
        if bridged.total[group] <= best_length:
            break
        path_index, length = _group_path(bridged, int(group))
        if length > best_length:
            best_path, best_length = path_index, length
    bridges = sum((p, q) in bridged.bridged or (q, p) in bridged.bridged
                  for p, q in zip(best_path[:-1], best_path[1:], strict=False))
    path = far_end_first(bridged.points[best_path], width, height)
    return WireTruth(width=width, height=height, skeleton_px=bridged.points, path_px=path, bridges=int(bridges))


def group_paths(mask: np.ndarray, bridge_fraction: float = BRIDGE_FRACTION, min_length_px: float = 0.0
                ) -> list[np.ndarray]:
    """The longest path (K, 2) of every bridged group of the mask's skeleton at least `min_length_px` long,
    longest first, each in the order found (not oriented); [] for an empty mask. The candidates a tracer
    chooses among; wire_truth takes the first."""
    try:
        bridged = _bridged(mask, bridge_fraction)
    except ValueError:
        return []
    found = []
    for group in np.argsort(-bridged.total):
        if bridged.total[group] < min_length_px:
            break
        path_index, length = _group_path(bridged, int(group))
        if length >= min_length_px:
            found.append((length, bridged.points[path_index]))
    found.sort(key=lambda item: -item[0])
    return [path for _, path in found]


def far_end_first(path: np.ndarray, width: int, height: int) -> np.ndarray:
    """The path (K, 2) with the end farther from the frame's border first: the tip (the wire enters at the border)."""
    if _border_distance(path[0], width, height) < _border_distance(path[-1], width, height):
        return path[::-1].copy()
    return path


def _border_distance(point: np.ndarray, width: int, height: int) -> float:
    x, y = float(point[0]), float(point[1])
    return min(x, y, width - x, height - y)
