"""Cone-beam projection for the simulated bi-planar fluoroscope.

Patient frame (mm): +x patient left, +y posterior, +z head (hardware/sim/anatomy/vessels.py).

A view is a point source and a flat square detector. The beam axis goes from the source through the
isocentre to the detector centre; the source sits `source_to_isocentre_mm` (750) from the isocentre and
`source_to_detector_mm` (1100) from the detector, so objects at the isocentre are magnified 1100/750 = 1.47x.
`detector_fov_mm` (220) is the side of the square field on the detector; at the isocentre the field is
220 * 750 / 1100 = 150 mm wide.

Views (names as used everywhere else):
- "ap": C-arm at 0 degrees, tube under the table: the beam goes posterior -> anterior (-y). The image is
  shown in the usual frontal orientation: patient left on the image right (+u = +x), head up (+v = -z).
- "lat": tube on the patient's right, detector on the left: the beam goes right -> left (+x).
  Image +u = -y (anterior on the image right), head up (+v = -z).

Pixel coordinates are continuous with the CVAT convention: pixel (col i, row j) covers [i, i+1) x [j, j+1),
its centre is (i + 0.5, j + 0.5), and the image spans [0, W] x [0, H]; x grows to the right, y downwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.polyline import cut_polyline_to_image  # noqa: F401 - here for its users in hardware.sim
from hardware.sim.anatomy.vessels import VesselTree

VIEW_NAMES = ("ap", "lat")

# name -> (beam axis, image +u axis, image +v axis), unit vectors in the patient frame.
_VIEW_AXES = {
    "ap": ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
    "lat": ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),
}


@dataclass(frozen=True)
class ViewGeometry:
    """One cone-beam view: a point source, a square flat detector of `size_px` x `size_px` pixels."""

    name: str
    isocentre_mm: tuple[float, float, float]
    beam_axis: tuple[float, float, float]  # unit vector, source -> detector
    u_axis: tuple[float, float, float]  # unit vector along image +x (columns)
    v_axis: tuple[float, float, float]  # unit vector along image +y (rows, downwards)
    size_px: int = 256
    source_to_isocentre_mm: float = 750.0
    source_to_detector_mm: float = 1100.0
    detector_fov_mm: float = 220.0  # side of the square field at the detector plane

    def __post_init__(self) -> None:
        if not 16 <= int(self.size_px) <= 4096:
            raise ValueError(f"view {self.name!r}: size_px must be in [16, 4096], got {self.size_px}")
        if not 0 < self.source_to_isocentre_mm < self.source_to_detector_mm:
            raise ValueError(
                f"view {self.name!r}: need 0 < source_to_isocentre_mm ({self.source_to_isocentre_mm}) "
                f"< source_to_detector_mm ({self.source_to_detector_mm})"
            )
        if self.detector_fov_mm <= 0:
            raise ValueError(f"view {self.name!r}: detector_fov_mm must be > 0, got {self.detector_fov_mm}")
        axes = np.array([self.beam_axis, self.u_axis, self.v_axis], dtype=np.float64)  # (3, 3)
        if not np.allclose(axes @ axes.T, np.eye(3), atol=1e-6):
            raise ValueError(f"view {self.name!r}: beam, u and v axes must be orthonormal")

    # --- derived quantities -------------------------------------------------------------------------
    @property
    def source_mm(self) -> np.ndarray:  # (3,)
        return np.asarray(self.isocentre_mm, float) - self.source_to_isocentre_mm * np.asarray(self.beam_axis)

    @property
    def detector_pixel_mm(self) -> float:
        """Pixel pitch on the detector plane."""
        return self.detector_fov_mm / self.size_px

    @property
    def magnification(self) -> float:
        """Magnification of an object at the isocentre."""
        return self.source_to_detector_mm / self.source_to_isocentre_mm

    @property
    def pixel_mm_at_isocentre(self) -> float:
        return self.detector_pixel_mm / self.magnification

    @property
    def fov_mm_at_isocentre(self) -> float:
        return self.detector_fov_mm / self.magnification

    def with_size(self, size_px: int) -> ViewGeometry:
        return ViewGeometry(
            self.name, self.isocentre_mm, self.beam_axis, self.u_axis, self.v_axis, int(size_px),
            self.source_to_isocentre_mm, self.source_to_detector_mm, self.detector_fov_mm,
        )

    # --- projection ---------------------------------------------------------------------------------
    def depth_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) distance from the source along the beam axis."""
        rel = np.asarray(points_mm, float).reshape(-1, 3) - self.source_mm
        return rel @ np.asarray(self.beam_axis)

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """Exact pinhole projection: (N, 3) mm in the patient frame -> (N, 2) pixel (x, y).

        Points at or behind the source plane give NaN."""
        points = np.asarray(points_mm, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"view {self.name!r}: points_mm must have shape (N, 3), got {points.shape}")
        rel = points - self.source_mm  # (N, 3)
        frame = np.array([self.u_axis, self.v_axis, self.beam_axis])  # (3, 3)
        local = rel @ frame.T  # (N, 3): u, v, depth
        depth = local[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(depth > 1e-9, self.source_to_detector_mm / depth, np.nan)  # (N,)
        half = self.size_px / 2.0
        px = np.empty((len(points), 2))
        px[:, 0] = half + local[:, 0] * scale / self.detector_pixel_mm
        px[:, 1] = half + local[:, 1] * scale / self.detector_pixel_mm
        return px

    def pixel_rays(self, xy_px: np.ndarray) -> np.ndarray:
        """(M, 2) pixel coordinates -> (M, 3) ray directions from the source, scaled so that the
        component along the beam axis is 1 (a point at depth w is source + w * direction)."""
        xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
        det = (xy - self.size_px / 2.0) * self.detector_pixel_mm / self.source_to_detector_mm  # (M, 2)
        return (
            np.asarray(self.beam_axis)[None, :]
            + det[:, :1] * np.asarray(self.u_axis)[None, :]
            + det[:, 1:] * np.asarray(self.v_axis)[None, :]
        )

    def mm_to_px_at(self, depth_mm: float) -> float:
        """Pixels per mm for an object at `depth_mm` from the source."""
        return self.source_to_detector_mm / depth_mm / self.detector_pixel_mm


def make_view(
    name: str,
    isocentre_mm: np.ndarray | tuple[float, float, float],
    size_px: int = 256,
    *,
    source_to_isocentre_mm: float = 750.0,
    source_to_detector_mm: float = 1100.0,
    detector_fov_mm: float = 220.0,
) -> ViewGeometry:
    """A preset view ("ap" or "lat") centred on `isocentre_mm`."""
    if name not in _VIEW_AXES:
        raise ValueError(f"unknown view {name!r}; choose from {', '.join(VIEW_NAMES)}")
    beam, u, v = _VIEW_AXES[name]
    iso = tuple(float(c) for c in np.asarray(isocentre_mm, float).reshape(3))
    return ViewGeometry(
        name, iso, beam, u, v, int(size_px),
        float(source_to_isocentre_mm), float(source_to_detector_mm), float(detector_fov_mm),
    )


def triangulate_mm(view_a: ViewGeometry, xy_a_px, view_b: ViewGeometry, xy_b_px) -> np.ndarray:
    """The point (3,) seen at pixel `xy_a_px` in one view and `xy_b_px` in the other: the midpoint of the two
    rays' closest approach (exact for a point both views see, e.g. the ground-truth wire tip)."""
    sources = [view_a.source_mm, view_b.source_mm]
    rays = [view_a.pixel_rays(np.asarray(xy_a_px, float))[0], view_b.pixel_rays(np.asarray(xy_b_px, float))[0]]
    if np.linalg.norm(np.cross(rays[0], rays[1])) < 1e-9:
        raise ValueError(f"views {view_a.name!r} and {view_b.name!r} look along the same ray: cannot triangulate")
    along, *_ = np.linalg.lstsq(np.stack([rays[0], -rays[1]], axis=1), sources[1] - sources[0], rcond=None)
    return 0.5 * (sources[0] + along[0] * rays[0] + sources[1] + along[1] * rays[1])


def arch_isocentre_mm(tree: VesselTree, *, below_arch_top_mm: float = 20.0) -> np.ndarray:
    """Isocentre on the arch: x, y at the centre of the arch's bounding box (aorta points within 60 mm of
    the arch top), z `below_arch_top_mm` below the arch top. With the 150 mm field at the isocentre this
    shows the supra-aortic branches up to ~95 mm above the arch top and ~55 mm of descending aorta."""
    aorta = np.asarray(tree["aorta"].centerline_mm, float)  # (N, 3)
    if aorta.ndim != 2 or aorta.shape[1] != 3 or len(aorta) < 2:
        raise ValueError(f"vessel tree: aorta centreline must have shape (N>=2, 3), got {aorta.shape}")
    top_z = aorta[:, 2].max()
    arch = aorta[aorta[:, 2] >= top_z - 60.0]
    centre = 0.5 * (arch.min(axis=0) + arch.max(axis=0))
    return np.array([centre[0], centre[1], top_z - below_arch_top_mm])
