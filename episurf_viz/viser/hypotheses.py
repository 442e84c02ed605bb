"""viser: the Hypothesis panel (rank slider, score terms) and the hypothesis ghost."""

from __future__ import annotations

from typing import TYPE_CHECKING

from core.trace import SCORE_DEFINITION

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger


def definition_md(text: str) -> str:
    """A definition from core.trace as markdown (its first line bold, the rest as written)."""
    first, *rest = text.splitlines()
    return f"**{first}**  \n" + "\n".join(rest)


def build_nodes(dbg: ViserDebugger) -> None:
    dbg.handles["hyp_ghost"] = dbg.add_ghost("/stage_hypotheses/ghost")


def build_gui(dbg: ViserDebugger) -> None:
    gui, g, hv = dbg.server.gui, dbg.gui, dbg.vm.hypotheses
    n = hv.n if hv is not None else None
    dbg.add_stepper("hyp", "Hypothesis rank", "hypothesis", n, lambda: _on_slider(dbg))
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
