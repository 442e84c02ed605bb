"""viser: the Draw and Probe panels and the draws stage's nodes (one u1: its ray, p(c|u1)
on the surface, the epipolar lines with p(u2|u1,c), the valid u2s, their rays and x's),
all from :class:`episurf_viz.view.draws.DrawView`."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from core.trace import Draw
from episurf_viz.view import style
from episurf_viz.view.draws import DrawView

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger


def build_nodes(dbg: ViserDebugger) -> None:
    from episurf_viz.viser.app import pose_kw

    sc, h, d = dbg.server.scene, dbg.handles, dbg.diam
    z = np.zeros((1, 3), np.float32)
    zs = np.zeros((1, 2, 3), np.float32)
    line_kw = dict(thickness=2.0, thickness_units="screen")
    pc_kw = dict(point_shape="circle", precision="float32")
    h["u1"] = sc.add_icosphere(
        "/stage_draws/u1", radius=4.0 * dbg.pt_mark, color=style.U1_COLOR, subdivisions=2
    )
    h["ray1"] = sc.add_line_segments("/stage_draws/ray1", zs, style.U1_COLOR, **line_kw)
    h["heat_frame"] = sc.add_frame(
        "/stage_draws/obj", show_axes=False, **pose_kw(dbg.vm.scene.ref_pose)
    )
    h["heat"] = sc.add_point_cloud(
        "/stage_draws/obj/p_c",
        dbg.surface,
        style.heat_colors(np.zeros(len(dbg.surface))),
        point_size=d / 80.0,
        **pc_kw,
    )
    h["c"] = sc.add_point_cloud(
        "/stage_draws/obj/c", z, style.PALETTE[:1], point_size=d / 25.0, **pc_kw
    )
    h["epi"] = sc.add_line_segments("/stage_draws/epi", zs, style.LINE_COLOR, **line_kw)
    h["u2_density"] = sc.add_point_cloud(
        "/stage_draws/p_u2", z, (0, 0, 0), point_size=1.6 * dbg.pt_mark, **pc_kw
    )
    h["u2"] = sc.add_point_cloud(
        "/stage_draws/u2", z, style.PALETTE[:1], point_size=5.0 * dbg.pt_mark, **pc_kw
    )
    h["rays2"] = sc.add_line_segments(
        "/stage_draws/rays2", zs, (200, 200, 200), thickness=1.2, thickness_units="screen"
    )
    h["x"] = sc.add_point_cloud(
        "/stage_draws/x", z, style.PALETTE[:1], point_size=d / 35.0, **pc_kw
    )


def build_draw_gui(dbg: ViserDebugger) -> None:
    gui, g = dbg.server.gui, dbg.gui
    dbg.add_stepper("draw", "Draw", "draw", dbg.n_draws or None, lambda: _on_draw_slider(dbg))
    g["draw_play"] = gui.add_checkbox("Play draws", False)
    C = int(dbg.sr.config.n_c_per_u1)
    g["draw_c"] = gui.add_dropdown(
        "p(u2|u1,c) of", ["all c"] + [f"c{i}" for i in range(C)], initial_value="all c"
    )
    g["draw_c"].on_update(dbg.locked(lambda: dbg.current is not None and show(dbg, dbg.current)))
    g["draw_info"] = gui.add_markdown("")


def build_probe_gui(dbg: ViserDebugger) -> None:
    gui, g = dbg.server.gui, dbg.gui
    g["probe_view"] = gui.add_dropdown(
        "Probe view",
        [f"view {i} (im {v.im_id})" for i, v in enumerate(dbg.views)],
        initial_value=f"view 0 (im {dbg.views[0].im_id})",
    )
    c = dbg.res // 2
    g["probe_x"] = gui.add_slider("Probe x", 0, dbg.res - 1, 1, c)
    g["probe_y"] = gui.add_slider("Probe y", 0, dbg.res - 1, 1, c)
    for k in ("probe_view", "probe_x", "probe_y"):
        g[k].on_update(dbg.locked(lambda: _probe_from_gui(dbg)))
    g["probe_button"] = gui.add_button("Probe pixel", icon=viser.Icon.CROSSHAIR)
    g["probe_button"].on_click(dbg.locked(lambda: _probe_from_gui(dbg)))
    g["probe_click"] = gui.add_checkbox(
        "Click a camera image to probe", True, hint="click inside a frustum's image"
    )
    g["probe_info"] = gui.add_markdown("")


def _on_draw_slider(dbg: ViserDebugger) -> None:
    if dbg.n_draws == 0:
        return
    k = int(np.clip(dbg.gui["draw_slider"].value, 0, dbg.n_draws - 1))
    show(dbg, dbg.vm.draw(k))
    if dbg.panel != "Draw":
        dbg.select("Draw")


def _probe_from_gui(dbg: ViserDebugger) -> None:
    v = int(dbg.gui["probe_view"].value.split()[1])
    _probe_safe(dbg, v, (int(dbg.gui["probe_x"].value), int(dbg.gui["probe_y"].value)))


def _probe_safe(dbg: ViserDebugger, view: int, pix: tuple[int, int]) -> None:
    """A probe from the GUI: an estimator error is shown in the Probe panel, not raised."""
    try:
        probe(dbg, view, pix)
    except Exception as e:  # e.g. a run whose problem cannot be probed
        dbg.gui["probe_info"].content = f"probe failed: `{type(e).__name__}: {e}`"


def frustum_click_cb(dbg: ViserDebugger, view: int) -> Callable[[Any], None]:
    def cb(event: Any) -> None:
        if dbg._suppress or not dbg.gui["probe_click"].value:
            return
        uv = dbg.geoms[view].pixel_of_ray(event.ray_origin, event.ray_direction)
        if uv is None:
            return
        x, y = (int(round(float(t))) for t in uv)
        if 0 <= x < dbg.res and 0 <= y < dbg.res:
            _probe_safe(dbg, view, (x, y))

    return cb


def probe(dbg: ViserDebugger, view: int, pix: tuple[int, int]) -> Draw:
    """Probe crop pixel ``pix`` = (x, y) of ``view`` live and show it (thread-safe)."""
    with dbg._lock, dbg.server.atomic():
        g = dbg.gui
        dbg.suppress_set(g["probe_view"], g["probe_view"].options[view])
        dbg.suppress_set(g["probe_x"], int(pix[0]))
        dbg.suppress_set(g["probe_y"], int(pix[1]))
        dv = dbg.vm.probe(int(view), (int(pix[0]), int(pix[1])))
        show(dbg, dv)
        if dbg.panel != "Probe":
            dbg.select("Probe")
        g["probe_info"].content = _probe_md(dbg, dv)
        return dv.draw


def _probe_md(dbg: ViserDebugger, dv: DrawView) -> str:
    k = int(np.argmax(dv.p_c))
    lines = [
        f"view {dv.view}, u1 = ({int(dv.pix[0])}, {int(dv.pix[1])}); "
        f"peak p(c|u1) = {dv.p_c[k]:.3g} at surface sample {k}"
    ]
    v = dbg.views[dv.view]
    if v.obj_coords is not None and v.mask_full is not None:
        x, y = int(dv.pix[0]), int(dv.pix[1])
        if v.mask_full[y, x]:
            true = v.obj_coords[y, x].astype(np.float64)
            dist = float(np.linalg.norm(dbg.surface[k] - true))
            lines.append(f"GT surface point here; peak is {dist:.1f} mm from it (no sym.)")
        else:
            lines.append("GT: this pixel is off the object")
    lines.append(dv.text(dbg.diam))
    return "  \n".join(lines)


def color_frustums(dbg: ViserDebugger) -> None:
    """The camera of the shown u1 in the u1 colour while the draws stage is on."""
    for g in dbg.geoms:
        on = dbg.stage == "draws" and dbg.current is not None and dbg.current.view == g.index
        dbg.handles[f"frustum_{g.index}"].color = style.U1_COLOR if on else style.FRUSTUM_COLOR


def _c_choice(dbg: ViserDebugger, C: int) -> int | None:
    choice = dbg.gui["draw_c"].value if "draw_c" in dbg.gui else "all c"
    return None if choice == "all c" else min(int(choice[1:]), C - 1)


def show(dbg: ViserDebugger, dv: DrawView) -> None:
    """Update every node of the draws stage in place for ``dv``."""
    h = dbg.handles
    dbg.current = dv
    geoms = dbg.geoms
    h["u1"].position = geoms[dv.view].plane_points(dv.pix[None])[0]
    dbg.set_lines(h["ray1"], dv.ray1[None], style.U1_COLOR)
    h["heat"].colors = dv.p_c_colors
    dbg.set_points(h["c"], dv.c, dv.c_colors)
    segs = [geoms[ln.view].plane_points(ln.segment) for ln in dv.lines if ln.segment is not None]
    dbg.set_lines(h["epi"], np.array(segs).reshape(-1, 2, 3), style.LINE_COLOR)
    views, pix, cols = dv.line_points(_c_choice(dbg, len(dv.c)))
    pts = [geoms[v].plane_points(p, lift=0.99) for v, p in zip(views, pix, strict=True)]
    dbg.set_points(h["u2_density"], np.concatenate(pts) if pts else np.zeros((0, 3)), cols)
    ok = dv.valid
    u2_pts = np.zeros((*ok.shape, 3))
    for w in np.unique(dv.u2_view[ok]):
        sel = ok & (dv.u2_view == w)
        u2_pts[sel] = geoms[int(w)].plane_points(dv.u2_pix[sel])
    dbg.set_points(h["u2"], u2_pts[ok], dv.x_colors[ok])
    ray_cols = np.broadcast_to(dv.c_colors[:, None], (*ok.shape, 3))[ok]
    dbg.set_lines(h["rays2"], dv.rays2[ok], ray_cols)
    dbg.set_points(h["x"], dv.x[ok], dv.x_colors[ok])
    color_frustums(dbg)
    if "draw_info" in dbg.gui:
        dbg.gui["draw_info"].content = dv.text(dbg.diam)
