"""The packages' import rules: console -> model -> hardware -> common, never upwards, never by name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"common": 0, "hardware": 1, "model": 2, "console": 3, "benchmarks": 4, "tools": 4}


def _modules() -> list[Path]:
    return sorted(p for package in LAYERS for p in (ROOT / package).rglob("*.py"))


def _imported(tree: ast.AST) -> list[tuple[int, str]]:
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append((node.lineno, node.module))
    return names


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_module_imports_nothing_from_a_package_above_it(path):
    own = LAYERS[path.relative_to(ROOT).parts[0]]
    tree = ast.parse(path.read_text(), filename=str(path))
    upward = [f"line {line}: {name}" for line, name in _imported(tree)
              if LAYERS.get(name.split(".")[0], -1) > own]
    assert not upward, f"{path.relative_to(ROOT)} imports from a package above it: {upward}"


def test_no_module_imports_by_name():
    found = []
    for path in _modules():
        text = path.read_text()
        for needle in ("importlib.import_module", "__import__("):
            if needle in text:
                found.append(f"{path.relative_to(ROOT)}: {needle}")
    assert not found, found


def test_every_package_folder_is_a_package():
    missing = [str(d.relative_to(ROOT)) for package in LAYERS for d in [ROOT / package, *(ROOT / package).rglob("*")]
               if d.is_dir() and d.name != "__pycache__" and any(d.glob("*.py")) and not (d / "__init__.py").exists()]
    assert not missing, f"folders of modules without __init__.py (not installed by pip install .): {missing}"
