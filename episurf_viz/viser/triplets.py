"""viser: the Triplet panel and its nodes (both triangles and the Kabsch pose's ghost)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from episurf_viz.view import style
from episurf_viz.viser.common import POINTS_KW, add_ghost, set_lines, set_points, set_pose
from episurf_viz.viser.context import PanelContext, Stepper


def triangle_segments(p: np.ndarray) -> np.ndarray:
    """The 3 edges (3, 2, 3) of a triangle with corners ``p`` (3, 3)."""
    return np.stack([p[[0, 1]], p[[1, 2]], p[[2, 0]]]).astype(np.float32)


@dataclass
class TripletHandles:
    """The triplets stage's nodes (the world triangle of x's, the object triangle at the
    triplet's pose, the x's, the pose's ghost) and the panel's stepper and text."""

    world: viser.LineSegmentsHandle
    obj: viser.LineSegmentsHandle
    x: viser.PointCloudHandle
    ghost: viser.MeshHandle
    stepper: Stepper
    info: viser.GuiMarkdownHandle


class TripletPanel:
    """The Triplet panel: the traced triplets by rank (best SNR first); stepping enters it."""

    def __init__(self, ctx: PanelContext):
        self.ctx = ctx
        sc, tv = ctx.scene, ctx.vm.triplets
        z3 = np.zeros((3, 2, 3), np.float32)
        kw = dict(thickness=3.0, thickness_units="screen")
        self.handles = TripletHandles(
            world=sc.add_line_segments("/stage_triplets/world", z3, style.TRIANGLE_X_COLOR, **kw),
            obj=sc.add_line_segments("/stage_triplets/obj", z3, style.TRIANGLE_C_COLOR, **kw),
            x=sc.add_point_cloud(
                "/stage_triplets/x",
                np.zeros((3, 3), np.float32),
                style.TRIANGLE_X_COLOR,
                point_size=ctx.diameter / 30.0,
                **POINTS_KW,
            ),
            ghost=add_ghost(sc, ctx.vm.scene, "/stage_triplets/ghost"),
            stepper=ctx.stepper("Triplet", "triplet", None if tv is None else tv.n, self._on_step),
            info=ctx.gui.add_markdown(""),
        )
        if tv is not None:
            self.show(0)

    def _on_step(self) -> None:
        if self.ctx.vm.triplets is None:
            return
        self.show(self.handles.stepper.value)
        self.ctx.enter("Triplet")

    def show(self, rank: int) -> None:
        """Show the triplet of rank ``rank``."""
        tv, h = self.ctx.vm.triplets, self.handles
        t = tv.at(rank)
        set_pose(h.ghost, t.pose)
        set_lines(h.world, triangle_segments(t.x), style.TRIANGLE_X_COLOR)
        set_lines(h.obj, triangle_segments(t.c_pose), style.TRIANGLE_C_COLOR)
        set_points(h.x, t.x, np.array([style.TRIANGLE_X_COLOR] * 3))
        h.info.content = t.text(tv.n, tv.n_drawn, self.ctx.diameter)
