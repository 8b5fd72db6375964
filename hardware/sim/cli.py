"""`splineformer navigate`: closed-loop navigation trials in the simulator, success table."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "navigate",
        help="closed-loop navigation trials in the simulator (success rate, time to target, force)",
        description="Runs N trials on anatomies drawn from --seed on (trial i uses anatomy seed S+i) and prints "
        "success rate, simulated time to target (successes only), tip path length, max tip force and the share "
        "of steps with tip force <= 2 N.",
    )
    p.add_argument("--policy", default="expert", help="policy name (default expert; see hardware/sim/trials.py POLICIES)")
    p.add_argument("--target", choices=("bca", "lcca", "lsa"), default="bca", help="target branch")
    p.add_argument("--trials", type=int, default=20, help="number of trials (default 20)")
    p.add_argument("--seed", type=int, default=1000, help="first anatomy seed (default 1000)")
    p.add_argument("--wire", choices=("angled", "straight"), default="angled", help="guidewire (default angled)")
    p.add_argument("--max-steps", type=int, default=None, help="control steps per trial (default: EnvConfig.max_steps)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--policy-checkpoint", type=Path, default=None,
                   help="learned policy checkpoint (default: the one shipped in static/)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="shape model checkpoint for --policy splineformer (default: the one shipped in static/)")
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="write one Rerun recording (.rrd) per trial to DIR (frames, predicted spline, actions)")
    p.set_defaults(handler=_navigate)


def _navigate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from hardware.sim.env import NavigationEnv
    from hardware.sim.trials import POLICIES, env_config_for, format_table, run_trial, summarize

    _load_plugins()
    if args.policy not in POLICIES:
        raise ValueError(f"unknown policy {args.policy!r}; choose from {', '.join(sorted(POLICIES))}")
    if args.trials < 1:
        raise ValueError("--trials must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError("--max-steps must be >= 1")
    spec = POLICIES[args.policy]
    config = env_config_for(spec, args.max_steps)
    if args.record is not None and not config.render:
        from dataclasses import replace

        config = replace(config, render=True)  # recordings show the frames
    env = NavigationEnv(config)
    policy = spec.factory(args, env)
    if args.record is not None:
        from model.policy_recording import RecordingPolicy

        policy = RecordingPolicy(policy, args.record, name=args.policy, first_seed=args.seed)
    results = []
    bar = tqdm(range(args.trials), desc=f"navigate {args.policy} -> {args.target}", unit="trial", file=sys.stderr)
    for i in bar:
        result = run_trial(env, policy, seed=args.seed + i, target=args.target, wire=args.wire)
        if args.record is not None:
            policy.finish(success=result.success, steps=result.steps, time_s=result.time_s)
        results.append(result)
        done = sum(r.success for r in results)
        bar.set_postfix(success=f"{done}/{len(results)}")
    summary = summarize(results, args.policy)
    print(json.dumps(summary) if args.json else format_table(summary))
    return 0


def _load_plugins() -> None:
    """Let other areas add policies (e.g. model.policy_agents registering "splineformer" and "image-bc")."""
    import importlib

    for name in ("model.navigate_policies",):
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as error:
            if error.name != name:
                raise
