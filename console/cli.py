"""The `splineformer` command line: one entry point, one subcommand per job.

Each area registers its own subcommands from a small module with a `register(subparsers)` function, so
`--help` stays fast: heavy imports (torch, mujoco, viser) happen inside the handlers.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from console.errors import CommandError

# Modules that define `register(subparsers)`; each adds working subcommands only.
COMMAND_MODULES = [
    "console.cli_console",
    "hardware.cli_robot",
    "hardware.sim.cli_simulate",
    "hardware.sim.cli",
    "model.cli_dataset",
    "model.cli_policy",
    "model.cli_train",
    "model.cli_evaluate",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="splineformer",
        description="Autonomous endovascular guidewire navigation with SplineFormer.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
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
