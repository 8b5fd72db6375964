"""The console's worker queues never hold a process's exit: a frame left on a queue whose reader is gone
(a worker that died or was stopped) is dropped at exit instead of waited on forever."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

LEAVE_A_FRAME_NOBODY_READS = textwrap.dedent("""
    import multiprocessing as mp, time
    import numpy as np
    from console.control.channels import make_channels
    from console.inference_worker import make_inference_channels

    ctx = mp.get_context("spawn")
    channels = make_channels(ctx)
    inference = make_inference_channels(ctx, channels.frames)
    frame = np.zeros((1024, 1024), np.uint8)  # 1 MB: far more than a pipe's buffer
    for q in (channels.frames, channels.display_frames, channels.commands, inference.commands, inference.results):
        q.put(frame)
    time.sleep(0.5)  # the feeder threads are now blocked on full pipes
    print("exiting", flush=True)
""")


def test_process_exits_with_unread_frames_on_its_worker_queues():
    done = subprocess.run([sys.executable, "-c", LEAVE_A_FRAME_NOBODY_READS], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)  # before the fix: never returned (TimeoutExpired)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "exiting" in done.stdout


WORKER_WHOSE_GUI_STOPPED_READING = textwrap.dedent("""
    import multiprocessing as mp, sys
    import numpy as np
    from console.control.channels import make_channels
    from console.signals import run_worker

    def worker(channels):
        def run():
            channels.frames.put(np.zeros((1024, 1024), np.uint8))  # nobody reads it: the GUI is gone
            channels.display_frames.put(np.zeros((1024, 1024), np.uint8))
        run_worker(run, channels, "control", "failed")

    if __name__ == "__main__":
        ctx = mp.get_context("spawn")
        channels = make_channels(ctx)
        child = ctx.Process(target=worker, args=(channels,))
        child.start()
        child.join(timeout=60)
        print("worker exited" if not child.is_alive() else "worker still alive", flush=True)
        child.kill()
""")


def test_a_worker_leaves_even_when_its_frames_were_never_read(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER_WHOSE_GUI_STOPPED_READING)
    done = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert "worker exited" in done.stdout, (done.stdout, done.stderr[-2000:])
