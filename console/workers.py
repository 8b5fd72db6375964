"""The console's two worker processes (spawn): the control process and the inference worker.

Made in two steps so that a bad setting fails before anything runs: `prepare()` makes the channels and
checks both workers' configs, `start()` starts the processes. `stop()` never hangs: a worker that does not
leave when asked is terminated, then killed.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp

from console.config import ConsoleConfig
from console.control.channels import ControlChannels, make_channels
from console.control.config import ControlConfig
from console.control.loop import control_main
from console.inference_worker import InferenceConfig, inference_main, make_inference_channels
from console.liveness import CONTROL_PROCESS, INFERENCE_WORKER
from console.messages import Shutdown
from hardware.sources import check_source


class WorkerProcesses:
    """The control process and the inference worker, with the channels they share with the GUI."""

    def __init__(self, config: ConsoleConfig) -> None:
        self.config = config
        self.ctx = mp.get_context("spawn")
        self.channels: ControlChannels | None = None  # made by prepare()
        self.inference_channels = None  # console.inference_worker's channels, made by prepare()
        self.control_proc = None
        self.inference_proc = None
        self._control_config: ControlConfig | None = None
        self._inference_config: InferenceConfig | None = None

    def prepare(self) -> None:
        """Make the channels and both workers' configs (a bad --source or setting raises here)."""
        cfg = self.config
        factories = cfg.control_factories
        self.channels = make_channels(self.ctx)
        env_options = {} if cfg.image_size_px is None else {"image_size_px": int(cfg.image_size_px)}
        self._control_config = ControlConfig(
            robot=cfg.robot, serial_port=cfg.serial_port, rate_hz=cfg.control_rate_hz,
            publish_frames=cfg.source == "sim", frames_on_demand=cfg.source == "sim", seed=cfg.seed,
            target=cfg.target, wire=cfg.wire, ground_truth_out=cfg.marks_mode == "simulator",
            env_options=env_options, plant_factory=factories.get("plant"),
        )
        if cfg.source != "sim":
            check_source(cfg.source)  # a bad --source or absent capture device fails here, before anything starts
        self.inference_channels = make_inference_channels(self.ctx, self.channels.frames)
        self.inference_channels.position = self.channels.position
        self.inference_channels.display_frames = self.channels.display_frames  # a live source's frames, too
        self.inference_channels.screen_px = self.channels.screen_px
        if cfg.source == "sim":
            self.inference_channels.frame_request = self.channels.frame_request
        self._inference_config = InferenceConfig(
            checkpoint=cfg.checkpoint, policy_checkpoint=cfg.policy_checkpoint, source=cfg.source,
            predictor_factory=factories.get("predictor"), policy_factory=factories.get("policy"),
        )

    def start(self) -> None:
        self.control_proc = self.ctx.Process(target=control_main, args=(self._control_config, self.channels),
                                             name="splineformer-control", daemon=True)
        self.inference_proc = self.ctx.Process(target=inference_main,
                                               args=(self._inference_config, self.inference_channels),
                                               name="splineformer-inference", daemon=True)
        self.control_proc.start()
        self.inference_proc.start()

    def _procs(self) -> tuple:
        return (CONTROL_PROCESS, self.control_proc), (INFERENCE_WORKER, self.inference_proc)

    def deaths(self) -> list[str]:
        """'<worker> died (exit code N)' for each started worker that is no longer alive."""
        return [f"{name} died (exit code {proc.exitcode})" for name, proc in self._procs()
                if proc is not None and not proc.is_alive()]

    def alive(self) -> dict[str, bool]:
        """Worker name -> whether its process was started and is alive."""
        return {name: proc is not None and proc.is_alive() for name, proc in self._procs()}

    def heartbeats(self) -> dict:
        """Worker name -> its console.liveness.Heartbeat (stamped by the worker's main loop)."""
        return {CONTROL_PROCESS: getattr(self.channels, "heartbeat", None),
                INFERENCE_WORKER: getattr(self.inference_channels, "heartbeat", None)}

    def stop(self) -> None:
        """Ask both workers to leave (the control process stops the robot first) and wait for them."""
        with contextlib.suppress(Exception):
            self.channels.commands.put(Shutdown(), timeout=0.5)
        self.channels.shutdown.set()
        self.inference_channels.shutdown.set()
        for proc in (self.control_proc, self.inference_proc):
            if proc is not None:
                proc.join(timeout=5.0)
                if proc.is_alive():
                    proc.terminate()  # SIGTERM: the worker's handler leaves its loop (the robot is stopped)
                    proc.join(timeout=2.0)
                if proc.is_alive():
                    proc.kill()  # stuck in native code: never hang the console's exit on it
                    proc.join(timeout=2.0)

