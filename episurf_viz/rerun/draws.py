"""rerun: stages 1-3 of each traced draw, on the ``draw`` timeline (its view model:
:mod:`episurf_viz.view.draws`)."""

from __future__ import annotations

import numpy as np
import rerun as rr

from episurf_viz.rerun import entities
from episurf_viz.rerun.common import empty2d, radius, rr_px, transform
from episurf_viz.view import RunView, style
from episurf_viz.view.draws import DrawView


def log_draws(rec: rr.RecordingStream, vm: RunView) -> None:
    sc = vm.scene
    rec.log(entities.DRAW_SURFACE, transform(sc.ref_pose), static=True)
    for i, dv in enumerate(vm.traced_views()):
        rec.set_time(entities.TIMELINE_DRAW, sequence=i)
        if i == 0:
            rec.log(entities.DRAW_P_C, rr.Points3D(sc.surface, radii=radius(sc)))
        _log_2d(rec, vm, dv)
        _log_3d(rec, vm, dv)
    rec.reset_time()


def _log_2d(rec: rr.RecordingStream, vm: RunView, dv: DrawView) -> None:
    line_views, line_pix, line_cols = dv.line_points()
    lines = {ln.view: ln for ln in dv.lines}
    kept = dict(zip(line_views, line_pix, strict=True))
    starts = np.cumsum([0] + [len(p) for p in line_pix])
    col_of = {v: line_cols[starts[k] : starts[k + 1]] for k, v in enumerate(line_views)}
    for cam in vm.scene.cameras:
        v = cam.index
        paths = entities.view(v)
        if v == dv.view:
            u1 = rr.Points2D(
                rr_px(dv.pix[None]),
                radii=3.0,
                colors=[style.U1_COLOR],
                labels=[f"u1 ({dv.label})"],
                draw_order=30.0,
            )
        else:
            u1 = rr.Points2D(empty2d())
        rec.log(paths.u1, u1)
        ln = lines.get(v)
        if ln is not None and ln.segment is not None:
            rec.log(
                paths.epiline,
                rr.LineStrips2D(
                    [rr_px(ln.segment)], colors=[style.LINE_COLOR], radii=0.5, draw_order=15.0
                ),
            )
        else:
            rec.log(paths.epiline, rr.LineStrips2D([]))
        if v in kept and len(kept[v]):
            rec.log(
                paths.p_u2,
                rr.Points2D(rr_px(kept[v]), radii=1.2, colors=col_of[v], draw_order=20.0),
            )
        else:
            rec.log(paths.p_u2, rr.Points2D(empty2d()))
        sel = dv.valid & (dv.u2_view == v)
        ci, ki = np.nonzero(sel)
        rec.log(
            paths.u2,
            rr.Points2D(
                rr_px(dv.u2_pix[sel].reshape(-1, 2)),
                radii=2.0,
                colors=dv.x_colors[sel].reshape(-1, 3),
                labels=[f"c{c} u2 {k}" for c, k in zip(ci, ki, strict=True)],
                show_labels=False,
                draw_order=25.0,
            ),
        )
    rec.log(entities.PLOT_DRAW_P_U2, rr.BarChart(dv.first_c_bars(), color=style.LINE_COLOR))


def _log_3d(rec: rr.RecordingStream, vm: RunView, dv: DrawView) -> None:
    r = radius(vm.scene)
    sizes = (r * (0.7 + 2.3 * dv.p_c_level**2)).astype(np.float32)  # peaks stand out
    rec.log(entities.DRAW_P_C, rr.Points3D.from_fields(colors=dv.p_c_colors, radii=sizes))
    c_labels = [
        f"c{k}" + (f" err {dv.c_err[k]:.1f} mm" if dv.c_err is not None else "")
        for k in range(len(dv.c))
    ]
    rec.log(
        entities.DRAW_C,
        rr.Points3D(dv.c, radii=5.0 * r, colors=dv.c_colors, labels=c_labels, show_labels=False),
    )
    ok = dv.valid
    rec.log(entities.DRAW_X, rr.Points3D(dv.x[ok], radii=2.0 * r, colors=dv.x_colors[ok]))
    rec.log(
        entities.DRAW_RAY1,
        rr.LineStrips3D([dv.ray1], colors=[style.U1_COLOR], radii=0.5 * r),
    )
    ray_cols = np.broadcast_to(dv.c_colors[:, None], (*ok.shape, 3))[ok]
    rec.log(
        entities.DRAW_RAY2,
        rr.LineStrips3D(list(dv.rays2[ok]), colors=ray_cols, radii=0.3 * r),
    )
