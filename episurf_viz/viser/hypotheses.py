"""viser: the Hypothesis panel (rank stepper, score terms) and the hypothesis ghost."""

from __future__ import annotations

from dataclasses import dataclass

import viser

from core.trace import SCORE_DEFINITION
from episurf_viz.viser.common import add_ghost, definition_md, set_pose
from episurf_viz.viser.context import PanelContext, Stepper


@dataclass
class HypothesisHandles:
    """The ghost at the chosen rank's pose, the rank stepper and the rank's text."""

    ghost: viser.MeshHandle
    stepper: Stepper
    info: viser.GuiMarkdownHandle


class HypothesisPanel:
    """The Hypothesis panel: the scored hypotheses by total score (rank 0: core's winner);
    stepping enters it."""

    def __init__(self, ctx: PanelContext):
        self.ctx = ctx
        gui, hv = ctx.gui, ctx.vm.hypotheses
        self.handles = HypothesisHandles(
            ghost=add_ghost(ctx.scene, ctx.vm.scene, "/stage_hypotheses/ghost"),
            stepper=ctx.stepper(
                "Hypothesis rank", "hypothesis", None if hv is None else hv.n, self._on_step
            ),
            info=gui.add_markdown(""),
        )
        with gui.add_folder("What the score is", expand_by_default=False):
            gui.add_markdown(definition_md(SCORE_DEFINITION))
        if hv is not None:
            self.show(0)

    def _on_step(self) -> None:
        if self.ctx.vm.hypotheses is None:
            return
        self.show(self.handles.stepper.value)
        self.ctx.enter("Hypothesis")

    def show(self, rank: int) -> None:
        """Show the hypothesis of rank ``rank``."""
        hv = self.ctx.vm.hypotheses
        r = min(max(int(rank), 0), hv.n - 1)
        set_pose(self.handles.ghost, hv.poses[r])
        self.handles.info.content = hv.text(r, self.ctx.diameter)
