"""Read and write CVAT "for images 1.1" XML with one guidewire polyline per image (docs/design.md).

An <image> without a polyline of the label means "no guidewire in this frame": `read_cvat` skips such images
unless asked for them (`include_empty=True`: an Annotation with `points_px` of shape (0, 2)), and `write_cvat`
writes an Annotation without points as an <image> without a polyline.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TIP_CONVENTIONS = ("first", "last", "auto")


@dataclass(frozen=True)
class Annotation:
    name: str  # image path relative to the image folder, as written in the XML
    width: int
    height: int
    points_px: np.ndarray  # (K, 2) float64 (x, y) pixels, tip first; (0, 2): no guidewire in the frame
    task: str | None = None  # CVAT task name, e.g. "0-bca-straight-4-1" (video + camera)

    @property
    def has_wire(self) -> bool:
        return len(self.points_px) > 0


def _parse_points(text: str, where: str) -> np.ndarray:
    try:
        pairs = [pair.split(",") for pair in text.strip().split(";") if pair.strip()]
        points = np.array([[float(x), float(y)] for x, y in pairs], dtype=np.float64)
    except ValueError as error:
        raise ValueError(f"{where}: malformed points attribute ({error})") from error
    if points.ndim != 2 or points.shape[0] == 0:
        raise ValueError(f"{where}: empty points attribute")
    return points


def _orient_auto(points: np.ndarray, width: int, height: int) -> np.ndarray:
    """Guess the tip: the wire leaves the field of view at its far end, so the end nearer the border is not the tip."""

    def border_distance(p: np.ndarray) -> float:
        return float(min(p[0], p[1], width - p[0], height - p[1]))

    return points[::-1].copy() if border_distance(points[0]) < border_distance(points[-1]) else points


def read_cvat(
    path: str | Path, *, label: str = "guidewire", tip: str = "first", include_empty: bool = False
) -> list[Annotation]:
    """Every <image> holding a polyline with `label`; images without one are skipped, or with `include_empty`
    returned as frames without a wire (`points_px` of shape (0, 2)), in document order either way.

    `tip`: "first" (real Guide3D exports: first point is the tip), "last", or "auto" (the end farther from the
    image border is the tip).
    """
    if tip not in TIP_CONVENTIONS:
        raise ValueError(f"tip convention must be one of {TIP_CONVENTIONS}, got {tip!r}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"annotation file not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as error:
        raise ValueError(f"{path}: not valid XML ({error})") from error
    if root.tag != "annotations":
        raise ValueError(f"{path}: root element is <{root.tag}>, expected <annotations> (CVAT for images 1.1)")
    task_names = {t.findtext("id"): t.findtext("name") for t in root.iter("task")}
    annotations = []
    for image in root.iter("image"):
        name = image.get("name")
        where = f"{path}: image {name!r}"
        if name is None:
            raise ValueError(f"{path}: an <image> element has no name attribute")
        try:
            width, height = int(image.get("width", "")), int(image.get("height", ""))
        except ValueError as error:
            raise ValueError(f"{where}: missing or non-integer width/height") from error
        polylines = [p for p in image.iter("polyline") if p.get("label") == label]
        if not polylines and not include_empty:
            continue
        if len(polylines) > 1:
            raise ValueError(f"{where}: {len(polylines)} polylines labelled {label!r}, expected one")
        if polylines:
            points = _parse_points(polylines[0].get("points", ""), where)
        else:
            points = np.zeros((0, 2), dtype=np.float64)
        if tip == "last":
            points = points[::-1].copy()
        elif tip == "auto" and len(points):
            points = _orient_auto(points, width, height)
        task = image.get("task") or task_names.get(image.get("task_id"))
        annotations.append(Annotation(name=name, width=width, height=height, points_px=points, task=task))
    return annotations


def write_cvat(path: str | Path, annotations: list[Annotation], *, label: str = "guidewire") -> None:
    """Write CVAT for images 1.1 (tip first), with one <task> per distinct Annotation.task in <meta>; an
    annotation without points becomes an <image> without a polyline (no wire in that frame)."""
    path = Path(path)
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    meta = ET.SubElement(root, "meta")
    project = ET.SubElement(meta, "project")
    tasks_el = ET.SubElement(project, "tasks")
    task_ids: dict[str, str] = {}
    for annotation in annotations:
        if annotation.task is not None and annotation.task not in task_ids:
            task_ids[annotation.task] = str(len(task_ids) + 1)
            task_el = ET.SubElement(tasks_el, "task")
            ET.SubElement(task_el, "id").text = task_ids[annotation.task]
            ET.SubElement(task_el, "name").text = annotation.task
    labels = ET.SubElement(project, "labels")
    label_el = ET.SubElement(labels, "label")
    ET.SubElement(label_el, "name").text = label
    ET.SubElement(label_el, "type").text = "polyline"
    for index, annotation in enumerate(annotations):
        attributes = {
            "id": str(index),
            "name": annotation.name,
            "width": str(int(annotation.width)),
            "height": str(int(annotation.height)),
        }
        if annotation.task is not None:
            attributes["task_id"] = task_ids[annotation.task]
        image = ET.SubElement(root, "image", attributes)
        points_px = np.asarray(annotation.points_px, dtype=np.float64).reshape(-1, 2)
        if not len(points_px):
            continue
        points = ";".join(f"{x:.2f},{y:.2f}" for x, y in points_px)
        ET.SubElement(image, "polyline", {"label": label, "source": "manual", "occluded": "0", "points": points, "z_order": "0"})
    ET.indent(root, space="  ")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    tmp.replace(path)
