"""Synthetic dataset generation: scripted-expert episodes in the simulator, rendered bi-planar frames with
exact ground truth, one CVAT file for all frames and one demonstration JSON per episode.

Layout (common/formats/demos.py):
    DIR/annotations.xml                      CVAT for images 1.1, every frame whose wire tip is in view
    DIR/images/<episode:05d>/<view>_<step:04d>.png
    DIR/demonstrations/episode_<episode:05d>.json
    DIR/simulate.json                        settings, seeds and counts of this run

Frames: one PNG per view at every `every`-th control step and after the last step. A frame goes into the
CVAT file only when the wire tip is in the view and the visible ground truth is >= 2 px long (earlier
frames, with the tip still below the field of view, are written but not annotated). Task names follow
the real data: `{contrast 0|1}-{target}-{wire}-{episode}-{view}`.
Imaging settings (FrameParams) are drawn once per episode and jittered slightly per frame.
Demonstrations: one DemoStep per control step (frame_ids empty on steps without frames); episode meta
holds contrast, reason, views, size_px, every, sim_time_s, target_mm, target_px (view -> [x, y]) and
final_frame_ids (the frames after the last action).

Seeds: episode i (0-based) uses anatomy seed `seed + i` for the phantom, the wire's initial twist, the
background anatomy and the frame noise. A run with --seed S --episodes N therefore uses anatomy seeds
S .. S+N-1; keep training and test runs apart by choosing disjoint ranges (e.g. train --seed 0, test
--seed 100000). The episode plan cycles over targets x wires x contrast (see `episode_plan`).
Results do not depend on the number of workers: each episode depends only on its index and the settings.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.formats.cvat import Annotation, write_cvat
from common.formats.demos import DemoEpisode, DemoStep, write_episode
from hardware.sim.anatomy.vessels import BRANCH_NAMES
from hardware.sim.env import EnvConfig, NavigationEnv
from hardware.sim.expert import ScriptedExpert
from hardware.sim.scene import WIRE_TYPES

CONTRAST_MODES = {"both": (True, False), "on": (True,), "off": (False,)}
MIN_VISIBLE_PX = 2.0  # frames whose ground truth is shorter than this are left out of the CVAT file
ANNOTATION_FILE = "annotations.xml"
POLICIES = ("expert", "push")


class PushPolicy:
    """Advance at full speed with a slow rotation sweep; no steering (smoke tests, quick datasets)."""

    name = "push"

    def __init__(self, env) -> None:
        self.env = env
        self._step = 0

    def reset(self, target: str, wire: str) -> None:
        self._step = 0

    def act(self, observation) -> np.ndarray:
        self._step += 1
        return np.array([1.0, 0.3 * np.sin(self._step / 7.0)])


def make_policy(name: str, env):
    if name == "push":
        return PushPolicy(env)
    return ScriptedExpert(env)


@dataclass(frozen=True)
class SimulateConfig:
    """Settings of one `splineformer simulate` run (validated on creation)."""

    out_dir: str
    episodes: int
    targets: tuple[str, ...] = ("bca", "lcca")
    wires: tuple[str, ...] = ("angled", "straight")
    views: tuple[str, ...] = ("ap", "lat")
    size_px: int = 256
    seed: int = 0
    contrast: str = "both"  # "both" | "on" | "off"
    every: int = 1  # render a frame pair every `every` control steps (and always the last step)
    max_steps: int = 300  # control steps per episode (0.1 s each)
    png_compression: int = 1  # 0..9 (cv2), 1 is fast
    policy: str = "expert"  # "expert" (hardware/sim/expert.py) or "push" (advance only: smoke tests)
    realism: str | None = None  # None: the first renderer; "default" or a JSON file: realistic.RealismConfig

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        for label, values, allowed in (("--targets", self.targets, BRANCH_NAMES), ("--wires", self.wires, WIRE_TYPES),
                                       ("--views", self.views, ("ap", "lat"))):
            if not values:
                raise ValueError(f"{label}: give at least one of {', '.join(allowed)}")
            bad = [v for v in values if v not in allowed]
            if bad:
                raise ValueError(f"{label}: unknown {', '.join(bad)} (choose from {', '.join(allowed)})")
            if len(set(values)) != len(values):
                raise ValueError(f"{label}: duplicate entries in {','.join(values)}")
        if self.contrast not in CONTRAST_MODES:
            raise ValueError(f"--contrast must be one of {', '.join(CONTRAST_MODES)}, got {self.contrast!r}")
        if not 16 <= self.size_px <= 1024:
            raise ValueError(f"--size must be in [16, 1024], got {self.size_px}")
        if self.every < 1:
            raise ValueError(f"--every must be >= 1, got {self.every}")
        if self.max_steps < 1:
            raise ValueError(f"--max-steps must be >= 1, got {self.max_steps}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if self.policy not in POLICIES:
            raise ValueError(f"--policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        if self.realism is not None:
            from hardware.sim.fluoro.realism_config import RealismConfig

            RealismConfig.load(self.realism)  # a bad file or field fails here, before any episode runs
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"png_compression must be in [0, 9], got {self.png_compression}")


@dataclass(frozen=True)
class EpisodeSpec:
    index: int
    anatomy_seed: int
    target: str
    wire: str
    contrast: bool


@dataclass
class EpisodeResult:
    spec: EpisodeSpec
    annotations: list  # common.formats.cvat.Annotation, frames with ground truth, in step/view order
    demo: object  # common.formats.demos.DemoEpisode
    frames_written: int
    frames_skipped: int  # written PNGs left out of the CVAT (tip outside the field of view)
    reason: str | None
    sim_time_s: float
    wall_s: float
    timings_s: dict = field(default_factory=dict)


def episode_plan(config: SimulateConfig) -> list[EpisodeSpec]:
    """Episode i: target = targets[i % T], wire = wires[(i // T) % W], contrast = modes[(i + i // (T W)) % C].

    With the defaults the first 4 episodes cover both targets, both wires and both contrast conditions,
    and every 8 episodes cover all 8 combinations."""
    contrasts = CONTRAST_MODES[config.contrast]
    t, w, c = len(config.targets), len(config.wires), len(contrasts)
    specs = []
    for i in range(config.episodes):
        specs.append(EpisodeSpec(
            index=i,
            anatomy_seed=config.seed + i,
            target=config.targets[i % t],
            wire=config.wires[(i // t) % w],
            contrast=contrasts[(i + i // (t * w)) % c],
        ))
    return specs


def task_name(spec: EpisodeSpec, view: str) -> str:
    """Guide3D-style task name: `{contrast 0|1}-{target}-{wire}-{episode}-{view}`."""
    return f"{int(spec.contrast)}-{spec.target}-{spec.wire}-{spec.index}-{view}"


def image_name(episode: int, view: str, step: int) -> str:
    return f"images/{episode:05d}/{view}_{step:04d}.png"


def run_episode(config: SimulateConfig, spec: EpisodeSpec) -> EpisodeResult:
    """Run one expert episode, write its PNGs, return its annotations and demonstration."""
    import cv2

    from hardware.sim.fluoro.renderer import FluoroRenderer, FrameParams

    cv2.setNumThreads(1)
    started = time.perf_counter()
    cpu_started = time.process_time()
    timings = {"physics_s": 0.0, "render_s": 0.0, "png_s": 0.0, "setup_s": 0.0}
    out = Path(config.out_dir)
    (out / "images" / f"{spec.index:05d}").mkdir(parents=True, exist_ok=True)
    env = NavigationEnv(EnvConfig(image_size_px=config.size_px, views=config.views, render=False,
                                  contrast=spec.contrast, max_steps=config.max_steps))
    obs = env.reset(seed=spec.anatomy_seed, target=spec.target, wire=spec.wire)
    if config.realism is None:
        renderer = FluoroRenderer(env.tree, views=config.views, size_px=config.size_px, seed=spec.anatomy_seed)
    else:
        from hardware.sim.fluoro.realism_config import RealismConfig
        from hardware.sim.fluoro.realistic import RealisticRenderer

        renderer = RealisticRenderer(env.tree, views=config.views, size_px=config.size_px, seed=spec.anatomy_seed,
                                     config=RealismConfig.load(config.realism))
    expert = make_policy(config.policy, env)
    expert.reset(spec.target, spec.wire)
    rng = np.random.default_rng(np.random.SeedSequence([spec.anatomy_seed, 0xDA7A5E7]))
    base_params = FrameParams.sample(rng)  # imaging settings of this episode's run, jittered per frame
    timings["setup_s"] = time.perf_counter() - started
    annotations, steps = [], []
    written = skipped = 0
    step = 0
    done = False
    reason = None
    success = False

    def render_frames(observation, step_index: int) -> dict[str, str]:
        nonlocal written, skipped
        t0 = time.perf_counter()
        views = renderer.render(observation.wire_mm, spec.contrast, rng, params=base_params.jittered(rng))
        t1 = time.perf_counter()
        ids = {}
        for view_name, view in views.items():
            name = image_name(spec.index, view_name, step_index)
            if not cv2.imwrite(str(out / name), view.image, [cv2.IMWRITE_PNG_COMPRESSION, config.png_compression]):
                raise OSError(f"could not write {out / name}")
            ids[view_name] = name
            written += 1
            if view.wire_visible is False:  # realistic frames without any wire: "no wire" is their ground truth
                annotations.append(Annotation(name=name, width=config.size_px, height=config.size_px,
                                              points_px=np.zeros((0, 2)), task=task_name(spec, view_name)))
                continue
            gt = view.wire_px
            length = float(np.linalg.norm(np.diff(gt, axis=0), axis=1).sum()) if len(gt) > 1 else 0.0
            if not view.tip_in_view or length < MIN_VISIBLE_PX:
                skipped += 1
                continue
            annotations.append(Annotation(name=name, width=config.size_px, height=config.size_px,
                                          points_px=gt, task=task_name(spec, view_name)))
        timings["render_s"] += t1 - t0
        timings["png_s"] += time.perf_counter() - t1
        return ids

    while not done:
        frame_ids = render_frames(obs, step) if step % config.every == 0 else {}
        action = np.clip(np.asarray(expert.act(obs), dtype=float).reshape(2), -1.0, 1.0)
        t0 = time.perf_counter()
        next_obs, done, info = env.step(action)
        timings["physics_s"] += time.perf_counter() - t0
        steps.append(DemoStep(
            time_s=float(obs.time_s),
            frame_ids=frame_ids,
            action=(float(action[0]), float(action[1])),
            inserted_mm=float(obs.inserted_mm),
            rotation_deg=float(obs.rotation_deg),
            tip_force_n=float(obs.tip_force_n),
            source="expert" if config.policy == "expert" else config.policy,
        ))
        obs = next_obs
        step += 1
        reason = info.reason
        success = bool(info.success)
    target_mm = env.target_point_mm(spec.target)
    demo = DemoEpisode(
        episode=spec.index,
        target=spec.target,
        wire=spec.wire,
        success=success,
        steps=steps,
        seed=spec.anatomy_seed,
        meta={"contrast": spec.contrast, "reason": reason, "views": list(config.views),
              "size_px": config.size_px, "every": config.every, "sim_time_s": float(obs.time_s),
              "target_mm": [float(v) for v in target_mm],
              "target_px": {v: [float(c) for c in renderer.target_px(v, target_mm)] for v in config.views},
              "final_frame_ids": render_frames(obs, step)},
    )
    timings["cpu_s"] = time.process_time() - cpu_started
    return EpisodeResult(spec, annotations, demo, written, skipped, reason, float(obs.time_s),
                         time.perf_counter() - started, timings)


def _worker(args: tuple[SimulateConfig, EpisodeSpec]) -> EpisodeResult:
    config, spec = args
    return run_episode(config, spec)


def _worker_init() -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - opencv is a dependency
        pass


def _realism_settings(config: SimulateConfig) -> dict | None:
    """Every realistic-renderer setting of this run (the file may change later; the dataset keeps them)."""
    if config.realism is None:
        return None
    from hardware.sim.fluoro.realism_config import RealismConfig

    return RealismConfig.load(config.realism).to_dict()


def simulate(config: SimulateConfig, *, workers: int = 1, progress: bool = True, overwrite: bool = False) -> dict:
    """Generate the dataset; returns the summary written to DIR/simulate.json."""
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    out = Path(config.out_dir)
    if (out / ANNOTATION_FILE).exists() and not overwrite:
        raise ValueError(f"{out / ANNOTATION_FILE} already exists; choose another --out or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    specs = episode_plan(config)
    started = time.perf_counter()
    results: list[EpisodeResult] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), desc="simulate", unit="episode")

    def collect(result: EpisodeResult) -> None:
        results.append(result)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(frames=sum(r.frames_written for r in results),
                            success=f"{sum(r.demo.success for r in results)}/{len(results)}")

    if workers == 1:
        for spec in specs:
            collect(run_episode(config, spec))
    else:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(processes=min(workers, len(specs)), initializer=_worker_init) as pool:
            for result in pool.imap_unordered(_worker, [(config, s) for s in specs]):
                collect(result)
    if bar is not None:
        bar.close()
    results.sort(key=lambda r: r.spec.index)  # deterministic merge in episode order
    annotations = [a for r in results for a in r.annotations]
    write_cvat(out / ANNOTATION_FILE, annotations)
    for r in results:
        write_episode(out, r.demo)
    wall = time.perf_counter() - started
    frames = sum(r.frames_written for r in results)
    summary = {
        "out_dir": str(out),
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
        "realism": _realism_settings(config),
        "workers": workers,
        "anatomy_seeds": [config.seed, config.seed + config.episodes - 1],
        "episodes": [
            {"episode": r.spec.index, "anatomy_seed": r.spec.anatomy_seed, "target": r.spec.target,
             "wire": r.spec.wire, "contrast": r.spec.contrast, "success": bool(r.demo.success),
             "reason": r.reason, "steps": len(r.demo.steps), "sim_time_s": round(r.sim_time_s, 3),
             "frames": r.frames_written, "annotated": len(r.annotations)}
            for r in results
        ],
        "frames_written": frames,
        "frames_annotated": len(annotations),
        "frames_without_wire": sum(1 for a in annotations if not len(a.points_px)),
        "frames_skipped": sum(r.frames_skipped for r in results),
        "success_rate": float(np.mean([r.demo.success for r in results])),
        "wall_s": round(wall, 2),
        "frames_per_s": round(frames / wall, 1) if wall > 0 else None,
        "worker_wall_s": {k: round(sum(r.timings_s.get(k, 0.0) for r in results), 2)
                          for k in ("setup_s", "physics_s", "render_s", "png_s")},
        "worker_cpu_s": round(sum(r.timings_s.get("cpu_s", 0.0) for r in results), 2),
    }
    (out / "simulate.json").write_text(json.dumps(summary, indent=2))
    return summary
