"""viser: the Refinement panel; the estimate mesh follows the chosen iterate."""

from __future__ import annotations

from typing import TYPE_CHECKING

from core.trace import REFINE_DEFINITION
from episurf_viz.view import style
from episurf_viz.viser.hypotheses import definition_md

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger


def build_gui(dbg: ViserDebugger) -> None:
    gui, g, rv = dbg.server.gui, dbg.gui, dbg.vm.refinement
    n_it = rv.n if rv is not None else 1
    g["refine_slider"] = gui.add_slider(
        "Refinement iterate", 0, max(n_it - 1, 1), 1, max(n_it - 1, 0), disabled=rv is None
    )
    g["refine_slider"].on_update(dbg.locked(lambda: _on_slider(dbg)))
    g["refine_play"] = gui.add_checkbox("Play refinement", False)
    g["refine_info"] = gui.add_markdown("")
    with gui.add_folder("What the objective is", expand_by_default=False):
        gui.add_markdown(definition_md(REFINE_DEFINITION))


def _on_slider(dbg: ViserDebugger) -> None:
    if dbg.vm.refinement is None:
        return
    dbg.enter("refinement")
    show(dbg, int(dbg.gui["refine_slider"].value))


def show(dbg: ViserDebugger, i: int, move_estimate: bool = True) -> None:
    """Show iterate ``i``: the estimate mesh at its pose (``move_estimate``), in the
    refinement colour, and its numbers."""
    rv = dbg.vm.refinement
    i = min(max(int(i), 0), rv.n - 1)
    if move_estimate:
        dbg.set_pose(dbg.handles["est_mesh"], rv.poses[i])
        dbg.handles["est_mesh"].color = style.REFINE_COLOR
    dbg.gui["refine_info"].content = rv.text(i)


def leave(dbg: ViserDebugger) -> None:
    """The estimate mesh back at the estimate, in its own colour."""
    dbg.set_pose(dbg.handles["est_mesh"], dbg.vm.scene.est_pose)
    dbg.handles["est_mesh"].color = style.EST_COLOR
