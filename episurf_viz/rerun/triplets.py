"""rerun: stage 4, the best triplets by SNR on the ``triplet`` timeline."""

from __future__ import annotations

import numpy as np
import rerun as rr

from episurf_viz.rerun import entities
from episurf_viz.rerun.common import closed, mesh, radius, scalar_series, transform_columns
from episurf_viz.view import RunView, style


def log_triplets(rec: rr.RecordingStream, vm: RunView) -> None:
    tv = vm.triplets
    if tv is None:
        return
    r = 0.4 * radius(vm.scene)
    for t in range(tv.n):
        rec.set_time(entities.TIMELINE_TRIPLET, sequence=t)
        rec.log(
            entities.TRIPLET_X,
            rr.LineStrips3D([closed(tv.x[t])], colors=[style.TRIANGLE_X_COLOR], radii=r),
        )
        rec.log(
            entities.TRIPLET_C_POSE,
            rr.LineStrips3D([closed(tv.c_pose[t])], colors=[style.TRIANGLE_C_COLOR], radii=r),
        )
        if tv.c_gt is not None:
            rec.log(
                entities.TRIPLET_C_GT,
                rr.LineStrips3D([closed(tv.c_gt[t])], colors=[style.GT_COLOR], radii=r),
            )
        if t == 0:
            rec.log(entities.TRIPLET_POSE_MESH, mesh(vm.scene, (*style.GHOST_COLOR, 120)))
    rec.reset_time()
    steps = [rr.TimeColumn(entities.TIMELINE_TRIPLET, sequence=np.arange(tv.n))]
    rec.send_columns(entities.TRIPLET_POSE, indexes=steps, columns=transform_columns(tv.poses))
    scalar_series(rec, entities.PLOT_TRIPLET_SNR, "SNR", steps, tv.snr, style.SNR_COLOR)
    if tv.pose_err is not None:
        scalar_series(
            rec,
            entities.PLOT_TRIPLET_POSE_ERR,
            "pose error (mm)",
            steps,
            tv.pose_err,
            style.ERROR_SERIES_COLOR,
        )
