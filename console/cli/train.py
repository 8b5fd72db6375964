"""`splineformer train`: train the shape model (or the U-Net baseline) on CVAT datasets."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train the shape model (SplineFormer, or the U-Net baseline with --model unet)",
        description="Train on one or more dataset folders (DIR/annotations.xml + images). Saves best/last "
        "checkpoints (safetensors + JSON) in RUN_DIR, validates each epoch, resumes with --resume.",
    )
    parser.add_argument("--data", nargs="+", metavar="DIR", help="dataset folder(s); optional with --resume")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder for checkpoints and logs")
    parser.add_argument("--config", choices=["small", "paper", "real"], default="small",
                        help="SplineFormer preset (default small; real: 512 px, conv stem, wire head, for X-ray frames)")
    parser.add_argument("--model", choices=["splineformer", "unet"], default="splineformer", help="network to train")
    parser.add_argument("--epochs", type=int, default=None, help="epochs in total (default 8)")
    parser.add_argument("--batch-size", type=int, default=None, help="frames per step (default 32)")
    parser.add_argument("--lr", type=float, default=None, help="peak learning rate (default 5e-4)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    parser.add_argument("--warmup-steps", type=int, default=None, help="linear warmup steps (default 300)")
    parser.add_argument("--val-fraction", type=float, default=None, help="share of videos held out (default 0.05)")
    parser.add_argument("--save-every-min", type=float, default=None, help="checkpoint interval in minutes (default 3)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default 2)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE",
        help="override a network config field, e.g. --set d_model=96 (repeatable)",
    )
    parser.add_argument("--token-noise-px", type=float, default=None,
                        help="random-walk noise on teacher-forced input tokens, px (default 0)")
    parser.add_argument("--control-spacing-px", type=float, default=None,
                        help="spline targets: one control point per this much arc length, px (default: tolerance only)")
    parser.add_argument("--augment", choices=["auto", "none", "photometric", "real"], default=None,
                        help="frame augmentation: photometric (gain, offset, noise), real (also gamma, blur, 90-degree "
                        "rotations and flips), none; auto (default) = real for a model with a wire head")
    parser.add_argument("--parts", choices=["all", "wire"], default=None,
                        help="all (default): the whole network; wire: the tip CNN alone (tip heatmap and wire map of "
                        "the real preset, about half the time a step)")
    parser.add_argument("--loss", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a loss weight (model/shape/loss.py LossWeights), e.g. --loss lambda_wire=5")
    parser.add_argument("--grad-clip", type=float, default=None, help="gradient norm clip (default 1)")
    parser.add_argument("--stop-after", type=int, default=None, metavar="N",
                        help="end after N epochs of the --epochs schedule (--resume goes on with it)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.safetensors")
    parser.add_argument("--init", metavar="CKPT", help="start from these weights (fine-tuning; new schedule)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run)


def _parse_overrides(items: list[str]) -> dict:
    overrides = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set and --loss expect FIELD=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    return overrides


def run(args: argparse.Namespace) -> int:
    from model.shape.train import TrainConfig, train

    out = Path(args.out)
    base: dict = {}
    if args.resume:
        last = out / "last.json"
        if not last.is_file():
            raise FileNotFoundError(f"cannot resume: {last} not found")
        base = json.loads(last.read_text()).get("meta", {}).get("train_config", {})
    elif not args.data:
        raise ValueError("--data is required (unless --resume)")
    values = {
        "data_dirs": tuple(args.data) if args.data else tuple(base.get("data_dirs", ())),
        "out_dir": str(out),
        "model": args.model if not base else base.get("model", args.model),
        "preset": args.config if not base else base.get("preset", args.config),
        "overrides": {**base.get("overrides", {}), **_parse_overrides(args.set)},
        "loss": {**base.get("loss", {}), **_parse_overrides(args.loss)},
    }
    for name, arg in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr), ("seed", args.seed),
                      ("warmup_steps", args.warmup_steps),
                      ("val_fraction", args.val_fraction), ("save_every_min", args.save_every_min),
                      ("num_threads", args.threads), ("token_noise_px", args.token_noise_px),
                      ("control_spacing_px", args.control_spacing_px), ("augment", args.augment),
                      ("parts", args.parts), ("grad_clip", args.grad_clip)):
        if arg is not None:
            values[name] = arg
        elif name in base:
            values[name] = base[name]
    for name in ("weight_decay", "val_frames"):
        if name in base:
            values[name] = base[name]
    for folder in values["data_dirs"]:
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"dataset folder {folder} not found")
    if args.init and args.resume:
        raise ValueError("--init and --resume exclude each other")
    if args.stop_after is not None and args.stop_after < 1:
        raise ValueError(f"--stop-after must be >= 1, got {args.stop_after}")
    summary = train(TrainConfig(**values), resume=args.resume, progress=not args.no_progress, init=args.init,
                    stop_after_epochs=args.stop_after)
    print_summary(summary)
    return 0


def print_summary(summary: dict | None) -> None:
    """The final validation of a training run, one JSON line (train and finetune)."""
    if summary:
        keys = ("frames", "tip_error_px", "curve_distance_px", "hausdorff_px", "presence_accuracy", "wire_dice")
        print(json.dumps({k: summary[k] for k in keys if k in summary}))
