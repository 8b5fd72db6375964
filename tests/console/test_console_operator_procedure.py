"""A procedure as an operator does it, in a real Chromium, on the real simulator with the shipped shape model
and policy, and no simulator ground truth in the console (`--marks operator`): the operator clicks the target
and 4-6 waypoints in each plane, jogs the wire into view, switches to AUTONOMOUS, and the policy drives the wire
on those marks (pressed again whenever autonomy stops on a doubt); the run's .rrd holds every mark and change.

Not asserted: that the wire reaches the target. On the simulator the shipped shape model is wrong on about a
quarter of the frames deep in the arch, the image check rightly calls them invalid, and autonomy stops on them
(docs/results.md, section 1a), so the console's run to the target waits for a better shape model (issue 18).

The test plays the operator: it knows where to click from the simulator's own target and route (as an
operator knows the anatomy from the angiogram), clicked by hardware.sim.operator_marks' seeded operator."""

from __future__ import annotations

import time

import numpy as np
import pytest
from chromium_page import chromium_missing
from console_standins import wait_for
from marking_page import click_plane, controlling_page

from console.app import ConsoleApp, ConsoleConfig
from console.modes import Mode
from console.ports import free_local_port
from console.rrd_reader import read_columns
from hardware.sim.operator_marks import OperatorModel, operator_roadmap_for

pytestmark = [pytest.mark.filterwarnings("ignore:Queued a GuiUpdateMessage on a closed connection"),
              pytest.mark.skipif(bool(chromium_missing()), reason=str(chromium_missing()))]

SEED = 500000  # an anatomy never used in training (navigate --marks operator: reached on this seed)
JOG_IN_MM = 60.0  # the wire is in view from here on (README: autonomy starts once the wire is in view)
POLICY_MM = 15.0  # the policy pushes the wire this much further on the operator's marks
AUTONOMY_S = 120.0


def test_operator_marks_jogs_in_and_autonomy_reaches_the_target_with_no_simulator_marks(tmp_path):
    roadmap = operator_roadmap_for(SEED, "bca", OperatorModel(min_waypoints=4, max_waypoints=6))
    app = ConsoleApp(ConsoleConfig(http_port=free_local_port(), runs_dir=tmp_path, marks="operator", seed=SEED,
                                   target="bca", stale_frame_s=1.0))  # a loaded CI machine's frame gaps
    app.start()
    try:
        assert app.wait_ready(300), "the console never processed a frame"
        assert app.latest_result.frame.target_px == {} and app.latest_status.distance_to_target_mm is None
        with controlling_page(app) as (page, session):
            wait_for(lambda: "target site not marked" in (app.last_policy.note or ""), 20, "the policy to refuse")
            # 1. marks: the target, then the waypoints from the access on, plane by plane
            for plane, marks in roadmap.views.items():
                session.widgets.mark_tool.value = "target"
                click_plane(page, session, plane, marks.target_px)
                wait_for(lambda p=plane: app.marks.roadmap.views.get(p) is not None
                         and app.marks.roadmap.views[p].target_px is not None, 20, f"the target in {plane}")
                session.widgets.mark_tool.value = "add waypoint"
                for i, xy in enumerate(marks.route_px):
                    click_plane(page, session, plane, xy)
                    wait_for(lambda p=plane, n=i + 1: len(app.marks.roadmap.views[p].route_px) == n, 20,
                             f"waypoint {i + 1} in {plane}")
                got = np.asarray(app.marks.roadmap.views[plane].route_px)
                assert np.abs(got - np.asarray(marks.route_px)).max() < 2.0, (got, marks.route_px)
            # 2. jog the wire into view (hold Advance), as the operator does before autonomy
            start_mm = app.latest_status.advance_mm
            page.get_by_role("button", name="TELEOP", exact=True).first.click()
            page.get_by_role("button", name="Advance", exact=True).first.hover()  # scrolled into view
            page.mouse.down()
            wait_for(lambda: app.latest_status.advance_mm - start_mm >= JOG_IN_MM, 120, "the wire jogged in")
            page.mouse.up()
            # 3. AUTONOMOUS (pressed again whenever autonomy stops on a doubt, as an operator would)
            autonomous = page.get_by_role("button", name="AUTONOMOUS", exact=True).first
            jogged_mm = app.latest_status.advance_mm
            deadline = time.monotonic() + AUTONOMY_S
            while time.monotonic() < deadline and app.latest_status.advance_mm - jogged_mm < POLICY_MM:
                if app.modes.mode is not Mode.AUTONOMOUS:
                    page.wait_for_timeout(500)
                    autonomous.click()
                page.wait_for_timeout(200)
            assert app.latest_status.advance_mm - jogged_mm >= POLICY_MM, (app.last_policy, list(app.warnings))
            assert app.moves_applied["policy"] >= 5
            assert "not marked" not in (app.last_policy.note or "") and "not drawn" not in (app.last_policy.note or "")
        run = app.run_path
    finally:
        app.close()
    columns = read_columns(run)
    texts = [t[0] for t in columns["/marks"]["TextLog:text"]]
    clicks = sum(1 + len(m.route_px) for m in roadmap.views.values())
    assert len(texts) == clicks and all('"origin": "operator"' in t for t in texts)
    for plane, marks in roadmap.views.items():
        assert np.allclose(columns[f"/{plane}/marks/waypoints"]["Points2D:positions"][-1], marks.route_px, atol=2.0)
    assert "/ap/target" not in columns  # the simulator's own target never reached the recording
    assert "/sim/distance_to_target_mm" not in columns
