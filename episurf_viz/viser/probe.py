"""viser: the Probe panel: any crop pixel as u1, computed live by the view model (core's
on-demand draw) and shown on the draws stage's nodes (:class:`.draws.DrawStage`), chosen
with sliders or by clicking a frustum's image."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import viser

from core.trace import Draw
from episurf_viz.viser.context import PanelContext
from episurf_viz.viser.draws import DrawStage


@dataclass
class ProbeHandles:
    """The Probe panel: view, x and y of the pixel; the probe button; the click toggle; the
    probe's text."""

    view: viser.GuiDropdownHandle
    x: viser.GuiSliderHandle
    y: viser.GuiSliderHandle
    button: viser.GuiButtonHandle
    click: viser.GuiCheckboxHandle
    info: viser.GuiMarkdownHandle


class ProbePanel:
    """The Probe panel (see the module doc); a probe enters the Probe panel."""

    def __init__(self, ctx: PanelContext, stage: DrawStage):
        self.ctx, self.stage = ctx, stage
        gui, cams = ctx.gui, ctx.vm.scene.cameras
        self._view_of_label = {f"view {c.index} (im {c.im_id})": c.index for c in cams}
        self._label_of_view = {v: label for label, v in self._view_of_label.items()}
        res = cams[0].res
        view = gui.add_dropdown(
            "Probe view", tuple(self._view_of_label), initial_value=self._label_of_view[0]
        )
        x = gui.add_slider("Probe x", 0, res - 1, 1, res // 2)
        y = gui.add_slider("Probe y", 0, res - 1, 1, res // 2)
        button = gui.add_button("Probe pixel", icon=viser.Icon.CROSSHAIR)
        click = gui.add_checkbox(
            "Click a camera image to probe", True, hint="click inside a frustum's image"
        )
        self.handles = ProbeHandles(view, x, y, button, click, gui.add_markdown(""))
        for h in (view, x, y):
            h.on_update(ctx.guard.locked(self._probe_from_gui))
        button.on_click(ctx.guard.locked(self._probe_from_gui))

    def probe(self, view: int, pix: tuple[int, int]) -> Draw:
        """Probe crop pixel ``pix`` = (x, y) of ``view`` live and show it (thread-safe)."""
        h, ctx = self.handles, self.ctx
        with ctx.guard.block():
            ctx.guard.set_quietly(h.view, self._label_of_view[int(view)])
            ctx.guard.set_quietly(h.x, int(pix[0]))
            ctx.guard.set_quietly(h.y, int(pix[1]))
            dv = ctx.vm.probe(int(view), (int(pix[0]), int(pix[1])))
            self.stage.show(dv)
            ctx.enter("Probe")
            h.info.content = dv.probe_text(ctx.diameter)
            return dv.draw

    def _probe_from_gui(self) -> None:
        h = self.handles
        self._probe_safe(self._view_of_label[h.view.value], (int(h.x.value), int(h.y.value)))

    def _probe_safe(self, view: int, pix: tuple[int, int]) -> None:
        """A probe from the GUI: an estimator error is shown in the panel, not raised."""
        try:
            self.probe(view, pix)
        except Exception as e:  # e.g. a run whose problem cannot be probed
            self.handles.info.content = f"probe failed: `{type(e).__name__}: {e}`"

    def click_callback(self, view: int) -> Callable[[Any], None]:
        """The click callback of view ``view``'s frustum: probes the clicked pixel."""
        geom, res = self.ctx.geoms[view], self.ctx.geoms[view].res

        def cb(event: Any) -> None:
            if not self.handles.click.value:
                return
            uv = geom.pixel_of_ray(event.ray_origin, event.ray_direction)
            if uv is None:
                return
            x, y = (int(round(float(t))) for t in uv)
            if 0 <= x < res and 0 <= y < res:
                self._probe_safe(view, (x, y))

        return cb
