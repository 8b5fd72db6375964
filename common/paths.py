"""Where the files the app ships live (`static/`: the default checkpoints and their model cards).

A checkout or an editable install reads the repository's `static/`; a regular install (`pip install .`)
reads the copy pip put under `<prefix>/share/splineformer/static` (pyproject's data-files).
"""

from __future__ import annotations

import os
import sysconfig
from pathlib import Path

INSTALLED_STATIC = Path("share") / "splineformer" / "static"


def find_static_dir() -> Path:
    checkout = Path(__file__).resolve().parents[1] / "static"
    user_scheme = f"{os.name}_user"  # `pip install --user`
    candidates = [checkout, Path(sysconfig.get_path("data")) / INSTALLED_STATIC]
    if user_scheme in sysconfig.get_scheme_names():
        candidates.append(Path(sysconfig.get_path("data", user_scheme)) / INSTALLED_STATIC)
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    return checkout  # missing files then name the checkout's path in their errors


STATIC_DIR = find_static_dir()
