"""`pip install .` (a regular, non-editable install) in a fresh environment: the console starts from another
folder with the checkpoints shipped in static/, which the install carries."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import pytest

from console.ports import free_local_port

ROOT = Path(__file__).resolve().parents[2]
SKIP = {".git", ".venv", "runs", "build", "__pycache__", ".pytest_cache", ".ruff_cache", "data", "tmp"}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv holding only the wheel built from a copy of the checkout; the dependencies are the test
    environment's, put on the path by a .pth file (so its editable finder for this project is not active)."""
    work = tmp_path_factory.mktemp("install")
    source = work / "source"
    shutil.copytree(ROOT, source, ignore=lambda folder, names: [n for n in names if n in SKIP or n.endswith(".egg-info")])
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(work / "wheel"), str(source)], check=True, capture_output=True, timeout=600)
    shutil.rmtree(source)
    fresh = work / "fresh"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(fresh)], check=True, timeout=120)
    python = fresh / "bin" / "python"
    wheel = next((work / "wheel").glob("splineformer-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, capture_output=True, timeout=600)
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          check=True, capture_output=True, text=True).stdout.strip()
    (Path(site) / "test_dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return fresh


def _run(python: Path, code: str, cwd: Path) -> str:
    result = subprocess.run([str(python), "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


def test_regular_install_finds_the_shipped_checkpoints_outside_the_checkout(installed, tmp_path):
    python = installed / "bin" / "python"
    where = _run(python, "import common.paths, console; print(common.paths.STATIC_DIR); print(console.__file__)",
                 tmp_path).splitlines()
    static_dir, console_file = Path(where[0]), Path(where[1])
    assert static_dir.is_relative_to(installed) and console_file.is_relative_to(installed), where
    loaded = _run(python, "from model.shape.predictor import ShapePredictor; from model.policy.agents import "
                  "SplineAgent; ShapePredictor.load(None); agent = SplineAgent.load(); print(agent.views)", tmp_path)
    assert loaded == "('ap', 'lat')"


def test_regular_install_runs_the_console_from_another_folder(installed, tmp_path):
    splineformer = installed / "bin" / "splineformer"
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with out.open("w") as stdout, err.open("w") as stderr:
        proc = subprocess.Popen([str(splineformer), "console", "--http-port", str(free_local_port()), "--runs-dir",
                                 "runs"], cwd=tmp_path, stdout=stdout, stderr=stderr, start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 300
        while "console ready: frames are flowing" not in out.read_text() and proc.poll() is None:
            assert time.monotonic() < deadline, (out.read_text(), err.read_text())
            time.sleep(0.2)
        assert proc.poll() is None, (out.read_text(), err.read_text())
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = out.read_text()
    assert rc == 0, (text, err.read_text())
    assert "no navigation policy" not in text + err.read_text()
    assert list((tmp_path / "runs").glob("*.rrd")), text
