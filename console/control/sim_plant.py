"""The simulator as a plant: a NavigationEnv (physics only) stepped once per tick, plus a fluoroscope thread."""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass

import numpy as np

from console.control.config import ControlConfig
from console.control.plant import SafetyPlant, TickResult
from console.messages import FrameMsg, LiveFrame, WorkerEvent
from hardware.robot import MAX_ADVANCE_MM_PER_STEP, MAX_ROTATE_DEG_PER_STEP
from hardware.safety import SafetyConfig, SafetyLayer
from hardware.sim.env import EnvConfig, NavigationEnv
from hardware.sim.robot import SimRobot


@dataclass(frozen=True)
class SimSnapshot:
    """The simulator state after a physics step, read by the fluoroscope thread."""

    renderer: object  # hardware.sim.fluoro.renderer.FluoroRenderer of this anatomy (frames between steps)
    rng: object  # np.random.Generator for those frames (noise, dose: drawn per frame as the env does)
    step_images: dict  # view -> (H, W) uint8: the env's own frame after this step (what `navigate` sees)
    step_target_px: dict  # view -> (2,)
    route_px: dict  # view -> (R, 2) planned route to the target
    contrast: bool
    wire_mm: np.ndarray  # (N, 3) tip first
    target_point_mm: np.ndarray  # (3,)
    target: str
    step_index: int
    sim_time_s: float
    inserted_mm: float
    rotation_deg: float
    tip_force_n: float
    distance_to_target_mm: float


class SimPlant(SafetyPlant):
    """The simulator: a NavigationEnv (physics only) stepped once per tick, plus a fluoroscope thread.

    Physics: one env step (`control_dt_s` of simulated time) per tick with the tick's action; when the wire
    has been still for `settle_ticks`, physics pauses (nothing moves) until the next move.
    Fluoroscope: free-running, like a real imager it acquires at its own rate (`fluoro_fps`); on demand
    (`frames_on_demand`, what the console uses) it acquires when the model asks for the next frame, at most
    `fluoro_fps` times a second, so a frame never waits in a queue while the model is busy with an older one
    and no frame is rendered only to be dropped. The first frame after a physics step is the env's own
    rendering of that step (exactly the frame `splineformer navigate` gives the policy), published at once
    when the model is waiting; the frames in between render the same wire state again with fresh noise and dose.
    After an episode ends the wire is not moved until a NewEpisode.
    """

    lockstep = True  # policy moves are matched to the frame of the previous step (as in `navigate`)

    @property
    def default_rate_hz(self) -> float:
        return 1.0 / float(self.env.config.control_dt_s)  # real time

    def __init__(self, config: ControlConfig) -> None:
        self.config = config
        options = {"max_steps": 10**7, **config.env_options, "render": True}
        self.env = NavigationEnv(EnvConfig(**options))
        self.views = tuple(self.env.config.views)
        self.size_px = int(self.env.config.image_size_px)
        self.sim_robot = SimRobot(self.env, step_when_idle=False)
        self.sim_robot.connect()
        # The same safety layer as for the real robot; its speed limits are set so that a full action per
        # control step (2 mm, 15 deg, as the policy was trained) passes, with margin for tick jitter.
        self.robot = SafetyLayer(self.sim_robot, sim_safety_config(config.rate_hz or self.default_rate_hz))
        self.steps = 0
        self.still_ticks = 0
        self.done = False
        self.success = False
        self.reason: str | None = None
        self.tip_force_n = 0.0
        self.snapshot: SimSnapshot | None = None
        self._renderer_key = None
        self._renderer = None
        self._frame_thread: threading.Thread | None = None
        self._frame_id = 0
        self._published_step: tuple | None = None  # (episode, step) whose env frame went to the model
        self._displayed_step: tuple | None = None  # (episode, step) whose env frame went to the screen
        self._safety_seen_s = -1e18
        self._episode = 0
        self._new_state = threading.Event()
        self.new_episode(config.seed, config.target, config.wire)

    # --- physics (the control loop's thread) ---------------------------------------------------------
    def new_episode(self, seed: int, target: str, wire: str) -> None:
        from hardware.sim.fluoro.renderer import FluoroRenderer  # cv2 and scipy

        observation = self.sim_robot.reset(seed=int(seed), target=target, wire=wire)
        if self._renderer_key != int(seed):
            self._renderer = FluoroRenderer(self.env.tree, views=self.views, size_px=self.size_px, seed=int(seed))
            self._renderer_key = int(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC0]))
        self.target = target
        self.done = False
        self.success = False
        self.reason = None
        self.tip_force_n = 0.0
        self.steps = 0
        self.still_ticks = self.config.settle_ticks + 1  # no settling steps before the first move
        self._episode += 1
        self._seed = int(seed)
        self._snap(observation)

    def _snap(self, observation) -> None:
        env = self.env
        wire = np.asarray(observation.wire_mm, float)
        target_point = env.target_point_mm()
        self.snapshot = SimSnapshot(
            renderer=self._renderer, rng=self._rng, step_images=dict(observation.images),
            step_target_px={k: np.asarray(v, float) for k, v in observation.target_px.items()},
            route_px={k: np.asarray(v, float) for k, v in observation.route_px.items()},
            contrast=bool(env.contrast), wire_mm=wire,
            target_point_mm=target_point, target=self.target, step_index=self.steps,
            sim_time_s=float(env.data.time), inserted_mm=float(env.inserted_mm()),
            rotation_deg=float(env.rotation_deg()), tip_force_n=float(self.tip_force_n),
            distance_to_target_mm=float(np.linalg.norm(wire[0] - target_point)),
        )
        self._new_state.set()  # the fluoroscope shows a new wire state at once (the policy waits for it)

    def tick(self, action: np.ndarray | None, source: str = "operator") -> TickResult:
        """One physics step with `action` (2,) in [-1, 1] through the safety layer (None = hold still)."""
        warning = None
        moving = action is not None and bool(np.any(action))
        commanded = action is not None  # a policy's zero action still steps the physics (lockstep)
        if moving:
            try:
                self.robot.move_action((float(action[0]), float(action[1])), source=source)
            except (OSError, RuntimeError, ValueError) as error:  # RobotFault and the like: reported
                warning = f"simulated robot refused the move: {error}"
        self.still_ticks = 0 if commanded else self.still_ticks + 1
        # After motion the wire settles for a few steps; then physics pauses until the next move.
        self.sim_robot.step_when_idle = self.still_ticks <= self.config.settle_ticks
        stepped = None
        if not self.done:
            try:
                stepped = self.sim_robot.tick()
            except (OSError, RuntimeError) as error:
                warning = f"simulator step failed: {error}"
        if stepped is not None:
            observation, done, info = stepped
            self.steps += 1
            self.tip_force_n = float(info.tip_force_n)
            if done:
                self.done = True
                self.success = bool(info.success)
                self.reason = info.reason
                warning = f"simulator episode ended: {info.reason}" + (" (target reached)" if self.success else "")
            self._snap(observation)
        snap = self.snapshot
        status = self.robot.status()
        state = "Jog" if stepped is not None and moving and status.state == "Idle" else status.state
        return self._tick_result(
            status, warning, state=state, advance_mm=snap.inserted_mm, rotate_deg=snap.rotation_deg,
            target=self.target, tip_force_n=snap.tip_force_n,
            distance_to_target_mm=snap.distance_to_target_mm if self.config.ground_truth_out else None,
            episode_done=self.done, episode_success=self.success,
        )

    # --- fluoroscope (its own thread) ------------------------------------------------------------------
    def render_frame(self, for_model: bool = True) -> FrameMsg:
        """The next frame: the env's own frame of a new step once for the model (and once for the screen
        only, `for_model` False), else the same wire state rendered again with fresh noise and dose."""
        acquired_s = time.monotonic()  # the exposure: rendering is the imager's readout, after it
        snap = self.snapshot
        key = (self._episode, snap.step_index)
        if key != (self._published_step if for_model else self._displayed_step) and snap.step_images:
            if for_model:
                self._published_step = key  # the env's own frame of this step, once
            self._displayed_step = key
            images, target_px = snap.step_images, snap.step_target_px
        else:
            views = snap.renderer.render(snap.wire_mm, contrast=snap.contrast, rng=snap.rng)
            images = {name: view.image for name, view in views.items()}
            target_px = {name: np.asarray(snap.renderer.target_px(name, snap.target_point_mm), float)
                         for name in views}
        self._frame_id += 1
        truth = self.config.ground_truth_out
        return FrameMsg(
            frame_id=self._frame_id,
            acquired_s=acquired_s,
            images=images,
            target=snap.target,
            target_px=target_px if truth else {},
            route_px=snap.route_px if truth else {},
            distance_to_target_mm=snap.distance_to_target_mm if truth else None,
            inserted_mm=snap.inserted_mm,
            rotation_deg=snap.rotation_deg,
            tip_force_n=snap.tip_force_n,
            sim_time_s=snap.sim_time_s,
            step_index=snap.step_index,
            episode_seed=self._seed,
        )

    def _step_frame_pending(self) -> bool:
        snap = self.snapshot
        return bool(snap.step_images) and (self._episode, snap.step_index) != self._published_step

    def start_frames(self, publish, shutdown, request=None) -> None:
        """Acquire frames until `shutdown` is set; `publish(FrameMsg)` must not block.

        request None: free-running at `fluoro_fps`. request (a console.signals.WakeFlag the model sets when
        it wants the next frame): a frame every 1/`fluoro_fps` s for the screen (LiveFrame) whether or not the
        model is ready; a requested one (FrameMsg: the model's and the screen's) is the next of these, and a
        physics step's own frame goes to the model as soon as it is wanted.
        """
        if not self.config.publish_frames:
            return
        period_s = 1.0 / self.config.fluoro_fps

        def acquire() -> None:
            self._new_state.clear()
            try:
                publish(self.render_frame())
            except Exception as error:  # noqa: BLE001 - a failed render is reported, the loop goes on
                publish(WorkerEvent("control", "warning", f"fluoroscopy render failed: {error}"))

        def free_running() -> None:
            next_s = time.monotonic()
            while not shutdown.is_set():
                acquire()
                next_s += period_s
                delay = next_s - time.monotonic()
                if delay <= 0 or self._new_state.wait(delay):
                    next_s = time.monotonic()  # behind, or a physics step just ended: acquire now

        def on_demand() -> None:
            next_s = time.monotonic()
            while not shutdown.is_set():
                wanted = request.is_set()
                wait_s = min(next_s - time.monotonic(), 0.1)
                if wait_s > 0 and not (wanted and self._step_frame_pending()):
                    if not wanted:
                        request.wait(timeout=wait_s)  # the model asking is looked at at once
                    elif self._new_state.wait(wait_s) and not self._step_frame_pending():
                        self._new_state.clear()  # a state the screen already showed: no reason to hurry
                    continue  # the frame rate's tick, or a physics step's frame the model waits for
                next_s = time.monotonic() + period_s  # the rate cap, from this acquisition on
                if not wanted:
                    show_only()
                    continue
                request.clear()  # cleared before acquiring: a request made while rendering is not lost
                acquire()

        def show_only() -> None:
            try:
                publish(LiveFrame(self.render_frame(for_model=False)))
            except Exception as error:  # noqa: BLE001 - a failed render is reported, the loop goes on
                publish(WorkerEvent("control", "warning", f"fluoroscopy render failed: {error}"))

        target = free_running if request is None else on_demand
        self._frame_thread = threading.Thread(target=target, name="fluoroscope", daemon=True)
        self._frame_thread.start()

    def stop_now(self) -> bool:
        """From the stop watcher thread: drop all queued motion at once. A physics step already running
        finishes (it cannot be cut), so the loop acknowledges the stop when that step has ended."""
        self.robot.stop(source="STOP")
        return False

    def stop(self) -> None:
        self.robot.stop(source="STOP")

    def close(self) -> None:
        if self._frame_thread is not None:
            self._frame_thread.join(timeout=1.0)
        with contextlib.suppress(Exception):
            self.robot.disconnect()


def sim_safety_config(rate_hz: float):
    """Safety limits for the simulated robot: full steps at the control rate pass (x1.5 for jitter)."""
    return SafetyConfig(max_advance_speed_mm_s=1.5 * MAX_ADVANCE_MM_PER_STEP * rate_hz,
                        max_rotate_speed_deg_s=1.5 * MAX_ROTATE_DEG_PER_STEP * rate_hz)
