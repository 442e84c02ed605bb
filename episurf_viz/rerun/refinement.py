"""rerun: stage 6, the refinement trajectory on the ``refine_iter`` timeline."""

from __future__ import annotations

import numpy as np
import rerun as rr

from episurf_viz.rerun.common import mesh, scalar_series, transform_columns
from episurf_viz.view import RunView, style


def log_refinement(rec: rr.RecordingStream, vm: RunView) -> None:
    rv = vm.refinement
    if rv is None:
        return
    steps = [rr.TimeColumn("refine_iter", sequence=np.arange(rv.n))]
    rec.set_time("refine_iter", sequence=0)
    rec.log("world/refine/mesh", mesh(vm.scene, (*style.REFINE_COLOR, 160)))
    rec.reset_time()
    rec.send_columns("world/refine", indexes=steps, columns=transform_columns(rv.poses))
    scalar_series(
        rec, "plots/refine/objective", "objective", steps, rv.objective, style.REFINE_COLOR
    )
    if rv.pose_err is not None:
        scalar_series(
            rec,
            "plots/refine/pose_err_mm",
            "pose error (mm)",
            steps,
            rv.pose_err,
            style.ERROR_SERIES_COLOR,
        )
