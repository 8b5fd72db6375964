"""`splineformer collect`: demonstrations for the navigation policy in the simulator (expert, DART, DAgger)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "collect",
        help="collect policy demonstrations in the simulator (expert, DART noise or DAgger), expert-labelled",
        description="Runs episodes on anatomy seeds range(FIRST, STOP) for each target and writes them as "
        "demonstrations in OUT; every visited state is labelled with the scripted expert's action (simulator "
        "ground truth). --mode dagger executes the learned policy's action instead.",
    )
    p.add_argument("out", type=Path)
    p.add_argument("--seeds", type=int, nargs=2, required=True, metavar=("FIRST", "STOP"),
                   help="anatomy seeds range(FIRST, STOP)")
    p.add_argument("--targets", nargs="+", default=["bca", "lcca"])
    p.add_argument("--mode", choices=("expert", "dart", "dagger"), default="dart")
    p.add_argument("--noise-std", type=float, default=0.4)
    p.add_argument("--beta", type=float, default=0.0)
    p.add_argument("--handover-mm", type=float, default=None,
                   help="dagger: the expert drives until the tip is this close (mm) to the target")
    p.add_argument("--forget-unfollowed", type=int, default=None, metavar="N",
                   help="dagger: after N pull-back labels in a row the policy did not follow, the expert forgets "
                        "its plan and labels the state afresh")
    p.add_argument("--episode-offset", type=int, default=0)
    p.add_argument("--policy", type=Path, default=None, help="dagger: spline policy checkpoint")
    p.add_argument("--shape-checkpoint", type=Path, default=None, help="dagger: shape model checkpoint")
    p.add_argument("--state", choices=("predicted", "gt"), default="predicted")
    p.add_argument("--rng-seed", type=int, default=0)
    p.set_defaults(handler=_collect)


def _collect(args: argparse.Namespace) -> int:
    import torch

    from model.policy.agents import SplineAgent, shape_checkpoint_id
    from model.policy.collect import CollectConfig, collect

    torch.set_num_threads(1)
    config = CollectConfig(seeds=tuple(range(*args.seeds)), targets=tuple(args.targets), mode=args.mode,
                           noise_std=args.noise_std, beta=args.beta, handover_mm=args.handover_mm,
                           forget_unfollowed=args.forget_unfollowed, episode_offset=args.episode_offset,
                           rng_seed=args.rng_seed)
    agent, checkpoint_id = None, None
    if args.mode == "dagger":
        agent = SplineAgent.load(args.policy, args.shape_checkpoint, state=args.state)
        if args.state == "predicted":
            checkpoint_id = shape_checkpoint_id(agent.predictor, args.shape_checkpoint)
    stats = collect(args.out, config, agent=agent, shape_checkpoint_id=checkpoint_id)
    print(json.dumps(stats))
    return 0
