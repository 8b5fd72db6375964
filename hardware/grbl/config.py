"""GRBL robot configuration: the reference hardware's settings, host-side limits and jog pacing.

The reference build (docs/design.md, README "Robot"): Arduino Uno + CNC shield + two A4988 + NEMA 17.
X translates the guidewire in mm (100,000 steps/m = 100 steps/mm); Y rotates it with degrees as GRBL's
"mm" (800 steps/rev = 800/360 steps/deg). Accelerations are chosen so the stopping distance v^2 / 2a
from jog speed stays well under a millimetre (translation) and a couple of degrees (rotation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from hardware.grbl.protocol import GrblSettingsMismatch, format_number


@dataclass(frozen=True)
class GrblConfig:
    """Hardware and host-side safety configuration for `GrblRobot`. Validated on creation."""

    steps_per_mm: float = 100.0  # $100: translation steps per mm (100,000 steps/m)
    steps_per_deg: float = 800.0 / 360.0  # $101: rotation steps per degree (800 steps/rev)
    max_rate_mm_min: float = 1200.0  # $110: translation max rate (20 mm/s)
    max_rate_deg_min: float = 7200.0  # $111: rotation max rate (120 deg/s)
    accel_mm_s2: float = 200.0  # $120: translation acceleration; stop from 10 mm/s in 0.25 mm
    accel_deg_s2: float = 1800.0  # $121: rotation acceleration; stop from 60 deg/s in 1 deg
    grbl_soft_limits: bool = False  # $20 (needs homing switches and $22=1); the host limits always apply
    max_travel_mm: float = 600.0  # $130: GRBL machine travel (used only with soft limits)
    max_travel_deg: float = 1440.0  # $131
    jog_feed_mm_min: float = 600.0  # feed of translation jogs (10 mm/s)
    jog_feed_deg_min: float = 3600.0  # feed of rotation jogs (60 deg/s)
    advance_limits_mm: tuple[float, float] = (-300.0, 300.0)  # host-side travel window around the origin
    rotate_limits_deg: tuple[float, float] = (-720.0, 720.0)  # host-side rotation window around the origin
    jog_chunk_mm: float = 0.5  # a move is sent as jogs of at most this length ...
    jog_chunk_deg: float = 3.0
    max_queued_mm: float = 1.0  # ... and no more than this is queued in GRBL at any time
    max_queued_deg: float = 6.0
    max_backlog_mm: float = 4.0  # moves waiting on the host beyond this are cut short (bounded run-on)
    max_backlog_deg: float = 30.0
    # A reported position outside the commanded path by more than the GRBL queue bound plus this means the
    # board lost its position (a reset whose banner was lost, lost steps): latched as a position loss.
    position_jump_mm: float = 0.25
    position_jump_deg: float = 3.0
    poll_interval_s: float = 0.1  # status polling (`?`) while moving (GRBL: 5-10 Hz at most)
    idle_poll_interval_s: float = 0.25  # status polling while idle
    banner_timeout_s: float = 5.0  # wait for `Grbl 1.1x` after reset (the Uno bootloader takes ~2 s)
    reply_timeout_s: float = 3.0  # wait for `ok`/`error:N` to one line
    stop_timeout_s: float = 1.5  # jog cancel must bring GRBL out of Jog within this, else soft reset
    check_tolerance: float = 0.002  # relative tolerance when comparing `$$` with this config

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"GrblConfig.{item.name} must be finite, got {value}")
        positive = (
            "steps_per_mm steps_per_deg max_rate_mm_min max_rate_deg_min accel_mm_s2 accel_deg_s2 "
            "max_travel_mm max_travel_deg jog_feed_mm_min jog_feed_deg_min jog_chunk_mm jog_chunk_deg "
            "max_queued_mm max_queued_deg max_backlog_mm max_backlog_deg position_jump_mm position_jump_deg "
            "poll_interval_s idle_poll_interval_s banner_timeout_s "
            "reply_timeout_s stop_timeout_s check_tolerance"
        ).split()
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"GrblConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("advance_limits_mm", "rotate_limits_deg"):
            low, high = getattr(self, name)
            if not (low <= 0.0 <= high and low < high):
                raise ValueError(
                    f"GrblConfig.{name} must be (low <= 0 <= high, low < high), got {(low, high)}"
                )
        if self.jog_feed_mm_min > self.max_rate_mm_min:
            raise ValueError("GrblConfig.jog_feed_mm_min exceeds max_rate_mm_min ($110)")
        if self.jog_feed_deg_min > self.max_rate_deg_min:
            raise ValueError("GrblConfig.jog_feed_deg_min exceeds max_rate_deg_min ($111)")
        if self.jog_chunk_mm > self.max_queued_mm or self.jog_chunk_deg > self.max_queued_deg:
            raise ValueError("GrblConfig: a jog chunk must not exceed the queued-distance bound")

    def stopping_distance_mm(self) -> float:
        """Distance to stop from translation jog speed: v^2 / 2a."""
        speed = self.jog_feed_mm_min / 60.0
        return speed * speed / (2.0 * self.accel_mm_s2)

    def stopping_distance_deg(self) -> float:
        speed = self.jog_feed_deg_min / 60.0
        return speed * speed / (2.0 * self.accel_deg_s2)

    def required_settings(self) -> dict[int, float]:
        """Settings that must match for the units and limits to be right (checked on connect)."""
        required = {
            13: 0.0,  # report in mm: positions would be wrong in inches
            100: self.steps_per_mm,
            101: self.steps_per_deg,
            110: self.max_rate_mm_min,
            111: self.max_rate_deg_min,
            120: self.accel_mm_s2,
            121: self.accel_deg_s2,
            20: 1.0 if self.grbl_soft_limits else 0.0,
        }
        if self.grbl_soft_limits:
            required.update({22: 1.0, 130: self.max_travel_mm, 131: self.max_travel_deg})
        return required

    def recommended_settings(self) -> dict[int, float]:
        """Everything `splineformer robot configure` writes, in a safe order ($22 before $20)."""
        settings = {
            1: 255.0,  # keep the motors energised between moves: the wire must not slip
            10: 3.0,  # status reports MPos and buffer state
            13: 0.0,
            32: 0.0,  # laser mode off
            100: self.steps_per_mm,
            101: self.steps_per_deg,
            102: 250.0,
            110: self.max_rate_mm_min,
            111: self.max_rate_deg_min,
            120: self.accel_mm_s2,
            121: self.accel_deg_s2,
            130: self.max_travel_mm,
            131: self.max_travel_deg,
            21: 0.0,
            22: 1.0 if self.grbl_soft_limits else 0.0,
            20: 1.0 if self.grbl_soft_limits else 0.0,
        }
        return settings

    def mismatches(self, settings: dict[int, float]) -> list[str]:
        """Human-readable differences between `$$` and the required settings (empty when all match)."""
        problems = []
        for number, expected in self.required_settings().items():
            actual = settings.get(number)
            if actual is None:
                problems.append(f"${number} missing (expected {format_number(expected)})")
            elif not settings_close(actual, expected, self.check_tolerance):
                problems.append(f"${number}={format_number(actual)} (expected {format_number(expected)})")
        return problems

    def check(self, settings: dict[int, float]) -> None:
        problems = self.mismatches(settings)
        if problems:
            raise GrblSettingsMismatch(
                "GRBL settings do not match the robot configuration: "
                + ", ".join(problems)
                + " (run `splineformer robot configure --port PORT`)"
            )


def settings_close(actual: float, expected: float, rel_tolerance: float = 0.002) -> bool:
    """GRBL prints three decimals: allow that rounding plus a relative tolerance."""
    return abs(actual - expected) <= 0.0006 + rel_tolerance * abs(expected)
