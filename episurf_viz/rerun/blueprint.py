"""rerun: the recording's default layout (big 3D world view, plots and text, crops)."""

from __future__ import annotations

import numpy as np
import rerun.blueprint as rrb

from episurf_viz.rerun import entities
from episurf_viz.view import RunView


def _oblique(away: np.ndarray) -> np.ndarray:
    """Unit direction 40 degrees above the table, on the side of ``away`` (world z up)."""
    flat = np.array([away[0], away[1], 0.0])
    if np.linalg.norm(flat) < 1e-6:
        flat = np.array([1.0, 0.0, 0.0])
    flat /= np.linalg.norm(flat)
    el = np.deg2rad(40.0)
    return np.cos(el) * flat + np.array([0.0, 0.0, np.sin(el)])


def build_blueprint(vm: RunView) -> rrb.Blueprint:
    """The default layout: big 3D world view, plots and text on the right, crops below."""
    sc = vm.scene
    n = len(sc.cameras)
    target = sc.ref_pose[:3, 3]
    cams = np.stack([c.world_T_cam[:3, 3] for c in sc.cameras])
    eye = target + 2.5 * sc.diameter * _oblique(cams.mean(axis=0) - target)
    views = [entities.view(i) for i in range(n)]
    hidden = [f"- {v.full}/**" for v in views]
    world = rrb.Spatial3DView(
        origin=entities.WORLD,
        name="world (mm)",
        contents=["+ $origin/**", *hidden],
        eye_controls=rrb.EyeControls3D(position=eye, look_target=target, eye_up=[0, 0, 1]),
    )
    surface = rrb.Spatial3DView(
        origin=entities.DRAW_SURFACE, name="p(c|u1) on the surface (object frame)"
    )
    plots = rrb.Tabs(
        surface,
        rrb.BarChartView(origin=entities.PLOT_DRAW_P_U2, name="p(u2|u1,c0)"),
        rrb.TimeSeriesView(origin=entities.PLOT_TRIPLET_SNR, name="triplet SNR"),
        rrb.TimeSeriesView(origin=entities.PLOT_TRIPLET_POSE_ERR, name="triplet error"),
        rrb.TimeSeriesView(origin=entities.PLOT_HYPOTHESIS_SCORE, name="hypothesis scores"),
        rrb.TimeSeriesView(origin=entities.PLOT_HYPOTHESIS_POSE_ERR, name="hypothesis error"),
        rrb.TextLogView(origin=entities.INFO_HYPOTHESIS, name="hypotheses"),
        rrb.TimeSeriesView(origin=entities.PLOT_REFINE_OBJECTIVE, name="refine objective"),
        rrb.TimeSeriesView(origin=entities.PLOT_REFINE_POSE_ERR, name="refine error"),
    )
    side = rrb.Vertical(
        rrb.Tabs(
            rrb.TextDocumentView(origin=entities.INFO_SUMMARY, name="summary"),
            rrb.TextDocumentView(origin=entities.INFO_CONFIG, name="config"),
        ),
        plots,
        row_shares=[1, 1],
    )
    crops = rrb.Horizontal(
        *[rrb.Spatial2DView(origin=v.crop, name=f"crop v{i}") for i, v in enumerate(views)],
        name="crops",
    )
    fulls = rrb.Horizontal(
        *[rrb.Spatial2DView(origin=v.full, name=f"image v{i}") for i, v in enumerate(views)],
        name="full images",
    )
    tabs = [crops, fulls]
    if vm.detections is not None:  # a linked-set run: its Detections stage first
        dets = [
            rrb.Spatial2DView(origin=entities.detection_image(k).image, name=f"image {g.im_id}")
            for k, g in enumerate(vm.detections.images)
        ]
        text = rrb.TextDocumentView(origin=entities.INFO_DETECTIONS, name="unlinked")
        tabs.insert(0, rrb.Horizontal(*dets, text, name="detections"))
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(world, side, column_shares=[2, 1]),
            rrb.Tabs(*tabs),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=entities.TIMELINE_DRAW, state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )
