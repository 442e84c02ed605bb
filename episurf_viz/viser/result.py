"""viser: the Result panel (errors against GT and timings) and the Masks panel's legend."""

from __future__ import annotations

from dataclasses import dataclass

import viser

from episurf_viz.view.summary import result_markdown
from episurf_viz.viser.context import PanelContext


@dataclass
class ResultHandles:
    """The errors (refined and unrefined) and timings table."""

    errors: viser.GuiMarkdownHandle


class ResultPanel:
    """The Result panel: :func:`episurf_viz.view.summary.result_markdown` of the run."""

    def __init__(self, ctx: PanelContext):
        self.handles = ResultHandles(ctx.gui.add_markdown(result_markdown(ctx.vm.sr)))


class MasksPanel:
    """The Masks panel: what the masks stage's heat map and dots are."""

    TEXT = (
        "Heat map over each crop: the mask probability (dark blue 0 -> yellow 1); "
        "magenta dots: every drawn u1."
    )

    def __init__(self, ctx: PanelContext):
        self.legend = ctx.gui.add_markdown(self.TEXT)
