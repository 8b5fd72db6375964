"""Which of a wire-map model's lines is the wire: does the map hold a path on the true wire, and does the tracer
choose it? On an annotated dataset (CVAT XML + images: a simulated set made with `splineformer simulate`).

    python -m benchmarks.trace_choice real_val2 --checkpoint WORK/wire3/last.safetensors --json

A candidate path (model/shape/wire_trace.py: the map's paths the wire is chosen from) is "on the wire" when its
median distance to the true wire is within ON_WIRE_PX of a 1024-wide frame. Reported over the frames with a
wire: how many hold a candidate on the wire (`map_holds_wire`), how many the tracer chose one of those in
(`chosen_on_wire`), and how far down its ranking the first candidate on the wire stood (`rank_of_wire`, 0 =
chosen). Only for models whose curve comes from the map (`curve_source: "wire_map"`, the real preset).
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np

from benchmarks.dataset_cli import dataset_main
from benchmarks.validity_on_dataset import median_distance_px

ON_WIRE_PX = 10.0  # of a 1024-wide frame


def wire_rank(candidates_px: list[np.ndarray], truth_px: np.ndarray, on_wire_px: float) -> int | None:
    """Index of the first candidate (rank order) within `on_wire_px` of the true wire, None when none is."""
    for index, path in enumerate(candidates_px):
        if median_distance_px(path, truth_px) <= on_wire_px:
            return index
    return None


def run(data: Path, checkpoint: str | None, limit: int | None) -> dict:
    import torch

    from common.formats.cvat import read_cvat
    from model.shape.predictor import ShapePredictor
    from model.shape.real_eval import read_image

    torch.set_num_threads(1)
    predictor = ShapePredictor.load(checkpoint)
    source = getattr(predictor.config, "curve_source", "decoder")
    if source != "wire_map":
        raise ValueError(f"{predictor.checkpoint_path}: its curve does not come from a wire map (curve_source "
                         f"{source!r}); nothing to choose from")
    annotations = [a for a in read_cvat(data / "annotations.xml") if len(a.points_px) >= 2]
    if limit:
        annotations = annotations[::max(1, len(annotations) // limit)][:limit]
    counts, ranks = collections.Counter(), collections.Counter()
    for annotation in annotations:
        image = read_image(data / annotation.name)
        prediction = predictor.predict(image, attention=False)
        counts["frames"] += 1
        trace = prediction.trace
        if trace is None:
            counts["no_trace"] += 1
            continue
        to_input = image.shape[1] / predictor.image_size_px
        candidates = [path * to_input for path in trace.candidates_px]
        on_wire_px = ON_WIRE_PX * image.shape[1] / 1024.0
        rank = wire_rank(candidates, annotation.points_px, on_wire_px)
        if rank is None:
            continue
        counts["map_holds_wire"] += 1
        counts["chosen_on_wire"] += median_distance_px(candidates[trace.chosen], annotation.points_px) <= on_wire_px
        ranks[str(rank) if rank < 3 else "3+"] += 1
    return {"data": str(data), "checkpoint": str(predictor.checkpoint_path), "wire_frames": counts["frames"],
            "no_trace": counts["no_trace"], "map_holds_wire": counts["map_holds_wire"],
            "chosen_on_wire": counts["chosen_on_wire"], "rank_of_wire": dict(sorted(ranks.items()))}


def main(argv: list[str] | None = None) -> int:
    return dataset_main(run, __doc__, "shape checkpoint with curve_source wire_map", argv)


if __name__ == "__main__":
    raise SystemExit(main())
