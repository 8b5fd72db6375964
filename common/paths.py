"""Where the files the app ships live (`static/`: the default checkpoints and their model cards).

A checkout or an editable install reads the repository's `static/`; a regular install (`pip install .`)
reads the copy pip put under `<prefix>/share/splineformer/static` (pyproject's data-files).
"""

from __future__ import annotations

import sys
import sysconfig
from pathlib import Path

INSTALLED_STATIC = Path("share") / "splineformer" / "static"


def find_static_dir() -> Path:
    checkout = Path(__file__).resolve().parents[1] / "static"
    candidates = [checkout]
    for scheme in (None, f"{sysconfig.get_default_scheme()}", "posix_user", "nt_user"):
        try:
            data = sysconfig.get_path("data", scheme) if scheme else sys.prefix
        except KeyError:
            continue
        candidates.append(Path(data) / INSTALLED_STATIC)
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    return checkout  # missing files then name the checkout's path in their errors


STATIC_DIR = find_static_dir()
