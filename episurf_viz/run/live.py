"""A run that viewers watch while it is estimated: a trace that tells of each artifact, and a
feed that hands the viewers a live view of the run after each stage.

The estimate emits into a :class:`LiveTrace`; a :class:`LiveFeed` listens to it and, at its
start and when an artifact ends a stage (:data:`STAGE_ENDS`), hands ``SceneRun.live`` (the
inputs and the artifacts so far, no run yet) to each sink in its own thread, so that the
estimate never waits on a viewer. The sinks get every stage in order; after the estimate,
:meth:`LiveFeed.close` waits for them to catch up::

    trace = LiveTrace(draws_wanted=inputs.request.draws)
    feed = LiveFeed(inputs, trace, command, sinks=[page.show_run, recording.update])
    sr = estimate_scene(inputs, trace=trace, command=command)
    feed.close()
    page.show_run(sr); recording.update(sr)          # the finished run
"""

from __future__ import annotations

import queue
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from core.trace import Correspondences, Hypotheses, MaskSamples, MemoryTrace, Refinement, Triplets
from episurf_viz.run.scene_run import SceneInputs, SceneRun

#: the artifacts that end a stage a viewer can show: the u1 draws (stage 1), every draw and
#: the correspondences (stages 2-3), the triplets (4), the scored hypotheses (5), the
#: refinement (6; the result follows at once and comes with the finished run).
STAGE_ENDS: tuple[type, ...] = (MaskSamples, Correspondences, Triplets, Hypotheses, Refinement)


@dataclass
class LiveTrace(MemoryTrace):
    """A :class:`core.trace.MemoryTrace` that calls each listener with each artifact, after
    keeping it (in the estimate's thread: a listener must return at once)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.listeners: list[Callable[[Any], None]] = []

    def emit(self, artifact: Any) -> None:
        super().emit(artifact)
        for listen in self.listeners:
            listen(artifact)


class LiveFeed:
    """Hands each sink a live view of the run (``SceneRun.live``) at once (the inputs alone)
    and after each stage, from one worker thread (stages that end while a sink is busy are
    shown together, once).

    A sink that raises is reported on stderr once and dropped: the estimate and the other
    sinks go on.
    """

    def __init__(
        self,
        inputs: SceneInputs,
        trace: LiveTrace,
        command: str,
        sinks: Sequence[Callable[[SceneRun], None]],
    ) -> None:
        self.inputs, self.trace, self.command = inputs, trace, command
        self.sinks = list(sinks)
        self._pending: queue.Queue[bool] = queue.Queue()
        self._thread = threading.Thread(target=self._work, name="live-feed", daemon=True)
        trace.listeners.append(self._listen)
        self._pending.put(True)  # the inputs, before any stage
        self._thread.start()

    def _listen(self, artifact: Any) -> None:
        if isinstance(artifact, STAGE_ENDS):
            self._pending.put(True)

    def _work(self) -> None:
        while True:
            got = [self._pending.get()]
            while not self._pending.empty():  # stages that ended meanwhile: shown at once
                got.append(self._pending.get())
            if True in got:
                self._show()
            if False in got:
                return

    def _show(self) -> None:
        sr = SceneRun.live(self.inputs, self.trace, self.command)
        for sink in list(self.sinks):
            try:
                sink(sr)
            except Exception as e:  # a viewer's bug must not stop the estimate
                name = getattr(sink, "__qualname__", repr(sink))
                print(f"live view: {name} failed ({type(e).__name__}: {e})", file=sys.stderr)
                self.sinks.remove(sink)

    def close(self, wait: bool = True) -> None:
        """Stop listening and wait until the sinks have shown every stage that ended (or,
        ``wait=False``, an interrupted run: return at once; the thread ends after its view)."""
        if self._listen in self.trace.listeners:
            self.trace.listeners.remove(self._listen)
        self._pending.put(False)
        if wait:
            self._thread.join()
