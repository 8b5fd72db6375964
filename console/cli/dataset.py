"""`splineformer dataset stats`."""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    dataset = subparsers.add_parser("dataset", help="inspect annotation files")
    dataset_sub = dataset.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    dataset_sub.required = True
    stats = dataset_sub.add_parser("stats", help="frames, tasks, spline fit error and failures of a CVAT file")
    stats.add_argument("annotations", help="CVAT for images 1.1 XML file (or a dataset folder holding annotations.xml)")
    stats.add_argument("--label", default="guidewire", help="polyline label to read")
    stats.add_argument("--tip", choices=("first", "last", "auto"), default="first", help="which end is the tip")
    stats.add_argument("--max-control-points", type=int, default=23)
    stats.add_argument("--json", action="store_true", help="print one JSON object")
    stats.set_defaults(handler=_stats)


def _stats(args: argparse.Namespace) -> int:
    from pathlib import Path

    from model.shape.dataset import ANNOTATION_FILE
    from model.shape.dataset_stats import compute_stats, format_stats

    path = Path(args.annotations)
    if path.is_dir():
        path = path / ANNOTATION_FILE
    stats = compute_stats(
        path, label=args.label, tip=args.tip, max_control_points=args.max_control_points, progress=not args.json
    )
    print(json.dumps(stats.to_json(), indent=2) if args.json else format_stats(stats))
    return 0
