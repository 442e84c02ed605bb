"""rerun: stage 5, every hypothesis by rank of total score on the ``hypothesis`` timeline."""

from __future__ import annotations

import rerun as rr

from episurf_viz.rerun import entities
from episurf_viz.rerun.common import pose_track, scalar_series
from episurf_viz.view import RunView, style


def log_hypotheses(rec: rr.RecordingStream, vm: RunView) -> None:
    hv = vm.hypotheses
    if hv is None:
        return
    color = (*style.GHOST_COLOR, 140)
    steps = pose_track(
        rec, entities.HYPOTHESIS, entities.TIMELINE_HYPOTHESIS, hv.poses, vm.scene, color
    )
    terms = {"total": hv.total, "mask": hv.mask, "corr": hv.corr}
    for name in entities.SCORE_TERMS:
        path = entities.hypothesis_score(name)
        scalar_series(rec, path, name, steps, terms[name], style.SCORE_COLORS[name])
    if hv.pose_err is not None:
        scalar_series(
            rec,
            entities.PLOT_HYPOTHESIS_POSE_ERR,
            "pose error (mm)",
            steps,
            hv.pose_err,
            style.ERROR_SERIES_COLOR,
        )
    texts = [hv.line(rank) for rank in range(hv.n)]
    rec.send_columns(
        entities.INFO_HYPOTHESIS, indexes=steps, columns=rr.TextLog.columns(text=texts)
    )
