"""rerun: stage 4, the best triplets by SNR on the ``triplet`` timeline."""

from __future__ import annotations

import numpy as np
import rerun as rr

from episurf_viz.rerun import entities
from episurf_viz.rerun.common import mesh, radius, scalar_series, transform_columns
from episurf_viz.view import RunView, style


def log_triplets(rec: rr.RecordingStream, vm: RunView) -> None:
    tv = vm.triplets
    if tv is None:
        return
    r = 0.4 * radius(vm.scene)
    rec.set_time(entities.TIMELINE_TRIPLET, sequence=0)
    rec.log(entities.TRIPLET_POSE_MESH, mesh(vm.scene, (*style.GHOST_COLOR, 120)))
    rec.reset_time()
    steps = [rr.TimeColumn(entities.TIMELINE_TRIPLET, sequence=np.arange(tv.n))]
    # one row per triplet and entity, sent as columns (one log call per triplet and entity
    # took ~0.5 s for 1,000 triplets)
    for path, tris, color in (
        (entities.TRIPLET_X, tv.x, style.TRIANGLE_X_COLOR),
        (entities.TRIPLET_C_POSE, tv.c_pose, style.TRIANGLE_C_COLOR),
        (entities.TRIPLET_C_GT, tv.c_gt, style.GT_COLOR),
    ):
        if tris is None:
            continue
        strips = np.concatenate([tris, tris[:, :1]], axis=1)  # (n, 4, 3) closed triangles
        columns = rr.LineStrips3D.columns(
            strips=list(strips),
            colors=np.tile(np.asarray(color, dtype=np.uint8), (tv.n, 1)),
            radii=np.full(tv.n, r, dtype=np.float32),
        )
        rec.send_columns(path, indexes=steps, columns=columns)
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
