"""rerun: stage 6, the refinement trajectory on the ``refine_iter`` timeline."""

from __future__ import annotations

import rerun as rr

from episurf_viz.rerun import entities
from episurf_viz.rerun.common import pose_track, scalar_series
from episurf_viz.view import RunView, style


def log_refinement(rec: rr.RecordingStream, vm: RunView) -> None:
    rv = vm.refinement
    if rv is None:
        return
    color = (*style.REFINE_COLOR, 160)
    steps = pose_track(rec, entities.REFINE, entities.TIMELINE_REFINE, rv.poses, vm.scene, color)
    scalar_series(
        rec, entities.PLOT_REFINE_OBJECTIVE, "objective", steps, rv.objective, style.REFINE_COLOR
    )
    if rv.pose_err is not None:
        scalar_series(
            rec,
            entities.PLOT_REFINE_POSE_ERR,
            "pose error (mm)",
            steps,
            rv.pose_err,
            style.ERROR_SERIES_COLOR,
        )
