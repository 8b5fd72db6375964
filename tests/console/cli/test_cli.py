import subprocess
import sys

from console.cli import build_parser


def test_help_lists_working_subcommands():
    result = subprocess.run([sys.executable, "-m", "console.cli", "--help"], capture_output=True, text=True, check=True)
    assert "dataset" in result.stdout


def test_every_registered_subcommand_has_a_handler():
    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command")
    for name, sub in subparsers.choices.items():
        nested = [a for a in sub._actions if getattr(a, "choices", None) and isinstance(a.choices, dict)]
        if nested:
            for inner in nested[0].choices.values():
                assert inner.get_default("handler") is not None, name
        else:
            assert sub.get_default("handler") is not None, name
