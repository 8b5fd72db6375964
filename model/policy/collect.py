"""Demonstration collection in the simulator for behaviour cloning with a better data distribution.

Every visited state is labelled with the scripted expert's action (hardware/sim/expert.py); what is
*executed* differs by mode:
- expert: the expert's action (plain demonstrations, as in the paper);
- DART (Laskey et al. 2017): the expert's action plus temporally correlated noise, so the demonstrations
  contain the small mistakes and the expert's recoveries from them;
- DAgger (Ross et al. 2011): the learned policy's action (with probability 1 - beta, else the expert's),
  so the data covers the states the policy itself visits; aggregated with earlier data and retrained.

Episodes are written in the common/formats/demos.py format (frames as PNG, ground truth in annotations.xml), with
`meta.target_px` (target site per view), the executed actions, the mode and the settings. When the learned
agent runs the shape model in the loop, its predictions are also written to DIR/cache/states_<id>.npz so
`train-policy` does not recompute them.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.formats.cvat import Annotation, read_cvat, write_cvat
from common.formats.demos import DemoEpisode, DemoStep, write_episode
from hardware.sim.env import EnvConfig, NavigationEnv
from hardware.sim.expert import ScriptedExpert
from model.policy.frame_states import CURVE_CACHE_POINTS, FrameStates, merge_states, resample_curve
from model.policy.samples import ignored_pull_back


@dataclass(frozen=True)
class CollectConfig:
    """What to collect. Seeds are anatomy seeds (hardware.sim.anatomy.phantom); keep them apart from evaluation seeds."""

    seeds: tuple[int, ...]  # one episode per (seed, target)
    targets: tuple[str, ...] = ("bca", "lcca")
    wire: str = "angled"
    mode: str = "dart"  # "expert", "dart" or "dagger"
    noise_std: float = 0.4  # DART: std of the executed-action noise (each component, before clipping)
    noise_hold_steps: int = 5  # DART: noise is redrawn every this many steps (correlated perturbations)
    noise_free_fraction: float = 0.25  # DART: share of episodes run without noise
    beta: float = 0.0  # DAgger: probability of executing the expert's action instead of the policy's
    handover_mm: float | None = None  # DAgger: the expert drives until the tip is this close to the target
    forget_unfollowed: int | None = None  # DAgger: after this many unfollowed pull-back labels the expert forgets its plan
    max_steps: int = 300
    episode_offset: int = 0  # first episode number written
    rng_seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "targets", tuple(self.targets))
        if self.mode not in ("expert", "dart", "dagger"):
            raise ValueError(f"CollectConfig.mode must be expert, dart or dagger, got {self.mode!r}")
        if not self.seeds or not self.targets:
            raise ValueError("CollectConfig needs at least one seed and one target")
        if self.noise_std < 0 or self.noise_hold_steps < 1 or not 0 <= self.noise_free_fraction <= 1:
            raise ValueError("CollectConfig: noise_std >= 0, noise_hold_steps >= 1, noise_free_fraction in [0, 1]")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"CollectConfig.beta must be in [0, 1], got {self.beta}")
        if self.handover_mm is not None and self.handover_mm <= 0:
            raise ValueError(f"CollectConfig.handover_mm must be > 0 (or None), got {self.handover_mm}")
        if self.forget_unfollowed is not None and self.forget_unfollowed < 1:
            raise ValueError(f"CollectConfig.forget_unfollowed must be >= 1 (or None), got {self.forget_unfollowed}")


@dataclass
class _StateLog:
    """Predictions the agent made, per frame name (to seed the train-policy cache)."""

    names: list
    curves: list
    sizes: list
    eos: list
    valid: list
    pooled: list


def collect(out_dir: Path, config: CollectConfig, *, env=None, agent=None, expert=None,
            shape_checkpoint_id: str | None = None, progress: bool = True, log=print) -> dict:
    """Runs len(seeds) * len(targets) episodes; returns counts. `agent` is needed for mode "dagger"; `expert`
    labels (a hardware.sim.expert.ScriptedExpert on `env` by default)."""
    import cv2
    from tqdm import tqdm

    if config.mode == "dagger" and agent is None:
        raise ValueError("DAgger collection needs a learned agent")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = env or NavigationEnv(EnvConfig(max_steps=config.max_steps))
    expert = expert or ScriptedExpert(env)
    rng = np.random.default_rng(config.rng_seed)
    ann_path = out_dir / "annotations.xml"
    annotations = read_cvat(ann_path) if ann_path.exists() else []
    state_log = _StateLog([], [], [], [], [], [])
    jobs = [(s, t) for s in config.seeds for t in config.targets]
    stats = {"episodes": 0, "steps": 0, "expert_success": 0, "success": 0, "reasons": {}, "forgotten_plans": 0}
    start = time.monotonic()
    bar = tqdm(jobs, desc=f"collect {config.mode}", unit="episode", disable=not progress)
    for k, (seed, target) in enumerate(bar):
        episode = config.episode_offset + k
        obs = env.reset(seed=seed, target=target, wire=config.wire)
        expert.reset(target, config.wire)
        if agent is not None:
            agent.reset(target, config.wire)
        noisy = config.mode == "dart" and rng.random() >= config.noise_free_fraction
        noise = np.zeros(2)
        steps, executed = [], []
        done, info = False, None
        handed_over = config.handover_mm is None
        unfollowed, forgotten = 0, 0  # pull-back labels in a row the driver did not follow; plans dropped
        while not done:
            n = len(steps)
            frames = {}
            for view, image in obs.images.items():
                name = f"images/{episode:05d}/{view}_{n:04d}.png"
                (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(out_dir / name), image)
                frames[view] = name
                gt = np.asarray(obs.ground_truth_px.get(view, np.zeros((0, 2))), float).reshape(-1, 2)
                if len(gt) >= 2:
                    h, w = image.shape[:2]
                    annotations.append(Annotation(name, w, h, gt, f"{int(obs.contrast)}-{target}-{config.wire}-"
                                                                 f"{episode}-{view}"))
            if config.forget_unfollowed is not None and unfollowed >= config.forget_unfollowed:
                # Label the state as it is, not the pull-back the policy never followed (see forget_plan).
                expert.forget_plan()
                unfollowed, forgotten = 0, forgotten + 1
            label = np.clip(np.asarray(expert.act(obs), float).reshape(2), -1.0, 1.0)
            if config.mode == "dagger":
                policy_action = np.asarray(agent.act(obs), float).reshape(2)
                last = getattr(agent, "last", None)
                if last is not None and last.curves_px:
                    for view in frames:
                        h, w = obs.images[view].shape[:2]
                        state_log.names.append(frames[view])
                        state_log.curves.append(resample_curve(last.curves_px[view]))
                        state_log.sizes.append((w, h))
                        state_log.eos.append(float(last.eos[view]))
                        state_log.valid.append(bool(last.valid[view]))
                        state_log.pooled.append(np.asarray(last.pooled[view], np.float32))
                # Focus the data where the policy fails (near the target): the expert drives the easy
                # approach, the policy takes over once the tip is within handover_mm of the target.
                handed_over = handed_over or obs.distance_to_target_mm < config.handover_mm
                act = label if (not handed_over or rng.random() < config.beta) else policy_action
            elif noisy:
                if n % config.noise_hold_steps == 0:
                    noise = rng.normal(0.0, config.noise_std, size=2)
                act = label + noise
            else:
                act = label
            act = np.clip(act, -1.0, 1.0)
            steps.append(DemoStep(float(obs.time_s), frames, (float(label[0]), float(label[1])),
                                  float(obs.inserted_mm), float(obs.rotation_deg), float(obs.tip_force_n),
                                  source=config.mode))
            executed.append([round(float(act[0]), 4), round(float(act[1]), 4)])
            inserted_before_mm = float(obs.inserted_mm)
            obs, done, info = env.step(act)
            moved_mm = float(obs.inserted_mm) - inserted_before_mm
            unfollowed = unfollowed + 1 if ignored_pull_back(label[0], moved_mm) else 0
        success = bool(info.success)
        meta = {
            "target_px": {v: np.asarray(p, float).tolist() for v, p in obs.target_px.items()},
            "route_px": {v: np.round(np.asarray(p, float), 2).tolist() for v, p in obs.route_px.items()},
            "source": config.mode,
            "executed_actions": executed,
            "reason": info.reason,
            "contrast": bool(obs.contrast),
            "noise_std": float(config.noise_std if noisy else 0.0),
            "beta": float(config.beta),
            "handover_mm": config.handover_mm,
            "forget_unfollowed": config.forget_unfollowed,
            "forgotten_plans": forgotten,
            "time_s": float(info.time_s),
        }
        write_episode(out_dir, DemoEpisode(episode, target, config.wire, success, steps, seed=int(seed), meta=meta))
        stats["episodes"] += 1
        stats["steps"] += len(steps)
        stats["success"] += int(success)
        stats["forgotten_plans"] += forgotten
        stats["reasons"][str(info.reason)] = stats["reasons"].get(str(info.reason), 0) + 1
        bar.set_postfix(success=f"{stats['success']}/{stats['episodes']}")
        log(f"episode {episode} seed {seed} {target}: {info.reason} after {len(steps)} steps "
            f"({time.monotonic() - start:.0f} s)")
        if (k + 1) % 5 == 0 or k + 1 == len(jobs):
            write_cvat(ann_path, annotations)
    bar.close()
    if state_log.names and shape_checkpoint_id:
        n = len(state_log.names)
        fresh = FrameStates({nm: i for i, nm in enumerate(state_log.names)},
                            np.asarray(state_log.curves, np.float32).reshape(n, CURVE_CACHE_POINTS, 2),
                            np.asarray(state_log.sizes, np.int32).reshape(n, 2), np.asarray(state_log.eos, np.float32),
                            np.asarray(state_log.valid, bool), np.stack(state_log.pooled))
        cache = out_dir / "cache" / f"states_{shape_checkpoint_id}.npz"
        merged = merge_states(FrameStates.load(cache), fresh) if cache.exists() else fresh
        merged.save(cache)
    stats["seconds"] = round(time.monotonic() - start, 1)
    (out_dir / f"collect_{config.mode}_{config.episode_offset}.json").write_text(json.dumps(stats, indent=1))
    return stats
