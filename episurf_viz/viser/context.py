"""What a viser panel is given: the GUI and scene to add to, the view model, the views'
geometry, the debugger's lock, the call that enters a stage, and a stepper factory.

A panel never reaches into the debugger: it builds its own handles (one dataclass per
panel), reads the view model and calls what its context (or its constructor) hands it.

Thread safety: browser callbacks run in viser's thread pool, the play and re-run workers in
their own threads; every one of them runs under :class:`Guard`'s lock, in one atomic scene
update (:meth:`Guard.locked` for callbacks, :meth:`Guard.block` for calls from Python).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from episurf_viz.view import RunView
from episurf_viz.viser.geom import ViewGeom


class Guard:
    """The debugger's one lock and atomic block; values it sets itself run no callbacks."""

    def __init__(self, server: viser.ViserServer) -> None:
        self._lock = threading.RLock()
        self._server = server
        self._quiet = False

    @contextlib.contextmanager
    def block(self) -> Iterator[None]:
        """Hold the lock and batch the scene updates into one atomic message group."""
        with self._lock, self._server.atomic():
            yield

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Hold the lock only (a worker that starts or replaces things)."""
        with self._lock:
            yield

    def locked(self, fn: Callable[[], Any]) -> Callable[[Any], None]:
        """A GUI or scene callback that runs ``fn()`` in :meth:`block` (skipped while the
        debugger sets a value itself, :meth:`set_quietly`)."""

        def cb(_event: Any = None) -> None:
            with self._lock:
                if self._quiet:
                    return
                with self._server.atomic():
                    fn()

        return cb

    def set_quietly(self, handle: Any, value: Any) -> None:
        """Set a GUI value without running the callbacks :meth:`locked` made."""
        with self._lock:
            old, self._quiet = self._quiet, True
            try:
                handle.value = value
            finally:
                self._quiet = old


@dataclass
class Stepper:
    """A slider over ``n`` items with Previous / Next buttons (they wrap around)."""

    slider: viser.GuiSliderHandle
    prev: viser.GuiButtonHandle
    next: viser.GuiButtonHandle

    @property
    def value(self) -> int:
        return int(self.slider.value)

    def step(self, k: int) -> None:
        """Move ``k`` items on (negative: back), wrapping; nothing if the slider is off."""
        s = self.slider
        if s.disabled:
            return
        lo, hi = int(s.min), int(s.max)
        s.value = lo + (int(s.value) - lo + k) % (hi - lo + 1)


@dataclass(frozen=True)
class PanelContext:
    """What every panel is built with.

    Attributes:
        gui, scene: where the panel adds its controls and its nodes.
        vm: the view model of the run shown; ``geoms``: one :class:`ViewGeom` per view.
        guard: the lock (:class:`Guard`).
        enter: ``enter(label)`` shows the stage of a Stage button (``"Draw"``,
            ``"Hypothesis"``, ...) unless that panel is already shown: what a panel's own
            control calls so that the Stage buttons follow it.
    """

    gui: viser.GuiApi
    scene: viser.SceneApi
    vm: RunView
    geoms: list[ViewGeom]
    guard: Guard
    enter: Callable[[str], None]

    @property
    def diameter(self) -> float:
        """The object's diameter, mm."""
        return self.vm.scene.diameter

    @property
    def pt_mark(self) -> float:
        """The mean size of one crop pixel on the frustums' image planes, mm (marker scale)."""
        return float(np.mean([g.px_size for g in self.geoms]))

    def stepper(
        self, label: str, noun: str, n: int | None, on_update: Callable[[], Any]
    ) -> Stepper:
        """A :class:`Stepper` over ``n`` items (None or 1: disabled) whose moves run
        ``on_update()`` under the lock."""
        gui = self.gui
        slider = gui.add_slider(label, 0, max((n or 1) - 1, 1), 1, 0, disabled=n is None or n < 2)
        slider.on_update(self.guard.locked(on_update))
        st = Stepper(
            slider,
            gui.add_button(f"Previous {noun}", icon=viser.Icon.ARROW_LEFT),
            gui.add_button(f"Next {noun}", icon=viser.Icon.ARROW_RIGHT),
        )
        st.prev.on_click(self.guard.locked(lambda: st.step(-1)))
        st.next.on_click(self.guard.locked(lambda: st.step(1)))
        return st
