"""viser: the Triplet panel and its nodes (both triangles and the Kabsch pose's ghost)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from episurf_viz.view import style

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger


def triangle_segments(p: np.ndarray) -> np.ndarray:
    """The 3 edges (3, 2, 3) of a triangle with corners ``p`` (3, 3)."""
    return np.stack([p[[0, 1]], p[[1, 2]], p[[2, 0]]]).astype(np.float32)


def build_nodes(dbg: ViserDebugger) -> None:
    sc, h, vs = dbg.server.scene, dbg.handles, dbg.vm.scene
    z3 = np.zeros((3, 2, 3), np.float32)
    kw = dict(thickness=3.0, thickness_units="screen")
    h["tri_world"] = sc.add_line_segments("/stage_triplets/world", z3, style.TRIANGLE_X_COLOR, **kw)
    h["tri_obj"] = sc.add_line_segments("/stage_triplets/obj", z3, style.TRIANGLE_C_COLOR, **kw)
    h["tri_x"] = sc.add_point_cloud(
        "/stage_triplets/x",
        np.zeros((3, 3), np.float32),
        style.TRIANGLE_X_COLOR,
        point_size=vs.diameter / 30.0,
        point_shape="circle",
        precision="float32",
    )
    h["tri_ghost"] = dbg.add_ghost("/stage_triplets/ghost")


def build_gui(dbg: ViserDebugger) -> None:
    gui, g, tv = dbg.server.gui, dbg.gui, dbg.vm.triplets
    n = None if tv is None else tv.n
    dbg.add_stepper("triplet", "Triplet", "triplet", n, lambda: _on_slider(dbg))
    g["triplet_info"] = gui.add_markdown("")


def _on_slider(dbg: ViserDebugger) -> None:
    if dbg.vm.triplets is None:
        return
    show(dbg, int(dbg.gui["triplet_slider"].value))
    dbg.enter("triplets")


def show(dbg: ViserDebugger, rank: int) -> None:
    tv, h = dbg.vm.triplets, dbg.handles
    t = tv.at(rank)
    dbg.set_pose(h["tri_ghost"], t.pose)
    dbg.set_lines(h["tri_world"], triangle_segments(t.x), style.TRIANGLE_X_COLOR)
    dbg.set_lines(h["tri_obj"], triangle_segments(t.c_pose), style.TRIANGLE_C_COLOR)
    dbg.set_points(h["tri_x"], t.x, np.array([style.TRIANGLE_X_COLOR] * 3))
    dbg.gui["triplet_info"].content = t.text(tv.n, tv.n_drawn, dbg.diam)
