"""The viser page before a run can be shown: the run's title, a progress line and its crops.

It imports viser alone (not the estimator or the view model), so that ``scene`` serves it
first, before it reads its inputs: the line says what is being done and for how long
(preparing the run, then each estimator stage, or the error that stopped it), and the crops
the estimator sees appear when they are built. :class:`episurf_viz.viser.live.LivePage`
then builds the debugger on the same server and the line moves into it (:meth:`follow`)::

    page = ProgressPage(port=8080)
    page.show_inputs(inputs)
    page.stage("score hypotheses")
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import viser

if TYPE_CHECKING:
    from episurf_viz.run.scene_run import SceneInputs


class ProgressPage:
    """A viser server with a title, a progress line (updated twice a second) and the crops.

    Attributes:
        server: the ``viser.ViserServer``; ``url``: its local address; ``port``.
        text: the progress line now (markdown); ``error``: the line :meth:`fail` set,
        without markdown ("" until then).
    """

    def __init__(self, port: int = 8080, host: str = "127.0.0.1"):
        """Start the server (a busy ``port`` is skipped: see ``url``)."""
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = int(self.server.get_port())
        self.url = f"http://127.0.0.1:{self.port}"
        self.lock = threading.RLock()
        self._start = time.perf_counter()
        self._doing = "preparing the run: the dataset, the model, the crops"
        self._stage: tuple[str, float] | None = None  # (name, start) of the stage running
        self.text, self.error = self._doing, ""
        gui = self.server.gui
        self._title = gui.add_markdown("**EpiSurfEmb debugger**")
        self._line = gui.add_markdown(self.text)
        self._show: Callable[[str], None] = lambda text: setattr(self._line, "content", text)
        self._ended, self._stopped = threading.Event(), threading.Event()
        threading.Thread(target=self._tick, name="progress-line", daemon=True).start()

    def show_inputs(self, inputs: SceneInputs) -> None:
        """The run's title and each crop (``inputs.crops.views[k].rgb``) under the line."""
        crops = inputs.crops
        with self.lock:
            self._title.content = (
                f"**EpiSurfEmb debugger**: scene {inputs.scene_id:06d}, group "
                f"{inputs.group.group_id}, object {crops.obj_id}, {len(crops.views)} views"
            )
            for k, view in enumerate(crops.views):
                label = f"view {k} (image {view.im_id})"
                self.server.gui.add_image(view.rgb, label=label, format="jpeg")
            self._doing = "estimating: starting"
            self._say(self._running())

    def stage(self, name: str) -> None:
        """The estimator's progress callback: ``name`` is the stage now running."""
        with self.lock:
            self._stage = (name, time.perf_counter())
            self._say(self._running())

    def fail(self, message: str) -> None:
        """Show why the run stopped (and stop the clock)."""
        with self.lock:
            self._ended.set()
            name = self._stage[0] if self._stage else "preparing the run"
            self.error = f"the estimate stopped in {name}: {message}"
            self._say(f"**{self.error}**")

    def done(self) -> None:
        """The run is shown: the line says how long it took (and the clock stops)."""
        with self.lock:
            self._ended.set()
            self._say(f"done in {time.perf_counter() - self._start:.1f} s")

    def follow(self, show: Callable[[str], None]) -> None:
        """From now on, show the line with ``show(text)`` (the debugger's own line), now too."""
        with self.lock:
            self._show = show
            show(self.text)

    def wait(self) -> None:
        """Keep the calling (main) thread alive until :meth:`stop` or Ctrl+C."""
        while not self._stopped.wait(0.2):
            pass

    def stop(self) -> None:
        """Stop the clock and the server (idempotent)."""
        self._ended.set()
        if not self._stopped.is_set():
            self._stopped.set()
            self.server.stop()

    def _running(self) -> str:
        now = time.perf_counter()
        if self._stage is None:
            return f"{self._doing} ({now - self._start:.1f} s)"
        name, since = self._stage
        return f"**estimating**: {name} ({now - since:.1f} s; {now - self._start:.1f} s in all)"

    def _say(self, text: str) -> None:
        self.text = text
        self._show(text)

    def _tick(self) -> None:
        while not self._ended.wait(0.5):
            with self.lock:
                if not self._ended.is_set():
                    self._say(self._running())
