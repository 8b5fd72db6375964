"""The layout a recording opens with in the Rerun viewer (its blueprint), sent with the recording into the .rrd.

    +----------------------+----------------------+----------------------------+
    | AP: frame, spline,   | LAT: the same        | attention: encoder per     |
    | control points, tip, |                      | plane, decoder cross-      |
    | target               |                      | attention per token        |
    +-------------+--------+--------+-------------+----------------------------+
    | commands    | robot position   | mode changes and warnings | simulator, |
    | (operator / | (insertion mm,   | (text log)                | latency,   |
    | policy)     | rotation deg)    |                           | config ... |
    +-------------+------------------+---------------------------+------------+

Entity paths are console/recorder.py's. The plots share the recording's `time` timeline, so the time cursor
walks through the frames, the commands and the log together.
"""

from __future__ import annotations

DEFAULT_PLANES = ("ap", "lat")
OVERLAYS = ("image", "spline", "control_points", "tip", "target")  # drawn over each plane, in this order


def review_blueprint(planes: tuple[str, ...] = DEFAULT_PLANES):
    """rerun.blueprint.Blueprint for a console recording whose frames have these planes ("ap" first)."""
    import rerun as rr
    import rerun.blueprint as rrb

    # The cross-attention tensor is (token, y, x): show x across, y down, a slider over the tokens (from 0: the tip).
    token_slices = rrb.TensorSliceSelection(
        width=rr.TensorDimensionSelection(2), height=rr.TensorDimensionSelection(1),
        indices=[rr.TensorDimensionIndexSelection(dimension=0, index=0)], slider=[0])
    planes = tuple(planes) or DEFAULT_PLANES
    plane_views = [
        rrb.Spatial2DView(origin=f"/{plane}", contents=[f"/{plane}/{name}" for name in OVERLAYS], name=plane.upper())
        for plane in planes
    ]
    attention = rrb.Vertical(
        rrb.Horizontal(*[rrb.Spatial2DView(origin=f"/{plane}/attention/encoder", name=f"{plane.upper()} encoder attention")
                         for plane in planes]),
        rrb.Horizontal(*[rrb.TensorView(origin=f"/{plane}/attention/cross", name=f"{plane.upper()} cross-attention",
                                        slice_selection=token_slices) for plane in planes]),
        name="Attention",
    )
    commands = rrb.TimeSeriesView(
        name="Commands (normalised)",  # action/*: what was sent (operator or policy); policy/*: what it proposed
        contents=["/action/advance", "/action/rotate", "/policy/advance", "/policy/rotate"],
    )
    position = rrb.Vertical(
        rrb.TimeSeriesView(name="Robot insertion (mm)", contents=["/robot/advance_mm"]),
        rrb.TimeSeriesView(name="Robot rotation (deg)", contents=["/robot/rotate_deg"]),
        name="Robot position",
    )
    log = rrb.TextLogView(name="Mode changes and warnings", contents=["/mode", "/warnings"])
    more = rrb.Tabs(
        rrb.TimeSeriesView(name="Distance to target (mm)", contents=["/sim/distance_to_target_mm"]),
        rrb.TimeSeriesView(name="Tip force (N)", contents=["/sim/tip_force_n"]),
        rrb.TimeSeriesView(name="Shape model confidence", contents=[f"/{plane}/eos_confidence" for plane in planes]),
        rrb.TimeSeriesView(name="Latency (ms)", contents=["/latency/**"]),
        rrb.TextLogView(name="Command source, robot state", contents=["/action/source", "/robot/state"]),
        rrb.TextDocumentView(name="Configuration", origin="/config"),
        name="More",
    )
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*plane_views, attention, column_shares=[3] * len(plane_views) + [2]),
            rrb.Horizontal(commands, position, log, more, column_shares=[3, 2, 3, 2]),
            row_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="time"),  # the time bar only: the views get the height
        auto_layout=False,
        auto_views=False,
    )
