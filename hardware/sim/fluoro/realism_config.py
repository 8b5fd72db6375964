"""Every setting of the realistic renderer (hardware/sim/fluoro/realistic.py), loadable from JSON."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

Range = tuple[float, float]


@dataclass(frozen=True)
class RealismConfig:
    """Every randomised setting of the realistic renderer; (lo, hi) pairs are uniform ranges.

    Sizes are in pixels of a `render_size_px` frame unless named otherwise."""

    render_size_px: int = 1024  # frames are drawn at this size, then area-reduced to the dataset size
    # View pose (per episode and view).
    angulation_deg: float = 25.0  # LAO/RAO and cranial/caudal tilt, uniform in +-this
    roll_deg: Range = (0.0, 360.0)  # detector rotation about the beam
    mirror_probability: float = 0.5  # read-out mirrored left-right
    zoom: Range = (0.8, 1.6)  # field of view = 220 mm / zoom at the detector
    pan_mm: float = 35.0  # isocentre moved up to this far across the beam
    # Scene.
    phantom_probability: float = 0.6  # else a patient background
    phantom_tubes: tuple[int, int] = (3, 14)  # extra silicone tubes besides the vessel tree
    phantom_tube_diameter_px: Range = (14.0, 150.0)
    phantom_wall_fraction: Range = (0.06, 0.2)  # wall thickness / radius
    phantom_density: Range = (0.04, 0.25)  # attenuation of a wall chord one radius long
    phantom_water: Range = (0.0, 0.0)  # water in the vessel tree's tubes: lumen density / wall density
    tank_edges: tuple[int, int] = (0, 3)  # straight water-tank / box edges
    screws: tuple[int, int] = (0, 3)
    ruler_probability: float = 0.25
    contrast_probability: float = 0.3  # a view shows contrast in the lumen when its episode has contrast
    # Distractors (both scenes).
    catheters: tuple[int, int] = (0, 2)  # catheters and sheaths: tubes 4-10 px wide
    leads: tuple[int, int] = (0, 3)  # ECG leads: thin lines like the wire, from the border
    electrodes: tuple[int, int] = (0, 3)
    sternal_wires: tuple[int, int] = (0, 3)  # patient scenes only
    beads_probability: float = 0.15  # a grid of calibration beads
    markers: tuple[int, int] = (0, 4)  # small radiopaque dots
    # Guidewire.
    wire_width_px: Range = (1.0, 5.0)
    wire_attenuation: Range = (0.08, 0.5)  # faint .. strong (line integral at full coverage)
    tip_ratio: Range = (1.0, 2.2)  # radiopaque tip / shaft attenuation
    tip_opaque_mm: float = 30.0
    no_wire_probability: float = 0.12  # frames drawn without the wire (ground truth: no wire)
    wire_gap_probability: float = 0.3  # views whose wire shows in dashes (hidden or burnt out in places); the
    #                                    ground truth stays the whole wire
    wire_dash_px: Range = (15.0, 120.0)  # visible stretch
    wire_gap_px: Range = (4.0, 40.0)  # hidden stretch
    # Burned-in display graphics (exported frames): bright straight lines with dark specks, and text.
    overlay_probability: float = 0.3
    overlay_lines: tuple[int, int] = (1, 3)
    overlay_line_px: Range = (1.0, 4.0)
    # Exported frames whose burned-in lines were removed by inpainting: straight strips across the frame
    # refilled from their borders, so the wire and the tube walls break there (the ground truth stays whole).
    inpainted_probability: float = 0.0
    inpainted_strips: tuple[int, int] = (1, 4)
    inpainted_strip_px: Range = (2.0, 12.0)  # strip width at 1024
    inpainted_angle_deg: float = 5.0  # strips run within +-this of horizontal
    # Imaging chain (per episode, jittered per frame).
    dose_photons: Range = (80.0, 10000.0)  # mean photons per pixel of a 1024 frame (log-uniform)
    noise_reduction_probability: float = 0.4  # the system's spatial noise filter: smooth, low-noise frames
    noise_reduction_px: Range = (0.6, 1.8)  # its Gaussian sigma, applied after the noise
    electronic_sigma: Range = (0.5, 6.0)
    blur_px: Range = (0.4, 2.2)
    gamma: Range = (0.65, 1.5)
    window_low_pct: Range = (0.0, 3.0)  # display window: these percentiles of the frame -> black / white
    window_high_pct: Range = (97.0, 100.0)
    vignette: Range = (0.0, 0.45)
    edge_enhance_probability: float = 0.0  # the system's unsharp mask: dark rims inside every dark edge
    edge_enhance_px: Range = (2.0, 10.0)  # its Gaussian sigma at 1024
    edge_enhance_amount: Range = (0.3, 1.5)  # gray + amount x (gray - blurred gray)
    circle_probability: float = 0.7  # a round detector field, black outside
    circle_radius: Range = (0.44, 0.56)  # radius / frame side
    bit_depths: tuple[int, ...] = (8, 8, 12, 16)  # drawn uniformly; 12-bit values are stored << 4 in uint16
    jpeg_probability: float = 0.25  # 8-bit frames only
    jpeg_quality: tuple[int, int] = (40, 95)

    def __post_init__(self) -> None:
        if not 64 <= self.render_size_px <= 2048:
            raise ValueError(f"realism: render_size_px must be in [64, 2048], got {self.render_size_px}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name.endswith("_probability") and not 0.0 <= value <= 1.0:
                raise ValueError(f"realism: {f.name} must be in [0, 1], got {value}")
            if isinstance(value, tuple) and len(value) == 2 and f.name != "bit_depths" and value[0] > value[1]:
                raise ValueError(f"realism: {f.name} range is reversed: {list(value)}")
        bad = [b for b in self.bit_depths if b not in (8, 12, 16)]
        if not self.bit_depths or bad:
            raise ValueError(f"realism: bit_depths must be drawn from 8, 12, 16, got {list(self.bit_depths)}")

    @classmethod
    def from_dict(cls, data: dict, where: str = "realism config") -> RealismConfig:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)} (known: {', '.join(names)})")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        try:
            return cls(**values)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}: {error}") from error

    @classmethod
    def load(cls, path: str | Path) -> RealismConfig:
        """A JSON file holding any subset of the fields; "default" gives the defaults."""
        if str(path) == "default":
            return cls()
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise ValueError(f"realism config {p}: no such file") from None
        except json.JSONDecodeError as error:
            raise ValueError(f"realism config {p}: not valid JSON ({error})") from None
        if not isinstance(data, dict):
            raise ValueError(f"realism config {p}: expected a JSON object of settings")
        return cls.from_dict(data, where=f"realism config {p}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
