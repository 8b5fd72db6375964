"""What `splineformer console` can set: `ConsoleConfig`, validated on creation."""

from __future__ import annotations

import ipaddress
import socket
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

TARGETS = ("bca", "lcca")  # the targets the shipped policy was trained on


def is_loopback(host: str) -> bool:
    """Whether `host` names this machine only (then the console may run without a passcode)."""
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            return all(ipaddress.ip_address(info[4][0]).is_loopback for info in socket.getaddrinfo(host, None))
        except OSError:
            return False


def listen_rule_error(host: str, passcode: str | None) -> str | None:
    """Why a web server may not listen on `host` with this passcode (None: it may). A non-loopback address
    needs a passcode; a passcode has at least 4 characters. The console and `review --web` both apply it."""
    if not is_loopback(host) and not passcode:
        return (f"--host {host} is not a loopback address: --passcode is required "
                "(a browser must enter it before anything works)")
    if passcode is not None and len(passcode) < 4:
        return "--passcode must be at least 4 characters"
    return None


@dataclass(frozen=True)
class ConsoleConfig:
    """Everything `splineformer console` can set. Validated on creation."""

    source: str = "sim"  # sim | video path | image folder | capture:N (see hardware.sources)
    robot: str = "sim"  # sim | grbl
    serial_port: str | None = None  # GRBL serial device
    joystick: str | None = None  # None = no joystick; "" or a name/index = use a game controller
    host: str = "127.0.0.1"  # address the web server listens on
    http_port: int = 8080  # web port (viser moves to the next free one if taken; the real one is printed)
    passcode: str | None = None  # required when host is not a loopback address
    allow_origins: tuple[str, ...] = ()  # --allow-origin: more origins whose pages may open the websocket
    certfile: str | None = None  # --certfile/--keyfile: serve https/wss (console.web_access.tls_context)
    keyfile: str | None = None
    runs_dir: Path = Path("runs")  # where runs/<timestamp>.rrd recordings go
    checkpoint: str | None = None  # shape model (None = shipped in static/)
    policy_checkpoint: str | None = None  # navigation policy (None = shipped in static/)
    record: bool = True  # write a Rerun recording of the run
    segment_s: float = 60.0  # the recording starts a new segment file this often (console/run_segments.py)
    control_rate_hz: float | None = None  # control ticks per second (None: simulator real time / 20 Hz GRBL)
    stale_frame_s: float = 0.5  # AUTONOMOUS stops when the newest processed frame is older than this
    min_confidence: float = 0.5  # AUTONOMOUS holds still below this EOS confidence ...
    max_bad_predictions: int = 3  # ... and stops after this many invalid/low-confidence frames in a row
    display_size_px: int = 256  # live planes travel at most at max(source height, this) per plane (no larger than
    # the window shows them; the browser scales them up): a 256-px simulator frame at 256 px, not at 384, leaves
    # Chromium without a GPU the time to show 20 frames/s (console/gui/main_view.py)
    seed: int = 500000  # simulator: first anatomy seed (as `navigate`: anatomies never used in training)
    target: str = "bca"  # first target
    wire: str = "angled"  # simulator wire
    image_size_px: int | None = None  # simulator: rendered frame size (None = the env's default)
    jpeg_quality: int = 85  # browser frames
    # Whose marks (target site, roadmap) the policy follows: "operator" (clicked in the browser or --roadmap; the
    # simulator, if any, is the world only) or "simulator" (its own roadmap loaded as if drawn, labelled so).
    # None: "simulator" on the simulator's frames, else "operator".
    marks: str | None = None
    roadmap: str | None = None  # --roadmap FILE: marks loaded at start (common.roadmap), saved there by default
    control_factories: dict = field(default_factory=dict)  # tests only: plant/predictor/policy factories

    def __post_init__(self) -> None:
        if self.robot not in ("sim", "grbl"):
            raise ValueError(f"--robot must be sim or grbl, got {self.robot!r}")
        if self.robot == "grbl" and not self.serial_port:
            raise ValueError("--robot grbl needs --serial-port")
        if not 0 <= int(self.http_port) <= 65535:
            raise ValueError(f"--http-port must be within 0..65535, got {self.http_port}")
        why = listen_rule_error(self.host, self.passcode)
        if why:
            raise ValueError(why)
        from console.web_access import normalise_origin, tls_context

        for origin in self.allow_origins:
            try:
                normalise_origin(origin)
            except ValueError as error:
                raise ValueError(f"--allow-origin: {error}") from None
        tls_context(self.certfile, self.keyfile)  # ValueError naming an unreadable --certfile/--keyfile
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError("min_confidence must be within 0..1")
        if self.max_bad_predictions < 1:
            raise ValueError("max_bad_predictions must be >= 1")
        if self.marks not in (None, "operator", "simulator"):
            raise ValueError(f"--marks must be operator or simulator, got {self.marks!r}")
        if self.marks == "simulator" and self.source != "sim":
            raise ValueError(f"--marks simulator needs the simulator's frames (--source sim), not {self.source!r}")
        if self.roadmap is not None:
            from common.roadmap import Roadmap

            Roadmap.load(Path(self.roadmap))  # RoadmapError (a ValueError) names the file and the field

    @property
    def marks_mode(self) -> str:
        """"operator" or "simulator" (see `marks`)."""
        return self.marks or ("simulator" if self.source == "sim" and self.roadmap is None else "operator")

    def summary(self) -> dict:
        """The config as written once into the recording (no passcode, no test factories)."""
        out = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()
               if k not in ("control_factories", "passcode")}
        out["passcode_set"] = self.passcode is not None
        return out


def replace_config(config: ConsoleConfig, **changes) -> ConsoleConfig:
    """A copy of `config` with `changes` (validated again)."""
    return replace(config, **changes)
