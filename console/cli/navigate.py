"""`splineformer navigate`: closed-loop navigation trials in the simulator, success table."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

MARKS = ("simulator", "operator", "target-only")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "navigate",
        help="closed-loop navigation trials in the simulator (success rate, time to target, force)",
        description="Runs N trials on anatomies drawn from --seed on (trial i uses anatomy seed S+i) and prints "
        "success rate, simulated time to target (successes only), tip path length, max tip force and the share "
        "of steps with tip force <= 2 N.",
    )
    p.add_argument("--policy", default="expert",
                   help="expert (scripted, reads simulator ground truth), splineformer (shape model + spline policy) "
                   "or image-bc (image-only baseline); default expert")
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
    p.add_argument("--state", choices=("predicted", "gt"), default="predicted",
                   help="--policy splineformer: its spline state from the shape model (default) or, for development "
                   "only, the simulator's ground-truth wire (then a simulator result with ground truth in the loop)")
    p.add_argument("--marks", choices=MARKS, default="simulator",
                   help="the target site and route the policy reads: the simulator's exact ones (default), a "
                   "simulated operator's clicks (hardware/sim/operator_marks.py: a few waypoints per view, a few "
                   "pixels off, the target near the site), or target-only (no route: a policy with route "
                   "features refuses); drawn per trial from its anatomy seed")
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="write one Rerun recording (.rrd) per trial to DIR (frames, predicted spline, actions)")
    p.set_defaults(handler=_navigate)


def _navigate(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from tqdm import tqdm

    from hardware.sim.env import NavigationEnv
    from hardware.sim.operator_marks import OperatorMarks
    from hardware.sim.trials import env_config_for, format_table, run_trial, summarize
    from model.policy.agents import AGENT_NEEDS_IMAGES, make_agent

    if args.policy not in AGENT_NEEDS_IMAGES:
        raise ValueError(f"unknown policy {args.policy!r}; choose from {', '.join(sorted(AGENT_NEEDS_IMAGES))}")
    if args.trials < 1:
        raise ValueError("--trials must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError("--max-steps must be >= 1")
    if args.policy == "expert" and args.marks != "simulator":
        raise ValueError(f"--marks {args.marks} needs a learned policy: the expert reads the simulator's ground "
                         "truth and ignores any marks")
    config = env_config_for(AGENT_NEEDS_IMAGES[args.policy], args.max_steps)
    if args.record is not None and not config.render:
        config = replace(config, render=True)  # recordings show the frames
    env = NavigationEnv(config)
    if args.policy != "expert":
        import torch

        torch.set_num_threads(1)
    agent = make_agent(args.policy, env, policy_checkpoint=args.policy_checkpoint, shape_checkpoint=args.checkpoint,
                       state=args.state)
    recorder = None
    if args.record is not None:
        from model.policy.recording import TrialRecorder

        recorder = TrialRecorder(args.record, every_n_steps=2)
    results = []
    bar = tqdm(range(args.trials), desc=f"navigate {args.policy} -> {args.target} ({args.marks} marks)", unit="trial",
               file=sys.stderr)
    for i in bar:
        marks = None if args.marks == "simulator" else OperatorMarks(args.seed + i,
                                                                      target_only=args.marks == "target-only")
        results.append(run_trial(env, agent, seed=args.seed + i, target=args.target, wire=args.wire, recorder=recorder,
                                 trial=i, policy_name=args.policy, marks=marks))
        bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
    summary = summarize(results, args.policy)
    summary["marks"] = args.marks
    if args.policy != "expert" and args.state == "gt":
        summary["state"] = "gt"
    print(json.dumps(summary) if args.json else format_table(summary))
    return 0
