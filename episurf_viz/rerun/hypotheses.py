"""rerun: stage 5, every hypothesis by rank of total score on the ``hypothesis`` timeline."""

from __future__ import annotations

import rerun as rr

from episurf_viz.rerun.common import pose_track, scalar_series
from episurf_viz.view import RunView, style


def log_hypotheses(rec: rr.RecordingStream, vm: RunView) -> None:
    hv = vm.hypotheses
    if hv is None:
        return
    color = (*style.GHOST_COLOR, 140)
    steps = pose_track(rec, "world/hypothesis", "hypothesis", hv.poses, vm.scene, color)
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
