"""rerun: stage 5, every hypothesis by rank of total score on the ``hypothesis`` timeline."""

from __future__ import annotations

import numpy as np
import rerun as rr

from episurf_viz.rerun.common import mesh, scalar_series, transform_columns
from episurf_viz.view import RunView, style


def log_hypotheses(rec: rr.RecordingStream, vm: RunView) -> None:
    hv = vm.hypotheses
    if hv is None:
        return
    steps = [rr.TimeColumn("hypothesis", sequence=np.arange(hv.n))]
    rec.set_time("hypothesis", sequence=0)
    rec.log("world/hypothesis/mesh", mesh(vm.scene, (*style.GHOST_COLOR, 140)))
    rec.reset_time()
    rec.send_columns("world/hypothesis", indexes=steps, columns=transform_columns(hv.poses))
    score = "plots/hypothesis/score"
    for name, vals in (("total", hv.total), ("mask", hv.mask), ("corr", hv.corr)):
        scalar_series(rec, f"{score}/{name}", name, steps, vals, style.SCORE_COLORS[name])
    if hv.pose_err is not None:
        scalar_series(
            rec,
            "plots/hypothesis/pose_err_mm",
            "pose error (mm)",
            steps,
            hv.pose_err,
            style.ERROR_SERIES_COLOR,
        )
    texts = [hv.line(rank) for rank in range(hv.n)]
    rec.send_columns("info/hypothesis", indexes=steps, columns=rr.TextLog.columns(text=texts))
