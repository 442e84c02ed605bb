"""viser: the draws stage's nodes (one u1: its ray, p(c|u1) on the surface, the epipolar
lines with p(u2|u1,c), the valid u2s, their rays and x's), all from
:class:`episurf_viz.view.draws.DrawView`, and the Draw panel that steps through the run's
draws. The Probe panel (:mod:`.probe`) shows its probes on the same nodes."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser

from episurf_viz.view import style
from episurf_viz.view.draws import DrawView
from episurf_viz.viser.common import LINE_KW, POINTS_KW, pose_kw, set_lines, set_points
from episurf_viz.viser.context import PanelContext, Stepper


@dataclass
class DrawNodes:
    """The draws stage's nodes (under ``/stage_draws``).

    Attributes:
        u1: marker on its frustum's image plane; ``ray1``: u1's ray.
        heat_frame: the object at the reference pose; ``heat``: p(c|u1) on its surface
            samples; ``c``: the drawn object points.
        epi: the epipolar lines (on the other views' image planes); ``u2_density``:
            p(u2|u1,c) along them; ``u2``: the valid u2s; ``rays2``: their rays.
        x: the valid triangulated points, in error colours.
    """

    u1: viser.IcosphereHandle
    ray1: viser.LineSegmentsHandle
    heat_frame: viser.FrameHandle
    heat: viser.PointCloudHandle
    c: viser.PointCloudHandle
    epi: viser.LineSegmentsHandle
    u2_density: viser.PointCloudHandle
    u2: viser.PointCloudHandle
    rays2: viser.LineSegmentsHandle
    x: viser.PointCloudHandle


def _build_nodes(ctx: PanelContext) -> DrawNodes:
    sc, d, mark = ctx.scene, ctx.diameter, ctx.pt_mark
    vs = ctx.vm.scene
    z = np.zeros((1, 3), np.float32)
    zs = np.zeros((1, 2, 3), np.float32)
    return DrawNodes(
        u1=sc.add_icosphere(
            "/stage_draws/u1", radius=4.0 * mark, color=style.U1_COLOR, subdivisions=2
        ),
        ray1=sc.add_line_segments("/stage_draws/ray1", zs, style.U1_COLOR, **LINE_KW),
        heat_frame=sc.add_frame("/stage_draws/obj", show_axes=False, **pose_kw(vs.ref_pose)),
        heat=sc.add_point_cloud(
            "/stage_draws/obj/p_c",
            vs.surface,
            style.heat_colors(np.zeros(len(vs.surface))),
            point_size=d / 80.0,
            **POINTS_KW,
        ),
        c=sc.add_point_cloud(
            "/stage_draws/obj/c", z, style.PALETTE[:1], point_size=d / 25.0, **POINTS_KW
        ),
        epi=sc.add_line_segments("/stage_draws/epi", zs, style.LINE_COLOR, **LINE_KW),
        u2_density=sc.add_point_cloud(
            "/stage_draws/p_u2", z, (0, 0, 0), point_size=1.6 * mark, **POINTS_KW
        ),
        u2=sc.add_point_cloud(
            "/stage_draws/u2", z, style.PALETTE[:1], point_size=5.0 * mark, **POINTS_KW
        ),
        rays2=sc.add_line_segments(
            "/stage_draws/rays2", zs, (200, 200, 200), thickness=1.2, thickness_units="screen"
        ),
        x=sc.add_point_cloud(
            "/stage_draws/x", z, style.PALETTE[:1], point_size=d / 35.0, **POINTS_KW
        ),
    )


class DrawStage:
    """The draws stage: its nodes and the u1 they show (a draw of the run or a probe).

    Attributes:
        nodes: :class:`DrawNodes`; ``current``: the :class:`DrawView` shown (None before
            the first); ``c_choice``: the drawn c whose p(u2|u1,c) the lines show (None:
            the mean over c).
    """

    def __init__(self, ctx: PanelContext):
        self.geoms = ctx.geoms
        self.nodes = _build_nodes(ctx)
        self.current: DrawView | None = None
        self.c_choice: int | None = None
        self._listeners: list[Callable[[DrawView], None]] = []

    def on_show(self, fn: Callable[[DrawView], None]) -> None:
        """Call ``fn(dv)`` after each :meth:`show`."""
        self._listeners.append(fn)

    def choose_c(self, c: int | None) -> None:
        """Show p(u2|u1,c) of drawn c ``c`` along the lines (None: the mean over c)."""
        self.c_choice = c
        if self.current is not None:
            self.show(self.current)

    def show(self, dv: DrawView) -> None:
        """Update every node in place for ``dv``."""
        h, geoms = self.nodes, self.geoms
        self.current = dv
        h.u1.position = geoms[dv.view].plane_points(dv.pix[None])[0]
        set_lines(h.ray1, dv.ray1[None], style.U1_COLOR)
        h.heat.colors = dv.p_c_colors
        set_points(h.c, dv.c, dv.c_colors)
        segs = [
            geoms[ln.view].plane_points(ln.segment) for ln in dv.lines if ln.segment is not None
        ]
        set_lines(h.epi, np.array(segs).reshape(-1, 2, 3), style.LINE_COLOR)
        c = None if self.c_choice is None else min(self.c_choice, len(dv.c) - 1)
        views, pix, cols = dv.line_points(c)
        pts = [geoms[v].plane_points(p, lift=0.99) for v, p in zip(views, pix, strict=True)]
        set_points(h.u2_density, np.concatenate(pts) if pts else np.zeros((0, 3)), cols)
        ok = dv.valid
        u2_pts = np.zeros((*ok.shape, 3))
        for w in np.unique(dv.u2_view[ok]):
            sel = ok & (dv.u2_view == w)
            u2_pts[sel] = geoms[int(w)].plane_points(dv.u2_pix[sel])
        set_points(h.u2, u2_pts[ok], dv.x_colors[ok])
        ray_cols = np.broadcast_to(dv.c_colors[:, None], (*ok.shape, 3))[ok]
        set_lines(h.rays2, dv.rays2[ok], ray_cols)
        set_points(h.x, dv.x[ok], dv.x_colors[ok])
        for fn in self._listeners:
            fn(dv)


@dataclass
class DrawHandles:
    """The Draw panel: the draw stepper, the play toggle, the c choice, the draw's text."""

    stepper: Stepper
    play: viser.GuiCheckboxHandle
    c_choice: viser.GuiDropdownHandle
    info: viser.GuiMarkdownHandle


class DrawPanel:
    """The Draw panel: any draw of the run (traced, or recomputed exactly by the view model)
    on the draws stage's nodes; moving its stepper enters the Draw panel."""

    ALL_C = "all c"

    def __init__(self, ctx: PanelContext, stage: DrawStage):
        self.ctx, self.stage = ctx, stage
        gui, vm = ctx.gui, ctx.vm
        stepper = ctx.stepper("Draw", "draw", vm.n_draws or None, self._on_step)
        play = gui.add_checkbox("Play draws", False)
        C = int(vm.sr.config.n_c_per_u1)
        self._c_of_label: dict[str, int | None] = {self.ALL_C: None}
        self._c_of_label.update({f"c{i}": i for i in range(C)})
        choice = gui.add_dropdown(
            "p(u2|u1,c) of", tuple(self._c_of_label), initial_value=self.ALL_C
        )
        choice.on_update(ctx.guard.locked(lambda: stage.choose_c(self._c_of_label[choice.value])))
        self.handles = DrawHandles(stepper, play, choice, gui.add_markdown(""))
        stage.on_show(lambda dv: setattr(self.handles.info, "content", dv.text(ctx.diameter)))

    def _on_step(self) -> None:
        n = self.ctx.vm.n_draws
        if n == 0:
            return
        k = int(np.clip(self.handles.stepper.value, 0, n - 1))
        self.stage.show(self.ctx.vm.draw(k))
        self.ctx.enter("Draw")

    def advance_if_playing(self) -> None:
        """One step on while the play toggle is on (the play thread's tick)."""
        if self.handles.play.value:
            self.handles.stepper.step(1)
