"""Marking target and roadmap on the live planes: where a click lands, the click tools, and the whole path in a
running console (real viser, real worker processes, a raw client speaking viser's protocol): only the
controlling browser marks, the policy acts on the marks, Save/Load, and every change in the recording."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from chromium_page import chromium_missing
from console_standins import SIZE, TOY_FACTORIES, make_marked_target_policy, wait_for
from marking_page import click_plane, controlling_page, screen_pos_of

from common.roadmap import Roadmap
from console.app import ConsoleApp, ConsoleConfig
from console.gui.main_view import layout_for
from console.marks import MarksBook, Shown, click_on_plane
from console.rrd_reader import read_columns
from console.viser_wire import ViserWireClient

pytestmark = pytest.mark.filterwarnings("ignore:Queued a GuiUpdateMessage on a closed connection")


@pytest.mark.parametrize("canvas", [(1000, 900), (1600, 500), (700, 900)])
def test_a_click_lands_on_the_plane_pixel_under_it_whatever_the_canvas_shape(canvas):
    shapes = [(1024, 1024), (512, 512)]  # (H, W): AP at 1024, LAT at 512
    shown = Shown(layout_for(shapes, canvas, 256), ("ap", "lat"), ((1024, 1024), (512, 512)))
    for plane, xy in (("ap", (10.0, 1000.0)), ("ap", (700.0, 30.0)), ("lat", (256.0, 100.0)), ("lat", (500.0, 5.0))):
        hit = click_on_plane(screen_pos_of(plane, xy, canvas, shown), canvas, shown)
        assert hit is not None and hit[0] == plane, (plane, xy, hit)
        assert np.allclose(hit[1], xy, atol=1e-6)
    below = screen_pos_of("ap", (500.0, 1024.0 * 1.005), canvas, shown)  # the mouse's rounding past the edge
    plane, xy = click_on_plane(below, canvas, shown)
    assert plane == "ap" and np.allclose(xy, (500.0, 1024.0))
    assert click_on_plane(screen_pos_of("ap", (500.0, 1024.0 * 1.05), canvas, shown), canvas, shown) is None
    wide = (3000, 400)  # the planes in the middle, grey margins left and right
    assert click_on_plane((0.01, 0.5), wide, Shown(layout_for(shapes, wide, 256), ("ap", "lat"), shown.frame_sizes_px)) is None


def test_click_tools_set_target_add_pick_and_move_delete_and_off():
    book = MarksBook()
    size = (256, 256)
    assert book.click(1, "target", "ap", (100, 50), size)[0].views["ap"].target_px == (100, 50)
    for xy in ((128, 250), (128, 150), (110, 80)):
        book.click(1, "add waypoint", "ap", xy, size)
    assert book.roadmap.views["ap"].route_px == ((128, 250), (128, 150), (110, 80))
    roadmap, what = book.click(1, "move waypoint", "ap", (130, 152), size)
    assert roadmap is None and "waypoint 2 in AP picked" in what
    roadmap, what = book.click(2, "move waypoint", "ap", (0, 0), size)  # another browser has nothing picked
    assert roadmap is None and "no waypoint near" in what
    roadmap, _ = book.click(1, "move waypoint", "ap", (140, 160), size)
    assert roadmap.views["ap"].route_px[1] == (140, 160)
    roadmap, what = book.click(1, "delete waypoint", "ap", (111, 79), size)
    assert roadmap.views["ap"].route_px == ((128, 250), (140, 160)) and "waypoint 3 deleted" in what
    assert book.click(1, "off", "ap", (1, 1), size)[0] is None
    assert book.version == 6


@pytest.fixture(scope="module")
def marking_console(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    factories = {**TOY_FACTORIES, "policy": make_marked_target_policy}
    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=runs, marks="operator", control_factories=factories))
    app.start()
    assert app.wait_ready(60)
    yield app
    app.close()


def open_client(app: ConsoleApp):
    before = set(app.browsers.sessions)
    client = ViserWireClient(f"ws://127.0.0.1:{app.port}", origin=f"http://127.0.0.1:{app.port}")
    wait_for(lambda: set(app.browsers.sessions) - before, 20, "the console to see the new browser")
    session = app.browsers.sessions[max(set(app.browsers.sessions) - before)]
    wait_for(lambda: session.widgets is not None and session.shown is not None, 20, "the page and a first frame")
    client.uuid("Click places", timeout_s=20.0)
    return client, session


def test_operator_marks_in_the_browser_drive_the_policy_are_saved_loaded_and_recorded(marking_console, tmp_path):
    app = marking_console
    assert app.latest_result.frame.target_px == {}  # --marks operator: the simulator sends no target
    wait_for(lambda: app.last_policy is not None and "target site not marked" in (app.last_policy.note or ""), 20,
             "the policy to refuse without marks")
    operator, session = open_client(app)
    watcher, watcher_session = open_client(app)
    try:
        assert app.browsers.may_control(session) and not app.browsers.may_control(watcher_session)
        canvas = (1600, 900)  # what the raw client's camera message says
        operator.set_value("Click places", "target")
        wait_for(lambda: session.widgets.mark_tool.value == "target", 10, "the tool to be chosen")
        operator.scene_click(screen_pos_of("ap", (40.0, 60.0), canvas, session.shown))
        wait_for(lambda: "ap" in app.marks.roadmap.views, 10, "the click to set the target")
        assert np.allclose(app.marks.roadmap.views["ap"].target_px, (40.0, 60.0), atol=0.01)
        wait_for(lambda: app.last_policy.action is not None
                 and np.allclose(app.last_policy.action, (40.0 / SIZE, 60.0 / SIZE), atol=1e-3), 20,
                 "the policy to act on the marked target")

        version = app.marks.version
        watcher.set_value("Click places", "target")
        watcher.scene_click(screen_pos_of("ap", (10.0, 10.0), canvas, watcher_session.shown))
        wait_for(lambda: (watcher_session.client.client_id, "mark") in app.browsers.refused_commands, 10,
                 "the watching browser's click to be refused")
        assert app.marks.version == version

        operator.set_value("Click places", "add waypoint")
        wait_for(lambda: session.widgets.mark_tool.value == "add waypoint", 10, "the tool to be chosen")
        for xy in ((64.0, 120.0), (64.0, 80.0), (45.0, 65.0)):
            operator.scene_click(screen_pos_of("ap", xy, canvas, session.shown))
        wait_for(lambda: len(app.marks.roadmap.views["ap"].route_px) == 3, 10, "three waypoints")
        assert "drawn by the operator" in session.widgets.marks_note.content

        path = tmp_path / "marks.json"
        operator.set_value("Marks file", str(path))
        wait_for(lambda: session.widgets.marks_file.value == str(path), 10, "the file box")
        operator.click("Save marks")
        wait_for(path.exists, 10, "the marks file")
        saved = Roadmap.load(path)
        assert saved.views["lat"].target_px is None and saved.views["lat"].route_px == ()  # every plane in the file
        assert saved.views["ap"] == app.marks.roadmap.views["ap"] and json.loads(path.read_text())["views"]["ap"]["frame_size_px"] == [SIZE, SIZE]
        operator.set_value("Clear marks", "all")
        wait_for(lambda: not app.marks.roadmap.views, 10, "Clear all")
        operator.click("Load marks")
        wait_for(lambda: app.marks.roadmap == saved, 10, "Load")
        wait_for(lambda: app.last_policy.action is not None
                 and np.allclose(app.last_policy.action, (40.0 / SIZE, 60.0 / SIZE), atol=1e-3), 20,
                 "the policy to act on the loaded marks")
        run = app.run_path
    finally:
        operator.close()
        watcher.close()
    time.sleep(0.3)
    app._rotate_recording()  # close this run's recording to read it back
    wait_for(lambda: all(r.finished for r in app._old_recorders), 20, "the recording to close")
    columns = read_columns(run)
    texts = [t[0] for t in columns["/marks"]["TextLog:text"]]  # one row per change
    assert len(texts) == 6 and "target set in AP" in texts[0] and "marks loaded from" in texts[-1]
    targets = columns["/ap/marks/target"]["Points2D:positions"]
    assert np.allclose(targets[0], [[40.0, 60.0]], atol=0.01)
    assert len(columns["/ap/marks/waypoints"]["Points2D:positions"][-1]) == 3



def test_a_click_on_the_plane_in_chromium_marks_the_target_where_it_was_clicked(marking_console):
    """The live image lets the click through to viser's canvas; the target lands on the clicked pixel."""
    if chromium_missing():
        pytest.skip(chromium_missing())
    app = marking_console
    app.marks.replace(Roadmap())
    with controlling_page(app) as (page, session):
        session.widgets.mark_tool.value = "target"
        for plane, xy in (("ap", (30.0, 90.0)), ("lat", (100.0, 20.0))):
            click_plane(page, session, plane, xy)
            wait_for(lambda plane=plane: plane in app.marks.roadmap.views, 20, f"the click on {plane}")
            assert np.allclose(app.marks.roadmap.views[plane].target_px, xy, atol=1.5), app.marks.roadmap

def test_simulator_marks_are_its_own_roadmap_until_edited_and_come_back_with_each_new_anatomy(tmp_path):
    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=tmp_path, record=False, control_factories=TOY_FACTORIES))
    assert app.config.marks_mode == "simulator"
    app.start()
    try:
        assert app.wait_ready(60)
        wait_for(lambda: app.marks.seeded_for == app.seed, 20, "the simulator's roadmap")
        assert app.marks.roadmap.origin == "simulator"
        assert app.marks.roadmap.views["ap"].target_px == (SIZE / 2, 5.0)
        app.marks_clear("ap")
        assert app.marks.roadmap.origin == "operator" and app.marks.roadmap.views["ap"].target_px is None
        loaded = Roadmap().with_target("ap", (7.0, 9.0), (SIZE, SIZE)).with_target("lat", (7.0, 9.0), (SIZE, SIZE))
        app.marks_set(loaded, "marks loaded")  # as Load does
        processed = app.frames_processed
        wait_for(lambda: app.frames_processed >= processed + 5, 20, "more frames of the same anatomy")
        assert app.marks.roadmap == loaded  # not replaced by the simulator's again
        first = app.seed
        app.new_episode()
        wait_for(lambda: app.marks.seeded_for == first + 1, 20, "the new anatomy's roadmap")
        assert app.marks.roadmap.origin == "simulator" and app.marks.roadmap.views["ap"].target_px == (SIZE / 2, 5.0)
    finally:
        app.close()


def test_marks_options_are_checked_at_start(tmp_path):
    with pytest.raises(ValueError, match="--marks simulator needs the simulator's frames"):
        ConsoleConfig(source=str(tmp_path / "clip.mp4"), marks="simulator")
    with pytest.raises(ValueError, match="--marks must be operator or simulator"):
        ConsoleConfig(marks="gt")
    broken = tmp_path / "roadmap.json"
    broken.write_text(json.dumps({"format": "splineformer-roadmap/1", "views": {"ap": {"frame_size_px": [256, 256],
                                                                                        "target_px": [300, 10]}}}))
    with pytest.raises(ValueError, match=r"roadmap\.json: views\.ap\.target_px.*outside the 256x256 frame"):
        ConsoleConfig(roadmap=str(broken))
    assert ConsoleConfig(source=str(tmp_path)).marks_mode == "operator"
    drawn = tmp_path / "drawn.json"
    Roadmap().with_target("ap", (10, 10), (256, 256)).save(drawn)
    assert ConsoleConfig(roadmap=str(drawn)).marks_mode == "operator"  # a drawn roadmap on the simulator


def test_a_roadmap_file_for_other_planes_is_dropped_with_one_clear_warning(tmp_path):
    path = tmp_path / "one_view.json"
    Roadmap().with_target("ap", (10, 10), (SIZE, SIZE)).save(path)  # the toy source has AP and LAT
    app = ConsoleApp(ConsoleConfig(http_port=0, runs_dir=tmp_path, record=False, roadmap=str(path),
                                   control_factories=TOY_FACTORIES))
    app.start()
    try:
        assert app.wait_ready(60)
        wait_for(lambda: any("marks not loaded" in text for _, text in app.warnings), 20, "the warning")
        assert [text for _, text in app.warnings if "marks not loaded" in text] == [
            f"marks not loaded: {path}: no view 'lat' (the source's planes: ['ap', 'lat'])"]
        assert app.marks.roadmap.views == {}
    finally:
        app.close()
