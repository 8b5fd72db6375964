"""State-action demonstrations (docs/design.md): one JSON file per episode, written by the simulator's
expert and by the console, read by `train-policy`.

Layout of a dataset folder:
    DIR/annotations.xml              CVAT for images 1.1, every frame (see common.formats.cvat)
    DIR/images/<episode>/<plane>_<step>.png
    DIR/demonstrations/episode_<NNNNN>.json
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

DEMO_FORMAT_VERSION = 1


@dataclass(frozen=True)
class DemoStep:
    time_s: float  # simulated (or wall-clock) seconds since the episode started
    frame_ids: dict[str, str]  # plane name -> image name as written in the CVAT file
    action: tuple[float, float]  # normalised (translation, rotation) in [-1, 1]
    inserted_mm: float  # inserted length before the action
    rotation_deg: float  # wire rotation before the action
    tip_force_n: float = 0.0
    source: str = "expert"  # "expert", "operator", "policy"


@dataclass(frozen=True)
class DemoEpisode:
    episode: int
    target: str  # "bca" or "lcca"
    wire: str  # "angled" or "straight"
    success: bool
    steps: list[DemoStep]
    seed: int | None = None  # anatomy seed (simulator)
    meta: dict = field(default_factory=dict)


def episode_path(folder: Path, episode: int) -> Path:
    return Path(folder) / "demonstrations" / f"episode_{episode:05d}.json"


def write_episode(folder: Path, demo: DemoEpisode) -> Path:
    path = episode_path(folder, demo.episode)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format_version": DEMO_FORMAT_VERSION, **asdict(demo)}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload))
    tmp.replace(path)
    return path


def read_episode(path: Path) -> DemoEpisode:
    path = Path(path)
    try:
        payload = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from error
    try:
        steps = [
            DemoStep(
                time_s=float(s["time_s"]),
                frame_ids=dict(s["frame_ids"]),
                action=(float(s["action"][0]), float(s["action"][1])),
                inserted_mm=float(s["inserted_mm"]),
                rotation_deg=float(s["rotation_deg"]),
                tip_force_n=float(s.get("tip_force_n", 0.0)),
                source=str(s.get("source", "expert")),
            )
            for s in payload["steps"]
        ]
        return DemoEpisode(
            episode=int(payload["episode"]),
            target=str(payload["target"]),
            wire=str(payload["wire"]),
            success=bool(payload["success"]),
            steps=steps,
            seed=payload.get("seed"),
            meta=dict(payload.get("meta", {})),
        )
    except (KeyError, TypeError, IndexError) as error:
        raise ValueError(f"{path}: missing or malformed field {error}") from error


def read_episodes(folder: Path) -> list[DemoEpisode]:
    """All episodes of a dataset folder, in episode order."""
    files = sorted((Path(folder) / "demonstrations").glob("episode_*.json"))
    if not files:
        raise FileNotFoundError(f"{folder}: no demonstrations/episode_*.json files")
    return [read_episode(f) for f in files]
