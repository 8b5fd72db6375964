"""How the control process runs: `ControlConfig`, validated on creation."""

from __future__ import annotations

from dataclasses import dataclass, field

ROBOT_KINDS = ("sim", "grbl")


@dataclass(frozen=True)
class ControlConfig:
    """How the control process runs. Validated on creation."""

    robot: str = "sim"  # "sim" (the MuJoCo simulator's wire) or "grbl" (the real robot on a serial port)
    serial_port: str | None = None  # serial device of the GRBL robot (required for robot="grbl")
    rate_hz: float | None = None  # control ticks per second (None: the simulator's real time, 20 for GRBL)
    max_command_age_s: float = 0.3  # move requests older than this are ignored (watchdog)
    publish_frames: bool = True  # simulator only: render and publish frames (False when another source is used)
    fluoro_fps: float = 20.0  # simulator only: frames per second to the screen (the model takes the next when free)
    frames_on_demand: bool = False  # simulator only: acquire a frame when the model asks for one (no queue wait)
    settle_ticks: int = 3  # simulator only: physics keeps running this many ticks after the last move
    policy_wait_s: float = 0.3  # simulator autonomy: how long a tick waits for the policy's answer
    seed: int = 0  # simulator: anatomy seed of the first episode
    target: str = "bca"  # simulator: target of the first episode
    wire: str = "angled"  # simulator: wire of the first episode
    # simulator only: frames and status carry the simulator's target site, planned route and tip-to-target
    # distance (False with --marks operator: the simulator is the world only, the operator marks the frames)
    ground_truth_out: bool = True
    env_options: dict = field(default_factory=dict)  # simulator: extra EnvConfig fields (e.g. image size)
    plant_factory: object = None  # tests only: a picklable callable(ControlConfig) -> plant (see console.control.plant)

    def __post_init__(self) -> None:
        if self.robot not in ROBOT_KINDS:
            raise ValueError(f"--robot must be one of {ROBOT_KINDS}, got {self.robot!r}")
        if self.robot == "grbl" and not self.serial_port:
            raise ValueError("--robot grbl needs --serial-port (e.g. /dev/ttyACM0)")
        if self.rate_hz is not None and not 1.0 <= self.rate_hz <= 200.0:
            raise ValueError(f"control rate_hz must be within 1..200, got {self.rate_hz}")
        if not 1.0 <= self.fluoro_fps <= 60.0:
            raise ValueError(f"fluoro_fps must be within 1..60, got {self.fluoro_fps}")
        if self.max_command_age_s <= 0:
            raise ValueError("max_command_age_s must be > 0")
        if self.target not in ("bca", "lcca", "lsa"):
            raise ValueError(f"target must be bca, lcca or lsa, got {self.target!r}")
