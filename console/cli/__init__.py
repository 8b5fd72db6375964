"""The `splineformer` command line: one entry point, one subcommand per job.

Each job registers its subcommands from a small module here with a `register(subparsers)` function; those
modules import nothing heavy at the top, so `--help` stays fast: torch, mujoco and viser load inside the
handlers.
"""

from __future__ import annotations

import argparse
import os
import sys

from common.errors import CommandError
from console.cli import (
    collect,
    dataset,
    evaluate,
    finetune,
    navigate,
    predict,
    robot,
    simulate,
    train,
    train_policy,
)
from console.cli import console as console_command

COMMAND_MODULES = [console_command, robot, simulate, navigate, dataset, collect, train_policy, train, finetune, evaluate, predict]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="splineformer",
        description="Autonomous endovascular guidewire navigation with SplineFormer.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for module in COMMAND_MODULES:
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.handler(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (CommandError, FileNotFoundError, ValueError, OSError) as error:
        # Bad input (a missing file, a corrupt checkpoint, a lost device) is reported in one clear line.
        if os.environ.get("SPLINEFORMER_DEBUG"):
            raise
        print(f"splineformer {args.command}: error: {error}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
