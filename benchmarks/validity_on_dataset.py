"""How honest a shape model's `valid` is on an annotated dataset: of its good predictions how many it calls valid,
of its wrong ones how many it still calls valid, and how many frames without a wire it calls invalid.

    python -m benchmarks.validity_on_dataset DATA [--checkpoint CKPT] [--limit N] [--json]

DATA is a `splineformer simulate` folder (CVAT annotations; images without a polyline are frames without a
wire), e.g. `--realism default` validation anatomies that never served for training. Lengths are in px of a
1024-wide frame. A prediction is "good" with its tip within GOOD_TIP_PX and its curve's median distance to the
true wire within GOOD_CURVE_PX, "wrong" when its curve's median distance exceeds WRONG_CURVE_PX.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np

from benchmarks.dataset_cli import dataset_main
from common.polyline import arc_lengths, resample_even

GOOD_TIP_PX = 20.0
GOOD_CURVE_PX = 5.0
WRONG_CURVE_PX = 20.0


def median_distance_px(points_px: np.ndarray, truth_px: np.ndarray) -> float:
    """Median distance of (K, 2) points to the (N, 2) true wire polyline (sampled about 1 px apart)."""
    dense = resample_even(truth_px, int(np.ceil(arc_lengths(truth_px)[-1])) + 2)
    return float(np.median(np.min(np.linalg.norm(np.asarray(points_px)[:, None] - dense[None], axis=2), axis=1)))


def score(curve_px: np.ndarray, tip_px: np.ndarray, truth_px: np.ndarray) -> tuple[float, float]:
    """(tip error, median distance of the curve to the true wire), in the frame's px."""
    return float(np.linalg.norm(np.asarray(tip_px) - truth_px[0])), median_distance_px(curve_px, truth_px)


def run(data: Path, checkpoint: str | None, limit: int | None) -> dict:
    import torch

    from common.formats.cvat import read_cvat
    from model.shape.predictor import ShapePredictor
    from model.shape.real_eval import read_image

    torch.set_num_threads(1)
    predictor = ShapePredictor.load(checkpoint)
    annotations = read_cvat(data / "annotations.xml", include_empty=True)
    if limit:
        annotations = annotations[::max(1, len(annotations) // limit)][:limit]
    counts = collections.Counter()
    reasons = collections.Counter()
    tips, curves = [], []
    for annotation in annotations:
        image = read_image(data / annotation.name)
        prediction = predictor.predict(image, attention=False)
        to_1024 = 1024.0 / image.shape[1]
        if len(annotation.points_px) < 2:
            counts["nowire"] += 1
            counts["nowire_invalid"] += not prediction.valid
            continue
        tip, curve = (v * to_1024 for v in score(prediction.curve_px, prediction.tip_px, annotation.points_px))
        tips.append(tip)
        curves.append(curve)
        kind = "good" if tip <= GOOD_TIP_PX and curve <= GOOD_CURVE_PX else "wrong" if curve > WRONG_CURVE_PX else "between"
        counts[kind] += 1
        counts[f"{kind}_valid"] += prediction.valid
        if not prediction.valid:
            reasons[prediction.reason.split(" (")[0]] += 1

    def share(part: str, whole: str) -> float | None:
        return counts[part] / counts[whole] if counts[whole] else None

    return {
        "data": str(data), "checkpoint": str(predictor.checkpoint_path),
        "wire_frames": len(tips), "nowire_frames": counts["nowire"],
        "tip_px1024_median": float(np.median(tips)) if tips else None,
        "curve_px1024_median": float(np.median(curves)) if curves else None,
        "good": counts["good"], "good_called_valid": share("good_valid", "good"),
        "wrong": counts["wrong"], "wrong_called_valid": share("wrong_valid", "wrong"),
        "between": counts["between"], "between_called_valid": share("between_valid", "between"),
        "nowire_called_invalid": share("nowire_invalid", "nowire"),
        "invalid_reasons": dict(reasons.most_common()),
    }


def main(argv: list[str] | None = None) -> int:
    return dataset_main(run, __doc__, "shape checkpoint (default: the shipped one)", argv)


if __name__ == "__main__":
    raise SystemExit(main())
