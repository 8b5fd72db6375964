"""`splineformer train-policy`: behaviour cloning of the navigation policy from demonstration folders."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from common.errors import CommandError

KINDS = ("splineformer", "image-bc")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train-policy",
        help="train the navigation policy (spline state or image-only baseline) from demonstrations",
        description="Behaviour cloning from DIR/demonstrations/episode_*.json (+ DIR/images). The spline policy "
        "is trained on the shape model's own predictions for every frame (computed once, cached in DIR/cache/).",
    )
    p.add_argument("--data", type=Path, nargs="+", required=True, metavar="DIR", help="demonstration folders")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="shape model checkpoint (default: the one shipped in static/)")
    p.add_argument("--out", type=Path, required=True, metavar="RUN_DIR", help="where policy.* and logs go")
    p.add_argument("--kind", choices=KINDS, default="splineformer", help="policy kind (default splineformer)")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--val-fraction", type=float, default=0.1, help="share of anatomy seeds held out")
    p.add_argument("--no-pooled", action="store_true", help="spline policy: do not use pooled encoder features")
    p.add_argument("--state", choices=("predicted", "gt"), default="predicted",
                   help="spline state source: the shape model's predictions (default) or, for pipeline "
                   "development only, the simulator's ground truth from annotations.xml")
    p.add_argument("--frame-stride", type=int, default=1,
                   help="train on every N-th step of each episode (fewer shape-model predictions to compute)")
    p.add_argument("--mix-gt", action="store_true",
                   help="spline policy: add the ground-truth state of every frame to the predicted-state samples "
                   "(more data, robustness to the shape model's errors; implies --no-pooled)")
    p.add_argument("--hidden", type=int, default=None, help="spline policy: MLP width (default PolicyConfig.hidden)")
    p.add_argument("--layers", type=int, default=None, help="spline policy: hidden layers (default PolicyConfig.layers)")
    p.add_argument("--dropout", type=float, default=None, help="spline policy: dropout (default PolicyConfig.dropout)")
    p.add_argument("--route", action="store_true",
                   help="spline policy: also read where the tip is relative to the planned route (needs the route "
                        "in each episode's meta or a simulator seed; the console gets it from the source)")
    p.add_argument("--marks", choices=("simulator", "operator", "both"), default="simulator",
                   help="spline policy with --route: train on the episodes' own (simulator) marks, on a simulated "
                   "operator's marks instead (hardware/sim/operator_marks.py, --operator-copies per episode), or on "
                   "both (default simulator)")
    p.add_argument("--operator-copies", type=int, default=2, metavar="N",
                   help="with --marks operator|both: each episode N times, each with its own operator's marks")
    p.add_argument("--progress", action="store_true",
                   help="spline policy: also read how long since the wire last got deeper (robot encoders), so a "
                        "stalled approach can be told from a fresh one")
    p.add_argument("--drop-unfollowed-retreats", type=int, default=0, metavar="K",
                   help="spline policy: leave out pull-back labels the driver had not followed for K steps in a "
                        "row (DAgger: the expert's memory of a re-approach the policy never made; 0 keeps all)")
    p.add_argument("--image-px", type=int, default=96, help="image-bc: frame size fed to the CNN")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(handler=run)

    c = subparsers.add_parser(
        "combine-policies",
        help="join spline policies trained apart into one ensemble checkpoint (averaged action probabilities)",
        description="Every member must read the same state (same policy config, dropout aside) from the same "
        "shape model; train them with train-policy and different --seed or data.",
    )
    c.add_argument("members", type=Path, nargs="+", metavar="POLICY", help="member checkpoints (path/policy)")
    c.add_argument("--out", type=Path, required=True, metavar="PATH", help="ensemble checkpoint (path/name)")
    c.add_argument("--note", default="", help="free text kept in the checkpoint's meta")
    c.set_defaults(handler=run_combine)


def run_combine(args: argparse.Namespace) -> int:
    from model.policy.spline_policy import SplinePolicy, combine_policies

    try:
        members = [SplinePolicy.load(path) for path in args.members]
        policy = combine_policies(members, note=args.note)
    except (FileNotFoundError, ValueError) as error:
        raise CommandError(str(error)) from error
    weights = policy.save(args.out)
    print(f"ensemble of {policy.config.ensemble} policies -> {weights}")
    return 0


def run(args: argparse.Namespace) -> int:
    import torch

    from model.policy.train import TrainConfig

    torch.set_num_threads(max(1, args.threads))
    args.out.mkdir(parents=True, exist_ok=True)
    train = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.lr,
                        val_fraction=args.val_fraction, seed=args.seed)
    log_file = open(args.out / "train.log", "a")  # noqa: SIM115

    def log(message: str) -> None:
        log_file.write(message + "\n")
        log_file.flush()

    try:
        summary = _train_spline(args, train, log) if args.kind == "splineformer" else _train_image(args, train, log)
    finally:
        log_file.close()
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary))
    else:
        last = summary["history"][-1] if summary["history"] else {}
        print(f"policy {summary['checkpoint']}: {summary['train_steps']} training steps, "
              f"{summary['val_steps']} validation steps, best epoch {summary['best_epoch']} "
              f"val loss {_fmt_loss(summary['best_val_loss'])} (last epoch train {last.get('train_loss', float('nan')):.4f})")
    return 0


def _fmt_loss(value) -> str:
    """A loss for the console line; "-" when there was no validation set (--val-fraction 0)."""
    return "-" if value is None or value != value else f"{value:.4f}"


def _train_spline(args, train, log) -> dict:
    from model.policy.config import PolicyConfig
    from model.policy.episodes import load_episode_records
    from model.policy.frame_states import cached_states
    from model.policy.samples import build_policy_arrays, concat_arrays, unfollowed_retreat_steps
    from model.policy.train import train_spline_policy

    base = PolicyConfig()
    records = load_episode_records(args.data, base.views)
    predictor, checkpoint_id = (None, "gt") if args.state == "gt" else load_shape_model(args.checkpoint)
    if args.state == "gt":
        print("train-policy: WARNING --state gt trains on ground truth; for development only", file=sys.stderr)
    states = cached_states(records, base.views, state=args.state, predictor=predictor, checkpoint_id=checkpoint_id,
                           stride=args.frame_stride)
    pooled_dim = 0
    if not args.no_pooled and not args.mix_gt and args.state == "predicted":
        first = next(iter(states.values()))
        pooled_dim = 0 if first.pooled is None else int(first.pooled.shape[1])
    overrides = {k: getattr(args, k) for k in ("hidden", "layers", "dropout") if getattr(args, k, None) is not None}
    config = PolicyConfig(pooled_dim=pooled_dim, route_features=bool(getattr(args, "route", False)),
                          progress_features=bool(getattr(args, "progress", False)), **overrides)
    records = _with_marks(args, records, states)
    drop = args.drop_unfollowed_retreats
    left_out = [unfollowed_retreat_steps(r, drop) for r in records]  # (empty sets when drop < 1)
    arrays = build_policy_arrays(records, states, config, stride=args.frame_stride, leave_out=left_out)
    if args.mix_gt and args.state == "predicted":
        gt_states = cached_states(records, base.views, state="gt")
        arrays = concat_arrays(arrays, build_policy_arrays(records, gt_states, config, leave_out=left_out))
    meta = _meta(args, records, checkpoint_id)
    if drop > 0:
        meta["drop_unfollowed_retreats"] = drop
        meta["dropped_labels"] = sum(len(steps) for steps in left_out)
    policy, info = train_spline_policy(arrays, config, train, out_dir=args.out, meta=meta, log=log)
    return _summary(args, policy, info)


def _train_image(args, train, log) -> dict:
    from model.policy.episodes import load_episode_records
    from model.policy.image_bc import ImageBCConfig
    from model.policy.samples import build_image_arrays
    from model.policy.train import train_image_bc

    config = ImageBCConfig(image_px=args.image_px)
    records = load_episode_records(args.data, config.views)
    frames, side, actions, seeds = build_image_arrays(records, config)
    meta = _meta(args, records, None)
    policy, info = train_image_bc(frames, side, actions, seeds, config, train, out_dir=args.out, meta=meta, log=log)
    return _summary(args, policy, info)


def load_shape_model(checkpoint: Path | None):
    """(predictor, short checkpoint id) — the id keys the prediction cache."""
    from model.policy.agents import shape_checkpoint_id
    from model.shape.predictor import ShapePredictor

    predictor = ShapePredictor.load(checkpoint)
    return predictor, shape_checkpoint_id(predictor, checkpoint)


def _with_marks(args, records: list, states: dict) -> list:
    """The episodes as --marks asks: their own marks, a simulated operator's, or both."""
    marks = getattr(args, "marks", "simulator")
    if marks == "simulator":
        return records
    if not getattr(args, "route", False):
        raise ValueError("--marks operator|both trains on routes an operator drew: it needs --route")
    if args.operator_copies < 1:
        raise ValueError("--operator-copies must be >= 1")
    from hardware.sim.operator_marks import with_operator_marks

    def sizes(record) -> dict:
        fs = states[record.folder]
        first = record.steps[0].frame_names
        return {v: tuple(int(n) for n in fs.sizes[fs.index[name]]) for v, name in first.items()}

    operator = with_operator_marks(records, sizes, args.operator_copies)
    if not operator:
        raise ValueError("--marks operator: no episode has a planned route in every plane to click along")
    return operator if marks == "operator" else records + operator


def _meta(args, records, checkpoint_id) -> dict:
    seeds = sorted({r.seed for r in records if r.seed is not None})
    sources: dict[str, int] = {}
    for r in records:
        sources[r.source] = sources.get(r.source, 0) + 1
    return {
        "kind": args.kind,
        "data": [str(d) for d in args.data],
        "episodes": len(records),
        "steps": sum(len(r.steps) for r in records),
        "episode_sources": sources,
        "anatomy_seeds": {"min": seeds[0] if seeds else None, "max": seeds[-1] if seeds else None,
                          "count": len(seeds)},
        "targets": sorted({r.target for r in records}),
        "state": getattr(args, "state", "predicted") if args.kind == "splineformer" else "raw frames",
        "shape_checkpoint_id": checkpoint_id,
        "shape_checkpoint": None if args.checkpoint is None else str(args.checkpoint),
        "train_seed": args.seed,
        "epochs": args.epochs,
        "frame_stride": getattr(args, "frame_stride", 1),
        "mix_gt": bool(getattr(args, "mix_gt", False)),
        "marks": getattr(args, "marks", "simulator"),
    }


def _summary(args, policy, info) -> dict:
    return {
        "kind": args.kind,
        "checkpoint": str(args.out / "policy.safetensors"),
        "train_steps": info["train_steps"],
        "val_steps": info["val_steps"],
        "best_epoch": policy.meta.get("epoch"),
        "best_val_loss": policy.meta.get("val_loss"),
        "train_seconds": policy.meta.get("train_seconds"),
        "history": info["history"],
    }
