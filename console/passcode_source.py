"""Where the console's passcode comes from: `--passcode-file`, the environment, or (discouraged) the command line.

Precedence: `--passcode-file PATH` or `--passcode TEXT` (not both), else the environment variable
SPLINEFORMER_PASSCODE (empty counts as unset), else none. A passcode on the command line works but is visible to
every user of the machine in `ps`, so it comes with a warning.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

PASSCODE_ENV = "SPLINEFORMER_PASSCODE"
VISIBLE_WARNING = ("warning: --passcode is visible to every user of this machine (ps, /proc); "
                   f"prefer --passcode-file PATH or the environment variable {PASSCODE_ENV}")


def read_passcode_file(path: str | Path) -> str:
    """The first line of `path`, stripped; ValueError naming the file when it is missing, unreadable or empty."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"--passcode-file {path}: file not found") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"--passcode-file {path}: cannot be read ({error})") from None
    lines = text.splitlines()
    first = lines[0].strip() if lines else ""
    if not first:
        raise ValueError(f"--passcode-file {path}: its first line is empty (the passcode goes there)")
    return first


def resolve_passcode(flag: str | None, file: str | Path | None,
                     environ: Mapping[str, str]) -> tuple[str | None, str, str | None]:
    """(passcode or None, where it came from: file | command line | environment | none, a warning or None)."""
    if flag is not None and file is not None:
        raise ValueError("give --passcode or --passcode-file, not both")
    if file is not None:
        return read_passcode_file(file), "file", None
    if flag is not None:
        return flag, "command line", VISIBLE_WARNING
    from_env = environ.get(PASSCODE_ENV, "").strip()
    if from_env:
        return from_env, "environment", None
    return None, "none", None
