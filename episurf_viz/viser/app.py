"""The viser debugger's life cycle: the server, the lock, the one stage control, building.

``ViserDebugger`` owns the server and one :class:`.context.Guard`; it builds the shared
nodes (:mod:`.scene`), the draws stage (:mod:`.draws`) and one panel per Stage button, each
from a :class:`.context.PanelContext` (the GUI, the scene, the view model, the lock and the
call that enters a stage) and nothing else: :mod:`.scene` (Layers), :mod:`.draws` (Draw),
:mod:`.probe`, :mod:`.triplets`, :mod:`.hypotheses`, :mod:`.refinement`, :mod:`.result`
(Result, Masks), :mod:`.rerun_panel` (Re-run, with the command's actions) and
:mod:`.export` (Share); the play thread in :mod:`.workers`.

A run still being estimated (``sr.done`` False: a live view, :meth:`SceneRun.live`) shows the
stages done so far: the Stage buttons list only those (:func:`episurf_viz.view.ready_stages`),
the progress line names the stage running; :meth:`ViserDebugger.show_run` rebuilds the page
for each later view, and for the finished run (with its Re-run actions), keeping the stage
the user chose.

One control chooses the stage: the Stage buttons (Masks, Draw, Probe, Triplet, Hypothesis,
Refinement, Result). Choosing one shows its panel and its 3D nodes; moving a panel's slider
also enters its stage (and the buttons follow).
"""

from __future__ import annotations

import contextlib
import io
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import viser

from core.trace import Draw
from episurf_viz.run.actions import SceneActions
from episurf_viz.run.scene_run import SceneRun
from episurf_viz.view import RunView, build_view, viewable
from episurf_viz.view.draws import DrawView
from episurf_viz.view.summary import STAGE_TEXT
from episurf_viz.viser import workers
from episurf_viz.viser.common import DETECTIONS_PANEL, DETECTIONS_STAGE, PANEL_OF_STAGE, panels_for
from episurf_viz.viser.context import Guard, PanelContext
from episurf_viz.viser.detections import DetectionsPanel
from episurf_viz.viser.draws import DrawPanel, DrawStage
from episurf_viz.viser.export import SharePanel
from episurf_viz.viser.geom import BrowserCamera, ViewGeom
from episurf_viz.viser.hypotheses import HypothesisPanel
from episurf_viz.viser.probe import ProbePanel
from episurf_viz.viser.refinement import RefinementPanel
from episurf_viz.viser.rerun_panel import RerunPanel
from episurf_viz.viser.result import MasksPanel, ResultPanel
from episurf_viz.viser.scene import (
    LayersPanel,
    SceneNodes,
    build_scene_nodes,
    camera_view,
    set_initial_camera,
)
from episurf_viz.viser.triplets import TripletPanel

P = TypeVar("P")

#: what the page says before the first stage ends (a live view with no Stage button yet).
WAITING_TEXT = (
    "The cameras with their crops and the GT pose (green); each stage's button, panel and 3D "
    "nodes appear here when it ends."
)


def _instance_label(sr: SceneRun) -> str:
    """What the title calls the run's instance: ``GT 3``, or for a detection's run
    ``detection #5 (GT 3)`` / ``detection #5 (no GT instance)``, or for a linked-set run
    ``linked set 0 of detections (GT 3)``."""
    gt = f"GT {sr.instance.gt_id}" if sr.instance.gt_id >= 0 else "no GT instance"
    if sr.linked is not None:
        return f"linked set {sr.linked.chosen} of detections ({gt})"
    return gt if sr.detection is None else f"detection #{sr.detection.index} ({gt})"


@dataclass
class StageControls:
    """The top of the GUI: the run's title, the Stage buttons, the shown stage's legend."""

    title: viser.GuiMarkdownHandle
    progress: viser.GuiMarkdownHandle
    stage: viser.GuiButtonGroupHandle | None
    info: viser.GuiMarkdownHandle


def ready_panels(vm: RunView) -> dict[str, str]:
    """The Stage buttons of a view model: each button whose 3D stage it can show
    (``vm.stages``; Probe needs the finished run), label -> stage."""
    every = panels_for(vm.detections is not None)
    return {
        label: stage
        for label, stage in every.items()
        if stage == DETECTIONS_STAGE or (stage in vm.stages and (label != "Probe" or vm.sr.done))
    }


class ViserDebugger:
    """A viser server showing every stage of one :class:`SceneRun` (see the module doc).

    Attributes:
        server: the ``viser.ViserServer``; ``url``: its local address; ``port``.
        sr: the scene run shown (replaced by a re-run); ``vm``: its view model;
        ``geoms``: one :class:`ViewGeom` per view.
        stage: the 3D stage shown; ``panel``: the Stage button chosen.
        controls: :class:`StageControls`; ``folders``: each Stage button's folder.
        nodes: the shared scene nodes; ``draw_stage``: the draws stage's nodes.
        masks_panel, draw_panel, probe_panel, triplet_panel, hypothesis_panel,
        refinement_panel, result_panel: one panel per Stage button; ``layers``, ``share``
        and ``rerun_panel`` (None without ``actions``): the folders below them.
    """

    def __init__(
        self,
        sr: SceneRun,
        port: int = 8080,
        host: str = "127.0.0.1",
        image_plane: float = 0.8,
        save_dir: str | Path | None = None,
        play_interval: float = 0.7,
        verbose: bool = False,
        actions: SceneActions | None = None,
        server: viser.ViserServer | None = None,
    ):
        """Start the server (or take ``server``) and build the scene.

        Args:
            sr: the traced run to show.
            port: first port tried (a busy port is skipped; see ``url``).
            host: interface to bind.
            image_plane: depth of each frustum's image plane as a fraction of its camera's
                distance to the object.
            save_dir: folder proposed for saved scenes (default: the working directory).
            play_interval: seconds between steps while a play toggle is on.
            verbose: let viser print its banner and connection log.
            actions: the command's scene choices and re-run (the Re-run folder; without
                them the debugger shows ``sr`` only).
            server: a running, empty server to build on instead of a new one (the page
                served while the run was estimated: :mod:`episurf_viz.viser.live`);
                ``port``, ``host`` and ``verbose`` are then unused.
        """
        self.sr = sr
        self.progress_text = ""
        self._chosen: str | None = None  # the Stage button the user chose (kept on rebuilds)
        self.image_plane = float(image_plane)
        self.save_dir = Path(save_dir) if save_dir is not None else Path.cwd()
        self.actions = actions
        self._rerunning = False  # a re-run shown live: no Re-run folder until it ends
        self._stop_event = threading.Event()
        self._stopped = False
        if server is None:
            with contextlib.redirect_stdout(sys.stdout if verbose else io.StringIO()):
                server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server = server
        self.port = int(self.server.get_port())
        self.url = f"http://127.0.0.1:{self.port}"
        self.guard = Guard(self.server)
        with self.guard.held():
            self._build()
        self._player = workers.Player(self.guard, self._tick, play_interval)

    # ------------------------------------------------------------------ life cycle

    def wait(self) -> None:
        """Keep the calling (main) thread alive until :meth:`stop` or Ctrl+C."""
        while not self._stop_event.is_set():
            time.sleep(0.2)

    def stop(self) -> None:
        """Stop the play thread and the server (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        self._stop_event.set()
        self._player.stop()
        self.server.stop()

    def __enter__(self) -> ViserDebugger:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def play_interval(self) -> float:
        """Seconds between steps while a play toggle is on."""
        return self._player.interval

    @play_interval.setter
    def play_interval(self, seconds: float) -> None:
        self._player.interval = float(seconds)

    # ------------------------------------------------------------------ build

    def _build(self, rerun_status: str = "") -> None:
        """Build every node and panel for ``self.sr`` (under the lock)."""
        self.vm: RunView = build_view(self.sr)
        vs = self.vm.scene
        self.geoms = [
            ViewGeom.make(c.index, c.K_crop, c.cam_T_world, c.res, self.image_plane * c.distance)
            for c in vs.cameras
        ]
        self.panels = ready_panels(self.vm)
        first = self._chosen if self._chosen in self.panels else next(reversed(self.panels), "")
        self.stage, self.panel = "result", first
        gui = self.server.gui
        ctx = PanelContext(gui, self.server.scene, self.vm, self.geoms, self.guard, self._enter)
        with self.server.atomic():
            set_initial_camera(self.server, vs, self.camera_view("first"))
            self.nodes: SceneNodes = build_scene_nodes(ctx)
            self.draw_stage = DrawStage(ctx)
            self.draw_stage.on_show(lambda _dv: self._highlight())
            self.controls = self._build_controls()
            self.folders: dict[str, viser.GuiFolderHandle] = {}
            self.detections_panel = self._in_folder(DETECTIONS_PANEL, lambda: DetectionsPanel(ctx))
            self.masks_panel = self._in_folder("Masks", lambda: MasksPanel(ctx))
            self.draw_panel = self._in_folder("Draw", lambda: DrawPanel(ctx, self.draw_stage))
            self.probe_panel = self._in_folder("Probe", lambda: ProbePanel(ctx, self.draw_stage))
            self.triplet_panel = self._in_folder("Triplet", lambda: TripletPanel(ctx))
            self.hypothesis_panel = self._in_folder("Hypothesis", lambda: HypothesisPanel(ctx))
            self.refinement_panel = self._in_folder(
                "Refinement", lambda: RefinementPanel(ctx, self.nodes.est_mesh)
            )
            self.result_panel = self._in_folder("Result", lambda: ResultPanel(ctx))
            self.layers = LayersPanel(ctx, self.nodes, self.look)
            self.rerun_panel = None
            if self.actions is not None and not self._rerunning:
                self.rerun_panel = RerunPanel(
                    ctx,
                    self.actions,
                    self._rerun_done,
                    rerun_status,
                    on_live=self._rerun_live,
                    say=self.show_progress,
                )
            sr = self.sr
            stem = f"episurf_scene_{sr.scene_id:06d}_g{sr.group.group_id}_gt{sr.instance.gt_id}"
            self.share = SharePanel(
                ctx, self.save_dir / f"{stem}.html", self.server.get_scene_serializer
            )
            if self.probe_panel is not None:
                for i, fr in enumerate(self.nodes.frustums):
                    fr.on_click(self.probe_panel.click_callback(i))
            for label, folder in self.folders.items():
                folder.visible = label == self.panel
            self._set_stage(self.panels.get(self.panel, "result"))
            if self.vm.n_draws:
                self.draw_stage.show(self.vm.draw(0))

    def _build_controls(self) -> StageControls:
        gui, sr = self.server.gui, self.sr
        inst = sr.instance
        title = gui.add_markdown(
            f"**EpiSurfEmb debugger** — scene {sr.scene_id:06d}, group {sr.group.group_id}, "
            f"{_instance_label(sr)} (obj {inst.obj_id}), {len(self.geoms)} views, "
            f"seed {sr.config.seed}  \n`{sr.command}`"
        )
        progress = gui.add_markdown(self.progress_text)
        stage = None  # no stage done yet (a live view): the cameras, crops and GT only
        if self.panels:
            stage = gui.add_button_group("Stage", tuple(self.panels))
            stage.on_click(self.guard.locked(lambda: self.select(stage.value)))
        return StageControls(title, progress, stage, gui.add_markdown(""))

    def _in_folder(self, label: str, build: Callable[[], P]) -> P | None:
        """``build()`` inside the Stage button ``label``'s folder (kept in ``folders``);
        None, and nothing built, when the button is not shown (a stage not done yet)."""
        if label not in self.panels:
            return None
        with self.server.gui.add_folder(label) as folder:
            panel = build()
        self.folders[label] = folder
        return panel

    def show_progress(self, text: str) -> None:
        """The progress line under the title (markdown; empty once the run is shown done)."""
        with self.guard.held():
            self.progress_text = text
            if not self._stopped:
                self.controls.progress.content = text

    def show_run(self, sr: SceneRun, actions: SceneActions | None = None) -> None:
        """Show another view of the run being estimated (``sr.done`` False) or the finished
        run (with ``actions``, its Re-run folder): the page rebuilt, the chosen stage kept."""
        with self.guard.held():
            self.actions = actions
            self._replace_run(sr, "")

    def _replace_run(self, sr: SceneRun, status: str) -> None:
        """Show a new run (a re-run's result): every node and panel rebuilt."""
        with self.guard.held():
            if self._stopped:
                return
            self.sr = sr
            self.server.gui.reset()
            self.server.scene.reset()
            self._build(rerun_status=status)

    def _rerun_live(self, live: SceneRun) -> None:
        """A live view of a re-run: shown (without the Re-run folder while it runs) once it
        can be (:func:`episurf_viz.view.viewable`)."""
        if viewable(live):
            with self.guard.held():
                self._rerunning = True
                self._replace_run(live, "")

    def _rerun_done(self, sr: SceneRun | None, status: str) -> None:
        """The re-run's result (None: it failed; the stages shown stay): shown with the
        Re-run folder back and ``status`` in it."""
        with self.guard.held():
            self._rerunning = False
            self.progress_text = "" if sr is not None else status
            self._replace_run(sr if sr is not None else self.sr, status)

    def _tick(self) -> None:
        for panel in (self.draw_panel, self.refinement_panel):
            if panel is not None:
                panel.advance_if_playing()

    # ------------------------------------------------------------------ the stage control

    def select(self, what: str) -> None:
        """Show a stage: a Stage button label (``"Hypothesis"``) or a 3D stage name
        (``"hypotheses"``): its panel, its 3D nodes, the Stage buttons on it; the page shows
        it again when it is rebuilt (:meth:`show_run`)."""
        of_stage = {**PANEL_OF_STAGE, DETECTIONS_STAGE: DETECTIONS_PANEL}
        if what in self.panels:
            panel = what
        elif of_stage.get(what) in self.panels:
            panel = of_stage[what]
        else:
            raise ValueError(f"unknown stage {what!r}; one of {', '.join(self.panels)}")
        with self.guard.block():
            self._chosen = panel
            prev, self.panel = self.panel, panel
            if self.controls.stage.value != panel:
                self.guard.set_quietly(self.controls.stage, panel)
            for label in (prev, panel):  # (only these two change)
                self.folders[label].visible = label == panel
            if self.panels[panel] != self.stage or prev == panel:
                self._set_stage(self.panels[panel])

    def _enter(self, label: str) -> None:
        """Show the Stage button ``label``'s stage unless its panel is shown (a panel's own
        control was moved)."""
        if self.panel != label:
            self.select(label)

    def _set_stage(self, stage: str) -> None:
        prev, self.stage = self.stage, stage
        self.nodes.show_stage(stage)
        self._highlight()
        self.layers.apply(stage)
        refine = self.refinement_panel
        if stage == "refinement" and self.vm.refinement is not None and refine is not None:
            refine.show(refine.iterate)
        elif prev == "refinement" and refine is not None:
            refine.leave()
        if self.detections_panel is not None:
            self.detections_panel.show(stage == DETECTIONS_STAGE)
        if not self.panels:
            self.controls.info.content = WAITING_TEXT
        elif stage == "masks":
            self.controls.info.content = self.vm.scene.masks_text()
        else:
            self.controls.info.content = STAGE_TEXT[stage]

    def _highlight(self) -> None:
        """The camera of the shown u1 in the u1 colour while the draws stage is on."""
        cur = self.draw_stage.current
        self.nodes.highlight_camera(cur.view if self.stage == "draws" and cur else None)

    # ------------------------------------------------------------------ public actions

    @property
    def current(self) -> DrawView | None:
        """The :class:`DrawView` the draws stage shows (a draw of the run or a probe)."""
        return self.draw_stage.current

    def probe(self, view: int, pix: tuple[int, int]) -> Draw:
        """Probe crop pixel ``pix`` = (x, y) of ``view`` live and show it (thread-safe)."""
        return self.probe_panel.probe(view, pix)

    def rerun(self, wait: bool = False, **overrides: Any) -> threading.Thread | None:
        """Re-run the estimator with the Re-run folder's settings (see
        :meth:`.rerun_panel.RerunPanel.start`); RuntimeError without ``actions``."""
        if self.rerun_panel is None:
            raise RuntimeError("this debugger has no actions (or its run is not done): no re-run")
        return self.rerun_panel.start(wait=wait, **overrides)

    def save_scene(self, path: str | Path | None = None, fmt: str | None = None) -> Path:
        """Save the 3D scene (see :meth:`.export.SharePanel.save`)."""
        return self.share.save(path, fmt)

    def camera_view(self, which: str = "first") -> BrowserCamera:
        """A browser camera view (see :func:`.scene.camera_view`)."""
        return camera_view(self.vm.scene, self.geoms, which)

    def look(self, which: str = "first") -> None:
        """Move every connected browser's camera to a view (see :meth:`camera_view`)."""
        cam = self.camera_view(which)
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.up_direction = tuple(cam.up)
                client.camera.fov = cam.fov
                client.camera.position = tuple(cam.position)
                client.camera.look_at = tuple(cam.look_at)

    def time_step(self, n: int = 10) -> dict[str, float]:
        """Mean latency (ms) of stepping the draw slider and of a live probe, ``n`` of each
        (see :func:`.workers.time_step`)."""
        if self.draw_panel is None or self.probe_panel is None:
            raise RuntimeError("the run is not done: no draws to step or pixels to probe")
        stepper = self.draw_panel.handles.stepper
        step = self.guard.locked(lambda: stepper.step(1)) if self.vm.n_draws >= 2 else None
        return workers.time_step(step, self.probe, self.vm.scene.cameras, n)
