"""Closed-loop navigation trials in the simulator and their summary table (CathSim-style metrics).

Policies implement the `Policy` protocol; `POLICIES` maps a `--policy` name to a factory taking the parsed
command-line arguments and the environment. Other areas register theirs with `register_policy`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np

from hardware.sim.env import EnvConfig, NavigationEnv


class Policy(Protocol):
    def reset(self, target: str, wire: str) -> None: ...

    def act(self, observation) -> np.ndarray:  # -> (2,) in [-1, 1]
        ...


@dataclass(frozen=True)
class PolicySpec:
    factory: Callable[[argparse.Namespace, NavigationEnv], Policy]
    needs_images: bool  # False: the environment runs with rendering off (much faster)


def _expert_factory(args: argparse.Namespace, env: NavigationEnv) -> Policy:
    from hardware.sim.expert import ScriptedExpert

    return ScriptedExpert(env)


POLICIES: dict[str, PolicySpec] = {"expert": PolicySpec(_expert_factory, needs_images=False)}


def register_policy(name: str, factory: Callable[[argparse.Namespace, NavigationEnv], Policy], *, needs_images: bool = True) -> None:
    """Add a policy to `splineformer navigate --policy NAME`."""
    POLICIES[name] = PolicySpec(factory, needs_images)


@dataclass(frozen=True)
class TrialResult:
    seed: int
    target: str
    wire: str
    success: bool
    reason: str | None
    time_s: float  # simulated seconds until the episode ended
    steps: int
    path_length_mm: float  # length of the tip's path
    max_force_n: float  # max tip contact force over the episode
    safe_steps: float  # share of steps with tip force <= 2 N


def run_trial(env: NavigationEnv, policy: Policy, seed: int, target: str, wire: str, safe_force_n: float = 2.0) -> TrialResult:
    obs = env.reset(seed=seed, target=target, wire=wire)
    policy.reset(target, wire)
    forces = []
    info = None
    while True:
        obs, done, info = env.step(policy.act(obs))
        forces.append(info.tip_force_n)
        if done:
            break
    path = env.tip_path_mm
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0
    forces_arr = np.asarray(forces)
    return TrialResult(
        seed=seed,
        target=target,
        wire=wire,
        success=bool(info.success),
        reason=info.reason,
        time_s=float(info.time_s),
        steps=int(info.step),
        path_length_mm=length,
        max_force_n=float(forces_arr.max()) if len(forces_arr) else 0.0,
        safe_steps=float(np.mean(forces_arr <= safe_force_n)) if len(forces_arr) else 1.0,
    )


def summarize(results: list[TrialResult], policy: str) -> dict:
    """One JSON-ready object: success rate (0..1), time to target (successes only), path length, force, safety."""
    times = np.array([r.time_s for r in results if r.success])
    lengths = np.array([r.path_length_mm for r in results])
    forces = np.array([r.max_force_n for r in results])
    safe = np.array([r.safe_steps for r in results])

    def stats(values: np.ndarray) -> dict:
        if len(values) == 0:
            return {"mean": None, "std": None}
        return {"mean": float(values.mean()), "std": float(values.std())}

    reasons: dict[str, int] = {}
    for r in results:
        reasons[str(r.reason)] = reasons.get(str(r.reason), 0) + 1
    return {
        "policy": policy,
        "target": results[0].target if results else None,
        "wire": results[0].wire if results else None,
        "trials": len(results),
        "successes": int(sum(r.success for r in results)),
        "success_rate": float(np.mean([r.success for r in results])) if results else 0.0,
        "time_s": stats(times),
        "path_length_mm": stats(lengths),
        "max_force_n": stats(forces),
        "safe_steps": float(safe.mean()) if len(safe) else None,
        "end_reasons": reasons,
        "episodes": [asdict(r) for r in results],
    }


def format_table(summary: dict) -> str:
    def pm(stat: dict, fmt: str) -> str:
        if stat["mean"] is None:
            return "-"
        return f"{stat['mean']:{fmt}} +- {stat['std']:{fmt}}"

    rows = [
        ("policy", summary["policy"]),
        ("target", summary["target"]),
        ("wire", summary["wire"]),
        ("trials", str(summary["trials"])),
        ("success", f"{100.0 * summary['success_rate']:.1f} % ({summary['successes']}/{summary['trials']})"),
        ("time to target (s, simulated)", pm(summary["time_s"], ".1f")),
        ("path length (mm)", pm(summary["path_length_mm"], ".0f")),
        ("max tip force (N)", pm(summary["max_force_n"], ".2f")),
        ("steps with force <= 2 N", "-" if summary["safe_steps"] is None else f"{100.0 * summary['safe_steps']:.1f} %"),
        ("end reasons", ", ".join(f"{k}: {v}" for k, v in sorted(summary["end_reasons"].items()))),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def env_config_for(spec: PolicySpec, max_steps: int | None) -> EnvConfig:
    kwargs = {"render": spec.needs_images}
    if max_steps is not None:
        kwargs["max_steps"] = int(max_steps)
    return EnvConfig(**kwargs)
