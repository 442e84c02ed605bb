"""viser: the Re-run folder: choose a scene, group, instance, seed and number of mask samples,
re-run the estimator in a worker thread (the command's
:class:`episurf_viz.run.actions.SceneActions`), showing each stage as it ends as the command's
run did (``on_live``: the page rebuilt without this folder, the progress line naming the
stage), then hand the new run to the debugger."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import viser

from episurf_viz.run.actions import RerunRequest, SceneActions
from episurf_viz.run.scene_run import SceneRun
from episurf_viz.viser.context import PanelContext

#: the estimator's progress steps, in order (the progress bar's positions).
RUN_STEPS = (
    "select instance",
    "crops",
    "model",
    "sample u1",
    "sample correspondences",
    "triplets",
    "score hypotheses",
    "refine",
)


@dataclass
class RerunHandles:
    """The Re-run folder's controls, its progress bar and its status line."""

    scene: viser.GuiDropdownHandle
    group: viser.GuiDropdownHandle
    instance: viser.GuiDropdownHandle
    seed: viser.GuiNumberHandle
    masks: viser.GuiNumberHandle
    button: viser.GuiButtonHandle
    progress: viser.GuiProgressBarHandle
    status: viser.GuiMarkdownHandle


class RerunPanel:
    """The Re-run folder. ``on_result(run, status)`` replaces the shown run (it is called in
    the worker thread; ``status``: the line to show after the rebuild; ``run`` None: the
    re-run failed after showing some stages, keep them); with ``on_live``,
    ``on_live(live)`` shows each live view of the re-run (from a feed thread) and
    ``say(text)`` the progress line while it runs (the folder is rebuilt away meanwhile)."""

    NO_INSTANCE = "none"

    def __init__(
        self,
        ctx: PanelContext,
        actions: SceneActions,
        on_result: Callable[[SceneRun | None, str], None],
        status: str = "",
        on_live: Callable[[SceneRun], None] | None = None,
        say: Callable[[str], None] | None = None,
    ):
        self.ctx, self.actions, self.on_result = ctx, actions, on_result
        self.on_live, self.say = on_live, say
        self._thread: threading.Thread | None = None
        sr, gui = ctx.vm.sr, ctx.gui
        self._scene_of_label = {f"{s:06d}": s for s in actions.scene_ids}
        self._group_of_label: dict[str, int] = {}
        self._instance_of_label: dict[str, int | None] = {}
        with gui.add_folder("Re-run", expand_by_default=False):
            self.handles = RerunHandles(
                scene=gui.add_dropdown(
                    "Scene", tuple(self._scene_of_label), initial_value=f"{sr.scene_id:06d}"
                ),
                group=gui.add_dropdown("Group", ("0",)),
                instance=gui.add_dropdown("Instance", (self.NO_INSTANCE,)),
                seed=gui.add_number("Seed", int(sr.config.seed), step=1),
                masks=gui.add_number(
                    "Mask samples", int(sr.config.n_mask_samples), min=10, step=100
                ),
                button=gui.add_button("Re-run", icon=viser.Icon.PLAYER_PLAY),
                progress=gui.add_progress_bar(0.0, visible=False),
                status=gui.add_markdown(status),
            )
        h = self.handles
        self._fill_groups(keep=sr.group.group_id)
        self._fill_instances(keep=sr.instance.gt_id)
        h.scene.on_update(lambda _e: (self._fill_groups(), self._fill_instances()))
        h.group.on_update(lambda _e: self._fill_instances())
        h.button.on_click(lambda _e: self.start())

    def _fill_groups(self, keep: int | None = None) -> None:
        """The chosen scene's groups; ``keep`` chosen if it is one, else the first."""
        ids = self.actions.groups(self._scene_of_label[self.handles.scene.value])
        self._group_of_label = {str(g): g for g in ids}
        self.handles.group.options = tuple(self._group_of_label)
        self.handles.group.value = str(keep) if keep in ids else str(ids[0])

    def _fill_instances(self, keep: int | None = None) -> None:
        """The chosen group's linked instances; GT ``keep`` chosen if it is one."""
        h = self.handles
        scene = self._scene_of_label[h.scene.value]
        insts = self.actions.instances(scene, self._group_of_label[h.group.value])
        labels = {f"GT {i.gt_id} (obj {i.obj_id}, {i.n_views} views)": i.gt_id for i in insts}
        self._instance_of_label = dict(labels) if labels else {self.NO_INSTANCE: None}
        h.instance.options = tuple(self._instance_of_label)
        chosen = next((lb for lb, g in labels.items() if g == keep), None)
        h.instance.value = chosen or next(iter(self._instance_of_label))

    def request(self) -> RerunRequest:
        """The re-run the folder's controls describe."""
        h = self.handles
        return RerunRequest(
            scene_id=self._scene_of_label[h.scene.value],
            group=self._group_of_label[h.group.value],
            instance=self._instance_of_label[h.instance.value],
            seed=int(h.seed.value),
            n_mask_samples=int(h.masks.value),
        )

    def start(self, wait: bool = False, **overrides: Any) -> threading.Thread | None:
        """Re-run in a worker thread with the folder's settings (``overrides``: fields of
        :class:`RerunRequest` that win). Returns the thread (joined first if ``wait``), or
        None if a re-run is already running."""
        with self.ctx.guard.held():
            if self._thread is not None and self._thread.is_alive():
                return None
            req = dataclasses.replace(self.request(), **overrides)
            self._thread = threading.Thread(
                target=self._work, args=(req,), name="viser-rerun", daemon=True
            )
            self._thread.start()
            thread = self._thread
        if wait:
            thread.join()
        return thread

    def _work(self, req: RerunRequest) -> None:
        h = self.handles
        t0 = time.perf_counter()
        gone = threading.Event()  # the page was rebuilt for a live view: no folder to update

        def say(step: str) -> None:
            text = f"re-running: **{step}** ({time.perf_counter() - t0:.1f} s)"
            if self.say is not None:
                self.say(text)
            if not gone.is_set():
                k = RUN_STEPS.index(step) if step in RUN_STEPS else 0
                h.progress.value = 100.0 * (k + 0.5) / len(RUN_STEPS)
                h.status.content = text

        watch = None
        if self.on_live is not None:

            def watch(live: SceneRun) -> None:
                gone.set()
                self.on_live(live)

        h.button.disabled = True
        h.progress.visible = True
        try:
            new = self.actions.rerun(req, say, watch)
        except Exception as e:  # shown in the GUI; the stages shown so far stay
            text = f"re-run failed: `{type(e).__name__}: {e}`"
            if gone.is_set():
                self.on_result(None, text)  # the folder back, under the stages shown
                return
            h.status.content = text
            h.progress.visible = False
            h.button.disabled = False
            return
        self.on_result(
            new,
            f"re-ran in {time.perf_counter() - t0:.1f} s (seed {req.seed}, "
            f"{req.n_mask_samples} mask samples)",
        )
