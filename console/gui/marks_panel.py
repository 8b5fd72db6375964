"""The "Marks" folder: the click tool (target, add / move / delete waypoint), undo, clear, save and load.

Clicks on the live planes do what the tool says (console.marks); only the controlling browser may mark. The
file box starts at --roadmap (or runs/roadmap.json); Save writes the marks there, Load reads them back."""

from __future__ import annotations

from typing import TYPE_CHECKING

from console.marks import MARK_TOOLS

if TYPE_CHECKING:
    from console.app import ConsoleApp
    from console.sessions import ClientSession

PLANE_BUTTONS = ("AP", "LAT")


def add_marks_widgets(gui, default_file: str) -> dict:
    """The folder's widgets as ClientWidgets fields."""
    with gui.add_folder("Marks (target and roadmap)", order=15) as marks_folder:
        mark_tool = gui.add_dropdown("Click places", MARK_TOOLS, initial_value="off",
                                     hint="what a click on the live planes does (each plane is marked on its own)")
        mark_undo = gui.add_button_group("Undo last waypoint", PLANE_BUTTONS)
        mark_clear = gui.add_button_group("Clear marks", (*PLANE_BUTTONS, "all"))
        marks_file = gui.add_text("Marks file", default_file, hint="JSON: per view target_px and route_px")
        marks_save = gui.add_button("Save marks", color="gray")
        marks_load = gui.add_button("Load marks", color="gray")
        marks_note = gui.add_markdown("")
    return dict(marks_folder=marks_folder, mark_tool=mark_tool, mark_undo=mark_undo, mark_clear=mark_clear,
                marks_file=marks_file, marks_save=marks_save, marks_load=marks_load, marks_note=marks_note)


def connect_marks_callbacks(app: ConsoleApp, session: ClientSession, controlled) -> None:
    """`controlled` wraps a callback so that only the controlling browser gets through."""
    w = session.widgets
    w.mark_undo.on_click(controlled(lambda event: app.marks_undo(event.target.value.lower())))
    w.mark_clear.on_click(controlled(lambda event: app.marks_clear(
        None if event.target.value == "all" else event.target.value.lower())))
    w.marks_save.on_click(controlled(lambda _event: app.marks_save(w.marks_file.value)))
    w.marks_load.on_click(controlled(lambda _event: app.marks_load(w.marks_file.value)))
