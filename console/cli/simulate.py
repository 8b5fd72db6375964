"""`splineformer simulate`: a synthetic dataset (frames, one CVAT file, demonstrations) from expert episodes."""

from __future__ import annotations

import argparse
import json


def _csv(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="generate a synthetic dataset with expert demonstrations",
        description=(
            "Run scripted-expert episodes in the simulator and write bi-planar frames (PNG), one CVAT XML for "
            "all frames (tip first, exact ground truth) and one demonstration JSON per episode. Episode i uses "
            "anatomy seed SEED+i: keep training and test seed ranges apart."
        ),
    )
    p.add_argument("--out", required=True, help="dataset folder to create")
    p.add_argument("--episodes", type=int, required=True, help="number of episodes")
    p.add_argument("--targets", type=_csv, default=("bca", "lcca"), help="comma list of targets (bca,lcca,lsa)")
    p.add_argument("--wires", type=_csv, default=("angled", "straight"), help="comma list of wires")
    p.add_argument("--views", type=_csv, default=("ap", "lat"), help="comma list of views (ap,lat)")
    p.add_argument("--size", type=int, default=256, help="frame side in pixels (16..1024)")
    p.add_argument("--seed", type=int, default=0, help="first anatomy seed (episode i uses SEED+i)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (each runs whole episodes)")
    p.add_argument("--contrast", choices=("both", "on", "off"), default="both",
                   help="contrast in the vessels: alternate per episode, always, or never")
    p.add_argument("--every", type=int, default=1, help="render a frame pair every K control steps")
    p.add_argument("--max-steps", type=int, default=300, help="control steps per episode (0.1 s each)")
    p.add_argument("--policy", choices=("expert", "push"), default="expert",
                   help="who drives: the scripted expert, or 'push' (advance only; smoke tests)")
    p.add_argument("--realism", metavar="CONFIG", default=None,
                   help="render frames that cover real fluoroscopy (hardware/sim/fluoro/realistic.py): 'default' "
                        "or a JSON file of RealismConfig fields (random view poses, phantom or patient scenes, "
                        "distractors, imaging chain, no-wire frames); drawn at 1024 and area-reduced to --size")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    p.add_argument("--json", action="store_true", help="print one JSON summary instead of text")
    p.set_defaults(handler=_simulate)


def _simulate(args: argparse.Namespace) -> int:
    from hardware.sim.dataset import SimulateConfig, simulate

    config = SimulateConfig(
        out_dir=args.out, episodes=args.episodes, targets=args.targets, wires=args.wires, views=args.views,
        size_px=args.size, seed=args.seed, contrast=args.contrast, every=args.every, max_steps=args.max_steps,
        policy=args.policy, realism=args.realism,
    )
    summary = simulate(config, workers=args.workers, progress=not args.json, overwrite=args.overwrite)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"dataset          {summary['out_dir']}")
    print(f"anatomy seeds    {summary['anatomy_seeds'][0]}..{summary['anatomy_seeds'][1]}")
    print(f"episodes         {len(summary['episodes'])} (expert success {summary['success_rate']:.0%})")
    for e in summary["episodes"]:
        print(f"  {e['episode']:>5} seed {e['anatomy_seed']:<6} {e['target']:<5} {e['wire']:<8} "
              f"contrast {int(e['contrast'])}  {e['reason'] or '-':<10} {e['steps']:>4} steps "
              f"{e['annotated']:>4}/{e['frames']} frames annotated")
    print(f"frames           {summary['frames_written']} written, {summary['frames_annotated']} annotated "
          f"(tip out of view: {summary['frames_skipped']})")
    print(f"time             {summary['wall_s']:.1f} s wall, {summary['frames_per_s']} frames/s, "
          f"{args.workers} worker(s)")
    return 0
