"""`splineformer finetune`: adapt the shipped shape model to a lab's own annotated frames in one command."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.cli.train import print_summary

FINETUNE_DEFAULTS = {"epochs": 4, "batch_size": 8, "lr": 1e-4, "warmup_steps": 20, "val_fraction": 0.2}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "finetune",
        help="fine-tune the shipped shape model on your own annotated X-ray frames",
        description=(
            "Fine-tune a shape checkpoint (default: the shipped one) on annotated frames in Guide3D's layout: a "
            "CVAT for images 1.1 file (label 'guidewire', one polyline per frame; given as the file or as a "
            "folder holding annotations.xml) and the images it names, relative to the file's folder (any size, "
            "8 or 16 bit; images without a polyline count as frames without a wire). The network keeps its architecture "
            "and trains the parts it uses (a model that traces its wire map: the CNN alone); whole videos (CVAT tasks "
            "without the camera suffix) are "
            "held out for validation. Writes RUN_DIR/best.safetensors and last.safetensors (+ JSON); use them "
            "with --checkpoint in predict, evaluate and console."
        ),
    )
    parser.add_argument("--data", nargs="+", required=True, metavar="DIR",
                        help="annotated folder(s) holding annotations.xml, or the CVAT XML file(s) themselves")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder for checkpoints and logs")
    parser.add_argument("--checkpoint", default=None, help="shape checkpoint to start from (default: the shipped one)")
    parser.add_argument("--tip", choices=("first", "last", "auto"), default="first",
                        help="which end of each polyline is the tip (auto: the end farther from the border)")
    for name, value in FINETUNE_DEFAULTS.items():
        flag = "--" + name.replace("_", "-")
        parser.add_argument(flag, type=type(value), default=value, help=f"(default {value})")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from model.checkpoint import load_checkpoint
    from model.defaults import SHAPE_CHECKPOINT
    from model.shape.train import TrainConfig, train

    checkpoint = Path(args.checkpoint) if args.checkpoint else SHAPE_CHECKPOINT
    model, document = load_checkpoint(checkpoint)  # a missing or corrupt file fails here, naming it
    for folder in map(Path, args.data):
        xml = folder if folder.suffix.lower() == ".xml" else folder / "annotations.xml"
        if not xml.is_file():
            raise FileNotFoundError(f"{folder}: no CVAT annotations ({xml} not found)")
    trained_with = document.get("meta", {}).get("train_config", {})
    config = TrainConfig(
        data_dirs=tuple(args.data), out_dir=str(args.out), model="splineformer",
        preset=trained_with.get("preset", "small"), epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        warmup_steps=args.warmup_steps, val_fraction=args.val_fraction, num_threads=args.threads,
        token_noise_px=float(trained_with.get("token_noise_px", 0.0)),
        control_spacing_px=trained_with.get("control_spacing_px"), tip=args.tip,
        save_every_min=3.0,
        # A model whose curve is traced on its wire map trains what it uses: the tip CNN (wire map and tip).
        parts="wire" if getattr(model.config, "curve_source", "decoder") == "wire_map" else "all",
        loss=dict(trained_with.get("loss", {})), grad_clip=float(trained_with.get("grad_clip", 1.0)),
    )
    summary = train(config, progress=not args.no_progress, init=str(checkpoint))
    print_summary(summary)
    return 0
