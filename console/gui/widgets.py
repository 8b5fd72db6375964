"""One browser's widgets (`ClientWidgets`, one field per widget) and where they sit on the page.

The live planes take the page's large area, laid over the scene viewport (console.gui.main_view); the controls,
the frame line and the overlay toggles stay in the main panel docked on the right.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from console.config import ConsoleConfig
from console.gui import main_view
from console.gui.marks_panel import add_marks_widgets
from console.gui.mode_panel import mode_html
from console.gui.passcode import passcode_mask_css
from console.gui.robot_panel import add_robot_widgets

if TYPE_CHECKING:
    from viser import (
        GuiButtonHandle,
        GuiCheckboxHandle,
        GuiDropdownHandle,
        GuiFolderHandle,
        GuiHtmlHandle,
        GuiImageHandle,
        GuiMarkdownHandle,
        GuiSliderHandle,
        GuiTextHandle,
    )

MAX_TOKENS = 23  # the attention map dropdown offers the encoder and these many decoder tokens
MAIN_PANEL_WIDTH_PX = 400  # a 1400-px window leaves the viewport ~1000 px: two planes of ~495 px side by side


@dataclass
class ClientWidgets:
    """Every widget of one browser's page. Fields that are None were not made for this console's setup."""

    title: GuiMarkdownHandle
    # Unlock (only with a passcode)
    unlock_folder: GuiFolderHandle | None
    passcode: GuiTextHandle | None
    passcode_mask: GuiHtmlHandle | None  # a <style> that shows the passcode box as dots
    unlock: GuiButtonHandle | None
    unlock_note: GuiMarkdownHandle | None
    # Mode and control
    mode: GuiHtmlHandle
    role: GuiMarkdownHandle  # holds control / view only / locked
    take_control: GuiButtonHandle
    release_control: GuiButtonHandle
    stop: GuiButtonHandle
    reset_stop: GuiButtonHandle
    teleop: GuiButtonHandle
    autonomous: GuiButtonHandle
    idle: GuiButtonHandle
    target: GuiDropdownHandle
    new_episode: GuiButtonHandle | None  # only with the simulated robot
    # The live planes (console.gui.main_view: laid over the scene viewport) and their line
    live_image: GuiImageHandle
    live_image_css: GuiHtmlHandle
    frame_info: GuiHtmlHandle  # console.gui.frame_view.frame_info_html: `frame N · ...`
    # Jog
    jog_folder: GuiFolderHandle
    joystick_reconnect: GuiButtonHandle | None  # only with --joystick
    jog_speed: GuiSliderHandle
    advance: GuiButtonHandle
    retract: GuiButtonHandle
    rotate_ccw: GuiButtonHandle
    rotate_cw: GuiButtonHandle
    # Overlay
    overlay_folder: GuiFolderHandle
    show_spline: GuiCheckboxHandle
    show_attention: GuiCheckboxHandle
    attention_map: GuiDropdownHandle
    attention_opacity: GuiSliderHandle
    # Status, warnings, past runs
    status_folder: GuiFolderHandle
    status: GuiMarkdownHandle
    warnings_folder: GuiFolderHandle
    warnings: GuiMarkdownHandle
    runs_folder: GuiFolderHandle
    runs: GuiHtmlHandle  # console.gui.status_panel.runs_html
    # Marks (console.gui.marks_panel)
    marks_folder: GuiFolderHandle | None = None
    mark_tool: GuiDropdownHandle | None = None
    mark_undo: object = None  # GuiButtonGroupHandle
    mark_clear: object = None  # GuiButtonGroupHandle
    marks_file: GuiTextHandle | None = None
    marks_save: GuiButtonHandle | None = None
    marks_load: GuiButtonHandle | None = None
    marks_note: GuiMarkdownHandle | None = None
    # Robot (only with --robot grbl: console.gui.robot_panel)
    robot_folder: GuiFolderHandle | None = None
    set_origin: GuiButtonHandle | None = None
    robot_unlock: GuiButtonHandle | None = None  # GRBL's $X (asks to confirm); not the passcode's Unlock
    robot_reconnect: GuiButtonHandle | None = None
    robot_note: GuiMarkdownHandle | None = None
    robot_unlock_armed_s: float = 0.0  # monotonic time of the first Unlock click (0: not armed)
    # What was last sent (only changes are sent again)
    shown_frame_info: str | None = None
    shown_status: str | None = None
    shown_warnings: str | None = None
    shown_runs: str | None = None
    runs_listed_s: float = 0.0  # monotonic time the past runs were last listed

    def shown_when_unlocked(self) -> list:
        """The widgets a locked browser must not see."""
        return [w for w in (self.mode, self.role, self.stop, self.reset_stop, self.teleop, self.autonomous,
                            self.idle, self.target, self.new_episode, self.live_image, self.frame_info,
                            self.jog_folder,
                            self.overlay_folder, self.status_folder, self.warnings_folder, self.runs_folder,
                            self.robot_folder, self.marks_folder)
                if w is not None]

    def controls(self) -> list:
        """The inputs only the browser that holds control may use."""
        return [w for w in (self.reset_stop, self.teleop, self.autonomous, self.idle, self.target,
                            self.new_episode, self.joystick_reconnect, self.advance, self.retract,
                            self.rotate_ccw, self.rotate_cw, self.jog_speed, self.set_origin, self.robot_unlock,
                            self.robot_reconnect, self.mark_tool, self.marks_save, self.marks_load)
                if w is not None]  # button groups (Undo, Clear) cannot be disabled in viser: refused by the server


def add_widgets(gui, config: ConsoleConfig, target: str, runs_html: str) -> ClientWidgets:
    """Make every widget on one browser's page (`gui`: its viser ClientHandle.gui), in page order."""
    title = gui.add_markdown("### SplineFormer console", order=0)
    unlock_folder = passcode = passcode_mask = unlock = unlock_note = None
    if config.passcode is not None:
        with gui.add_folder("Unlock", order=1) as unlock_folder:
            passcode = gui.add_text("Passcode", "", hint="the passcode the console was started with")
            passcode_mask = gui.add_html(passcode_mask_css(passcode))
            unlock = gui.add_button("Unlock", icon=None)
            unlock_note = gui.add_markdown("Enter the passcode to view and control.")
    mode = gui.add_html(mode_html("IDLE", "starting"), order=2)
    role = gui.add_markdown("", order=3)
    take_control = gui.add_button("Take control", order=4, visible=False)
    release_control = gui.add_button("Release control", order=9.5, visible=False, color="gray",
                                     hint="let another browser take control (motion stops)")
    stop = gui.add_button("STOP", color="red", order=5, hint="emergency stop: latches until Reset stop")
    reset_stop = gui.add_button("Reset stop", order=6, color="gray")
    teleop = gui.add_button("TELEOP", color="green", order=7.1, hint="operator drives (jog buttons, joystick)")
    autonomous = gui.add_button("AUTONOMOUS", color="blue", order=7.2, hint="the policy drives; any jog overrides")
    idle = gui.add_button("IDLE (hold still)", color="gray", order=7.3)
    target_choice = gui.add_dropdown("Target", ("BCA", "LCCA"), initial_value=target.upper(), order=8)
    new_episode = None
    if config.robot == "sim":
        new_episode = gui.add_button("New episode (simulator)", order=9, color="gray")
    frame_info = gui.add_html("<div>waiting for the first frame ...</div>", order=9.7)
    live_image_css = gui.add_html(main_view.live_image_css(MAIN_PANEL_WIDTH_PX), order=9.8)
    live_image = gui.add_image(np.full((8, 16, 3), main_view.MARGIN_GREY, np.uint8), format="jpeg", order=9.9)
    with contextlib.suppress(Exception):
        gui.main_panel.dock_right()  # the scene viewport (the live planes) keeps the rest of the window
        gui.main_panel.set_width(MAIN_PANEL_WIDTH_PX)
    with gui.add_folder("Jog (hold)", order=20) as jog_folder:
        joystick_reconnect = None
        if config.joystick is not None:
            joystick_reconnect = gui.add_button("Reconnect joystick", color="gray")
        jog_speed = gui.add_slider("Jog speed", min=0.1, max=1.0, step=0.05, initial_value=0.5)
        advance = gui.add_button("Advance", icon=None)
        retract = gui.add_button("Retract")
        rotate_ccw = gui.add_button("Rotate CCW")
        rotate_cw = gui.add_button("Rotate CW")
    robot = add_robot_widgets(gui, config)
    marks = add_marks_widgets(gui, config.roadmap or str(Path(config.runs_dir) / "roadmap.json"))
    with gui.add_folder("Overlay", order=10) as overlay_folder:  # at hand, above the jog buttons
        show_spline = gui.add_checkbox("Spline, control points, tip", True)
        show_attention = gui.add_checkbox("Attention heatmap", False)
        attention_map = gui.add_dropdown(
            "Map", ["encoder"] + [f"token {i}" for i in range(MAX_TOKENS)], initial_value="encoder")
        attention_opacity = gui.add_slider("Opacity", min=0.0, max=1.0, step=0.05, initial_value=0.45)
    with gui.add_folder("Status", order=40) as status_folder:
        status = gui.add_markdown("starting ...")
    with gui.add_folder("Warnings", order=50) as warnings_folder:
        warnings = gui.add_markdown("none")
    with gui.add_folder("Past runs", order=60, expand_by_default=False) as runs_folder:
        runs = gui.add_html(runs_html)
    return ClientWidgets(
        title=title, unlock_folder=unlock_folder, passcode=passcode, passcode_mask=passcode_mask, unlock=unlock,
        unlock_note=unlock_note, mode=mode, role=role, take_control=take_control, release_control=release_control,
        stop=stop, reset_stop=reset_stop, teleop=teleop, autonomous=autonomous, idle=idle, target=target_choice,
        new_episode=new_episode, live_image=live_image, live_image_css=live_image_css, frame_info=frame_info,
        jog_folder=jog_folder, joystick_reconnect=joystick_reconnect,
        jog_speed=jog_speed, advance=advance, retract=retract, rotate_ccw=rotate_ccw, rotate_cw=rotate_cw,
        overlay_folder=overlay_folder, show_spline=show_spline, show_attention=show_attention,
        attention_map=attention_map, attention_opacity=attention_opacity, status_folder=status_folder,
        status=status, warnings_folder=warnings_folder, warnings=warnings, runs_folder=runs_folder, runs=runs,
        **robot, **marks,
    )
