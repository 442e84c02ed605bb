"""viser: the Hypothesis panel (rank slider, score terms) and the hypothesis ghost."""

from __future__ import annotations

from typing import TYPE_CHECKING

import viser

from core.trace import SCORE_DEFINITION
from episurf_viz.view import style

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger


def definition_md(text: str) -> str:
    """A definition from core.trace as markdown (its first line bold, the rest as written)."""
    first, *rest = text.splitlines()
    return f"**{first}**  \n" + "\n".join(rest)


def build_nodes(dbg: ViserDebugger) -> None:
    vs = dbg.vm.scene
    dbg.handles["hyp_ghost"] = dbg.server.scene.add_mesh_simple(
        "/stage_hypotheses/ghost",
        vertices=vs.verts,
        faces=vs.faces,
        flat_shading=False,
        color=style.GHOST_COLOR,
        opacity=0.5,
    )


def build_gui(dbg: ViserDebugger) -> None:
    gui, g, hv = dbg.server.gui, dbg.gui, dbg.vm.hypotheses
    H = hv.n if hv is not None else 1
    g["hyp_slider"] = gui.add_slider("Hypothesis rank", 0, max(H - 1, 1), 1, 0, disabled=hv is None)
    g["hyp_slider"].on_update(dbg.locked(lambda: _on_slider(dbg)))
    g["hyp_prev"] = gui.add_button("Previous hypothesis", icon=viser.Icon.ARROW_LEFT)
    g["hyp_next"] = gui.add_button("Next hypothesis", icon=viser.Icon.ARROW_RIGHT)
    g["hyp_prev"].on_click(dbg.locked(lambda: dbg.step_slider("hyp_slider", -1)))
    g["hyp_next"].on_click(dbg.locked(lambda: dbg.step_slider("hyp_slider", 1)))
    g["hyp_info"] = gui.add_markdown("")
    with gui.add_folder("What the score is", expand_by_default=False):
        gui.add_markdown(definition_md(SCORE_DEFINITION))


def _on_slider(dbg: ViserDebugger) -> None:
    if dbg.vm.hypotheses is None:
        return
    show(dbg, int(dbg.gui["hyp_slider"].value))
    dbg.enter("hypotheses")


def show(dbg: ViserDebugger, rank: int) -> None:
    hv = dbg.vm.hypotheses
    r = min(max(int(rank), 0), hv.n - 1)
    dbg.set_pose(dbg.handles["hyp_ghost"], hv.poses[r])
    dbg.gui["hyp_info"].content = hv.text(r, dbg.diam)
