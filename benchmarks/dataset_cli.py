"""The command line the dataset benchmarks share: DATA [--checkpoint CKPT] [--limit N] [--json]."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path


def dataset_main(run: Callable[[Path, str | None, int | None], dict], doc: str, checkpoint_help: str,
                 argv: list[str] | None = None) -> int:
    """Parse the arguments, `run(data, checkpoint, limit)`, print its dict (one JSON line with --json); a
    ValueError from the run is one line on stderr and exit 2."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("data", type=Path, help="dataset folder (annotations.xml + images)")
    parser.add_argument("--checkpoint", default=None, help=checkpoint_help)
    parser.add_argument("--limit", type=int, default=None, help="at most this many frames, spread over the set")
    parser.add_argument("--json", action="store_true", help="one JSON object")
    args = parser.parse_args(argv)
    try:
        result = run(args.data, args.checkpoint, args.limit)
    except ValueError as error:
        parser.exit(2, f"{parser.prog}: {error}\n")
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0
