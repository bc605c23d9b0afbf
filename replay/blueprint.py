"""The rerun layout of a cell recording: which views there are and what each shows.

Apart from the conversion so that the layout can change (a view added, a panel resized) without touching
how messages become data; the entity paths it names are those ``replay.rerun_converter`` logs.
"""

from __future__ import annotations

__all__ = ["cell_blueprint"]


def cell_blueprint():
    """The layout: the 3D cell with D_ro against D_T under it on the left; the camera's colour (with
    the true and perceived boxes projected into it) and depth, the state lanes, the plots and the event
    log on the right; the time panel on the session's cell time."""
    import rerun.blueprint as rrb    # here, not at the top: ``twincell --help`` must not pay for rerun

    left = rrb.Vertical(
        rrb.Spatial3DView(name="cell", origin="world", line_grid=rrb.LineGrid3D(visible=True, spacing=0.1)),
        rrb.TimeSeriesView(name="D_ro against D_T (m)", origin="plots/distance"),
        row_shares=[3, 1])
    camera = rrb.Horizontal(
        rrb.Spatial2DView(name="colour", origin="world/camera",
                          contents=["$origin/color", "/world/truth/**", "/world/perceived/**"]),
        rrb.Spatial2DView(name="depth", origin="world/camera", contents=["$origin/depth"]))
    plots = rrb.Tabs(
        rrb.TimeSeriesView(name="reward", origin="plots/reward"),
        rrb.TimeSeriesView(name="twin", origin="plots/twin"),
        rrb.TimeSeriesView(name="joints (rad)", origin="plots/joints"),
        rrb.TimeSeriesView(name="gripper (m)", origin="plots/gripper"))
    right = rrb.Vertical(
        camera,
        rrb.StateTimelineView(name="episode, mode, stage, gripper, safety", origin="states"),
        plots,
        rrb.TextLogView(name="events", origin="events"),
        row_shares=[2.2, 1.2, 1.3, 1.3])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]),
                         rrb.TimePanel(timeline="cell_time"))
