"""The viser page of a run being estimated, filled stage by stage, then the whole debugger.

:class:`LivePage` takes the page served before the run (:class:`.progress.ProgressPage`:
title, progress line, crops). Each live view of the run (``SceneRun.live``, from
:class:`episurf_viz.run.live.LiveFeed`) that can be shown replaces the page with the
debugger of the stages done so far (:class:`episurf_viz.viser.app.ViserDebugger`, whose
Stage buttons list them, with the progress line on top); :meth:`LivePage.finish` shows the
finished run with its Re-run actions. The open pages follow without a reload::

    start = ProgressPage(port=8080)
    start.show_inputs(inputs)
    page = LivePage(start)
    feed = LiveFeed(inputs, trace, command, sinks=[page.show_run])
    sr = estimate_scene(inputs, progress=page.progress.stage, trace=trace, command=command)
    feed.close()
    page.finish(sr, actions)
"""

from __future__ import annotations

import time

from episurf_viz.run.actions import SceneActions
from episurf_viz.run.scene_run import SceneRun
from episurf_viz.view import viewable
from episurf_viz.viser.app import ViserDebugger
from episurf_viz.viser.progress import ProgressPage


class LivePage:
    """One run's viser page while it is estimated, then its debugger.

    Attributes:
        progress: the :class:`ProgressPage` it builds on (its server, its progress line);
        ``url``: the page's address.
        debugger: the :class:`ViserDebugger` on the page (None until a stage can be shown).
        shown_at: per Stage button, when it first showed (``time.perf_counter()``).
    """

    def __init__(self, progress: ProgressPage):
        self.progress = progress
        self.url = progress.url
        self.debugger: ViserDebugger | None = None
        self.shown_at: dict[str, float] = {}

    def show_run(self, sr: SceneRun, actions: SceneActions | None = None) -> None:
        """Show a live view of the run (the cameras, crops and GT before any stage ends), or
        the finished run (with its Re-run ``actions``), once it can be shown (a run without
        GT when it is done): the debugger built on the page's server at the first, rebuilt
        at each later (the stage the user chose kept)."""
        if not viewable(sr):
            return
        with self.progress.lock:
            if self.debugger is None:
                server = self.progress.server
                server.gui.reset()
                server.scene.reset()
                self.debugger = ViserDebugger(sr, actions=actions, server=server)
                self.progress.follow(self.debugger.show_progress)
            else:
                self.debugger.show_run(sr, actions)
            now = time.perf_counter()
            for label in self.debugger.panels:
                self.shown_at.setdefault(label, now)

    def finish(self, sr: SceneRun, actions: SceneActions | None = None) -> ViserDebugger:
        """Show the finished run with its Re-run ``actions``; the progress line says done."""
        self.show_run(sr, actions)
        self.progress.done()
        return self.debugger

    def wait(self) -> None:
        """Keep the calling (main) thread alive until :meth:`stop` or Ctrl+C."""
        self.progress.wait()

    def stop(self) -> None:
        """Stop the debugger's play thread, the progress line and the server (idempotent)."""
        if self.debugger is not None:
            self.debugger.stop()
        self.progress.stop()
