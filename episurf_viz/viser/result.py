"""viser: the Result panel (errors and timings) and the stage descriptions."""

from __future__ import annotations

from typing import TYPE_CHECKING

from episurf_viz.view.summary import STAGE_TEXT, result_markdown

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger

__all__ = ["STAGE_TEXT", "build_gui"]


def build_gui(dbg: ViserDebugger) -> None:
    dbg.gui["errors"] = dbg.server.gui.add_markdown(result_markdown(dbg.sr))
