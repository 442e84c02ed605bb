"""viser: the Refinement panel; the estimate mesh follows the chosen iterate."""

from __future__ import annotations

from dataclasses import dataclass

import viser

from core.trace import REFINE_DEFINITION
from episurf_viz.view import style
from episurf_viz.viser.common import definition_md, set_pose
from episurf_viz.viser.context import PanelContext


@dataclass
class RefinementHandles:
    """The iterate slider (the last iterate first), the play toggle, the iterate's text."""

    slider: viser.GuiSliderHandle
    play: viser.GuiCheckboxHandle
    info: viser.GuiMarkdownHandle


class RefinementPanel:
    """The Refinement panel: moves ``est_mesh`` (the scene's estimate mesh) to the chosen
    iterate while the refinement stage is shown (:meth:`show`) and back (:meth:`leave`)."""

    def __init__(self, ctx: PanelContext, est_mesh: viser.MeshHandle):
        self.ctx, self.est_mesh = ctx, est_mesh
        gui, rv = ctx.gui, ctx.vm.refinement
        n_it = rv.n if rv is not None else 1
        slider = gui.add_slider(
            "Refinement iterate", 0, max(n_it - 1, 1), 1, max(n_it - 1, 0), disabled=rv is None
        )
        slider.on_update(ctx.guard.locked(self._on_slider))
        self.handles = RefinementHandles(
            slider, gui.add_checkbox("Play refinement", False), gui.add_markdown("")
        )
        with gui.add_folder("What the objective is", expand_by_default=False):
            gui.add_markdown(definition_md(REFINE_DEFINITION))
        if rv is not None:
            self.show(rv.n - 1, move_estimate=False)

    @property
    def iterate(self) -> int:
        return int(self.handles.slider.value)

    def _on_slider(self) -> None:
        if self.ctx.vm.refinement is None:
            return
        self.ctx.enter("Refinement")
        self.show(self.iterate)

    def show(self, i: int, move_estimate: bool = True) -> None:
        """Show iterate ``i``: the estimate mesh at its pose (``move_estimate``), in the
        refinement colour, and its numbers."""
        rv = self.ctx.vm.refinement
        i = min(max(int(i), 0), rv.n - 1)
        if move_estimate:
            set_pose(self.est_mesh, rv.poses[i])
            self.est_mesh.color = style.REFINE_COLOR
        self.handles.info.content = rv.text(i)

    def leave(self) -> None:
        """The estimate mesh back at the estimate, in its own colour."""
        set_pose(self.est_mesh, self.ctx.vm.scene.est_pose)
        self.est_mesh.color = style.EST_COLOR

    def advance_if_playing(self) -> None:
        """One iterate on (wrapping) while the play toggle is on (the play thread's tick)."""
        s = self.handles.slider
        if self.handles.play.value and not s.disabled:
            lo, hi = int(s.min), int(s.max)
            s.value = lo + (int(s.value) - lo + 1) % (hi - lo + 1)
