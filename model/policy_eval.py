"""Closed-loop trials of a navigation agent in the simulator, with the paper's metrics.

Used for development runs (`python -m model.policy_eval`) and DAgger bookkeeping; the reported table
comes from `splineformer navigate`. Metrics per trial: success, simulated time to target, tip path
length (mm), maximum tip force (N), share of steps with tip force <= 2 N.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

SAFE_FORCE_N = 2.0


@dataclass(frozen=True)
class TrialResult:
    trial: int
    seed: int
    target: str
    success: bool
    reason: str | None
    steps: int
    time_s: float
    path_length_mm: float
    max_force_n: float
    safe_steps: float
    wall_s: float


def run_trial(env, agent, *, trial: int, seed: int, target: str, wire: str = "angled", recorder=None,
              policy_name: str = "policy") -> TrialResult:
    start = time.monotonic()
    obs = env.reset(seed=seed, target=target, wire=wire)
    agent.reset(target, wire)
    if recorder is not None:
        recorder.begin(trial, policy=policy_name, target=target, seed=seed, wire=wire)
    tips = [np.asarray(obs.tip_mm, float)]
    forces = []
    done, info, step = False, None, 0
    while not done:
        action = agent.act(obs)
        if recorder is not None:
            recorder.log_step(step, float(obs.time_s), obs, action, getattr(agent, "last", None))
        obs, done, info = env.step(action)
        tips.append(np.asarray(obs.tip_mm, float))
        forces.append(float(info.tip_force_n))
        step += 1
    if recorder is not None:
        recorder.end(success=bool(info.success), steps=step, time_s=float(info.time_s))
    path = float(np.linalg.norm(np.diff(np.stack(tips), axis=0), axis=1).sum())
    forces_arr = np.asarray(forces)
    return TrialResult(trial, int(seed), target, bool(info.success), info.reason, step, float(info.time_s), path,
                       float(forces_arr.max(initial=0.0)), float(np.mean(forces_arr <= SAFE_FORCE_N)),
                       round(time.monotonic() - start, 1))


def summarise(results: list[TrialResult]) -> dict:
    ok = [r for r in results if r.success]
    times = np.array([r.time_s for r in ok])
    return {
        "trials": len(results),
        "success_rate": float(np.mean([r.success for r in results])) if results else 0.0,
        "time_s": {"mean": float(times.mean()) if len(ok) else None, "std": float(times.std()) if len(ok) else None},
        "path_length_mm": float(np.mean([r.path_length_mm for r in results])) if results else None,
        "max_force_n": float(np.max([r.max_force_n for r in results])) if results else None,
        "safe_steps": float(np.mean([r.safe_steps for r in results])) if results else None,
        "reasons": {str(k): sum(r.reason == k for r in results) for k in {r.reason for r in results}},
    }


PAPER_ROWS = [  # DESIGN.md section 9 (real robot, 20 trials per target)
    ("expert teleoperation (paper)", "100", "32.1 +- 9.1", "100", "25.0 +- 6.7"),
    ("GAIL-PPO (paper)", "69.4", "52.1 +- 9.9", "72.2", "76.5 +- 24.1"),
    ("behaviour cloning (paper)", "5.6", "> 200", "-", "-"),
    ("SplineFormer (paper)", "50.0", "150 +- 45.6", "0", "-"),
]


def _fmt_time(summary: dict | None) -> str:
    if not summary or summary.get("time_s", {}).get("mean") is None:
        return "-"
    return f"{summary['time_s']['mean']:.1f} +- {summary['time_s']['std']:.1f}"


def _fmt(value, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)


def markdown_table(summaries: dict[tuple[str, str], dict]) -> str:
    """Paper-style table. summaries: (policy, target) -> summarise() output (+ "trials")."""
    lines = ["| method | BCA success % | BCA time (s) | LCCA success % | LCCA time (s) |", "|---|---|---|---|---|"]
    lines += ["| " + " | ".join(row) + " |" for row in PAPER_ROWS]
    for policy in sorted({p for p, _ in summaries}):
        b, c = summaries.get((policy, "bca")), summaries.get((policy, "lcca"))
        cells = [f"{policy} (sim, ours)"]
        for s in (b, c):
            cells += ["-" if s is None else f"{100 * s['success_rate']:.0f} ({s['trials']} trials)", _fmt_time(s)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| method | target | trials | success % | time (s) | path length (mm) | max tip force (N) | "
              "steps with force <= 2 N |", "|---|---|---|---|---|---|---|---|"]
    for (policy, target), s in sorted(summaries.items()):
        lines.append(f"| {policy} | {target} | {s['trials']} | {100 * s['success_rate']:.0f} | {_fmt_time(s)} | "
                     f"{_fmt(s.get('path_length_mm'))} | {_fmt(s.get('max_force_n'), '.2f')} | "
                     f"{_fmt(None if s.get('safe_steps') is None else 100 * s['safe_steps'], '.1f')} % |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """`python -m model.policy_eval --policy splineformer|image-bc|expert --target bca --trials N --seed S`."""
    import argparse

    import torch

    from hardware.sim.env import EnvConfig, NavigationEnv

    p = argparse.ArgumentParser(prog="python -m model.policy_eval", description=main.__doc__)
    p.add_argument("--policy", choices=("splineformer", "image-bc", "expert"), required=True)
    p.add_argument("--target", default="bca")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=500000, help="first anatomy seed (trial i uses seed + i)")
    p.add_argument("--policy-checkpoint", type=Path, default=None)
    p.add_argument("--checkpoint", type=Path, default=None, help="shape model checkpoint")
    p.add_argument("--state", choices=("predicted", "gt"), default="predicted")
    p.add_argument("--record", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None, help="write the per-trial results JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    env = NavigationEnv(EnvConfig())
    if args.policy == "expert":
        from hardware.sim.expert import ScriptedExpert

        agent = ScriptedExpert(env)
    elif args.policy == "splineformer":
        from model.policy_agents import SplineAgent

        agent = SplineAgent.load(args.policy_checkpoint, args.checkpoint, state=args.state)
    else:
        from model.policy_agents import ImageBCAgent

        agent = ImageBCAgent.load(args.policy_checkpoint)
    recorder = None
    if args.record is not None:
        from model.policy_recording import TrialRecorder

        recorder = TrialRecorder(args.record, every_n_steps=2)
    results = []
    for i in range(args.trials):
        r = run_trial(env, agent, trial=i, seed=args.seed + i, target=args.target, recorder=recorder,
                      policy_name=args.policy)
        results.append(r)
        print(json.dumps(asdict(r)), flush=True)
    summary = {"policy": args.policy, "target": args.target, "seed": args.seed, "state": args.state,
               **summarise(results)}
    if args.out is not None:
        args.out.write_text(json.dumps({"summary": summary, "trials": [asdict(r) for r in results]}, indent=1))
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
