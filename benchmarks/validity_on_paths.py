"""How often the console's image check calls the shipped shape model's predictions invalid along the spline
policy's own navigation paths, and how good those predictions were (sim: scored against the true wire).

    python -m benchmarks.validity_on_paths [--seeds 500000 500001 500002 500003] [--target bca] [--every 3] [--json]

The policy drives as in `splineformer navigate` (its predictor keeps the curve-only rule); every `--every`-th
step both planes also go through the predictor the console loads (image check on, the fast path). A prediction
is "good" with its tip within 3 px and its curve's median distance to the true wire within 1.5 px (256 px frames).
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np

GOOD_TIP_PX = 3.0
GOOD_CURVE_PX = 1.5


def score(prediction, truth_px: np.ndarray) -> tuple[float, float]:
    """(tip error px, median distance of the predicted curve to the true wire px)."""
    tip = float(np.linalg.norm(np.asarray(prediction.tip_px) - truth_px[0]))
    d = np.min(np.linalg.norm(np.asarray(prediction.curve_px)[:, None] - truth_px[None], axis=2), axis=1)
    return tip, float(np.median(d))


def run(seeds: list[int], target: str, every: int) -> dict:
    import torch

    from hardware.sim.env import NavigationEnv
    from hardware.sim.trials import env_config_for
    from model.policy.agents import make_agent
    from model.shape.predictor import ShapePredictor

    torch.set_num_threads(1)
    env = NavigationEnv(env_config_for(True, None))
    agent = make_agent("splineformer", env)
    console_predictor = ShapePredictor.load(None, fast=True)  # as the inference worker loads it
    rows = []
    for seed in seeds:
        obs = env.reset(seed=seed, target=target)
        agent.reset(target)
        for step in range(env.config.max_steps):
            if step % every == 0:
                for view, image in obs.images.items():
                    truth = np.asarray(obs.ground_truth_px[view])
                    if len(truth) >= 2:
                        p = console_predictor.predict(image, attention=False)
                        tip, curve = score(p, truth)
                        rows.append({"valid": bool(p.valid), "reason": p.reason.split("(")[0].strip(), "tip_px": tip,
                                     "curve_px": curve})
            obs, done, _ = env.step(agent.act(obs))
            if done:
                break
    good = [r for r in rows if r["tip_px"] <= GOOD_TIP_PX and r["curve_px"] <= GOOD_CURVE_PX]

    def spread(subset: list[dict], key: str) -> list[float]:
        return [round(float(v), 2) for v in np.percentile([r[key] for r in subset], [50, 90])] if subset else []

    valid = [r for r in rows if r["valid"]]
    invalid = [r for r in rows if not r["valid"]]
    return {"seeds": seeds, "target": target, "plane_frames": len(rows), "invalid": len(invalid),
            "invalid_reasons": dict(collections.Counter(r["reason"] for r in invalid)),
            "valid_tip_px_p50_p90": spread(valid, "tip_px"), "valid_curve_px_p50_p90": spread(valid, "curve_px"),
            "invalid_tip_px_p50_p90": spread(invalid, "tip_px"), "invalid_curve_px_p50_p90": spread(invalid, "curve_px"),
            "good": len(good), "good_called_invalid": sum(not r["valid"] for r in good)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.validity_on_paths", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[500000, 500001, 500002, 500003])
    parser.add_argument("--target", choices=("bca", "lcca"), default="bca")
    parser.add_argument("--every", type=int, default=3, help="check every N-th control step (default 3)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    out = run(args.seeds, args.target, max(1, args.every))
    print(json.dumps(out, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
