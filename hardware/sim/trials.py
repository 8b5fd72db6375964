"""Closed-loop navigation trials in the simulator and their summary table (CathSim-style metrics).

The one trial runner: `splineformer navigate`, the tests and development runs use it for every agent
(common.agent.Agent: the scripted expert and the learned policies alike). Per trial: success, simulated
time to target, tip path length (mm), maximum tip force (N), share of steps with tip force <= 2 N.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from common.agent import AgentRefusal
from hardware.sim.env import EnvConfig, NavigationEnv

SAFE_FORCE_N = 2.0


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
    wall_s: float = 0.0  # wall-clock seconds the trial took


def run_trial(env: NavigationEnv, agent, seed: int, target: str, wire: str, *, recorder=None, trial: int = 0,
              policy_name: str = "policy", safe_force_n: float = SAFE_FORCE_N, marks=None) -> TrialResult:
    """One episode of `agent` on anatomy `seed`. `recorder` (model.policy.recording.TrialRecorder or any
    object with begin/log_step/end) writes it as a Rerun recording. `marks` (observation -> observation, e.g.
    hardware.sim.operator_marks.OperatorMarks) replaces the simulator's exact marks before the agent and the
    recorder see them. An agent that refuses (common.agent.AgentRefusal) ends the trial as a failure, with
    reason "refused: <why>"."""
    start = time.monotonic()
    observe = marks or (lambda o: o)
    obs = observe(env.reset(seed=seed, target=target, wire=wire))
    agent.reset(target, wire)
    if recorder is not None:
        recorder.begin(trial, policy=policy_name, target=target, seed=seed, wire=wire)
    forces = []
    step = 0
    while True:
        try:
            action = agent.act(obs)
        except AgentRefusal as why:
            reason = f"refused: {why}"
            break
        if recorder is not None:
            recorder.log_step(step, float(obs.time_s), obs, action, getattr(agent, "last", None))
        obs, done, info = env.step(action)
        obs = observe(obs)
        forces.append(info.tip_force_n)
        step += 1
        if done:
            reason = info.reason
            break
    success = reason == "success"
    if recorder is not None:
        recorder.end(success=success, steps=env.steps, time_s=float(obs.time_s))
    path = env.tip_path_mm
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0
    forces_arr = np.asarray(forces)
    return TrialResult(
        seed=seed,
        target=target,
        wire=wire,
        success=success,
        reason=reason,
        time_s=float(obs.time_s),
        steps=env.steps,
        path_length_mm=length,
        max_force_n=float(forces_arr.max()) if len(forces_arr) else 0.0,
        safe_steps=float(np.mean(forces_arr <= safe_force_n)) if len(forces_arr) else 1.0,
        wall_s=round(time.monotonic() - start, 1),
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
        ("marks", summary.get("marks", "simulator")),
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


def env_config_for(needs_images: bool, max_steps: int | None) -> EnvConfig:
    kwargs = {"render": needs_images}
    if max_steps is not None:
        kwargs["max_steps"] = int(max_steps)
    return EnvConfig(**kwargs)
