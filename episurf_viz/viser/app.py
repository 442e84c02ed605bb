"""The viser debugger's life cycle: server, lock, the one stage control, building.

``ViserDebugger`` owns the server and one lock; every callback takes the lock and batches
its scene updates with ``server.atomic()``. What each stage shows is built and updated by
one file per stage (:mod:`.scene` the cameras, meshes, masks and the x cloud; :mod:`.draws`
the Draw and Probe panels; :mod:`.triplets`, :mod:`.hypotheses`, :mod:`.refinement`,
:mod:`.result`) from the view model (:mod:`episurf_viz.view`); the worker threads (play,
re-run) are in :mod:`.workers`, saving in :mod:`.export`.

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
from pathlib import Path
from typing import Any

import numpy as np
import viser
from viser.transforms import SO3

from core.trace import Draw
from episurf_viz.scene_run import SceneRun
from episurf_viz.view import RunView, build_view, style
from episurf_viz.view.draws import DrawView
from episurf_viz.viser import (
    draws,
    export,
    hypotheses,
    refinement,
    result,
    scene,
    triplets,
    workers,
)
from episurf_viz.viser.geom import ViewGeom

#: 3D stages: each has a group of scene nodes (masks .. hypotheses) or moves shared ones.
STAGES = ("masks", "draws", "triplets", "hypotheses", "refinement", "result")
#: the Stage buttons: label -> the 3D stage it shows (Probe shows the draws stage).
PANELS = {
    "Masks": "masks",
    "Draw": "draws",
    "Probe": "draws",
    "Triplet": "triplets",
    "Hypothesis": "hypotheses",
    "Refinement": "refinement",
    "Result": "result",
}
_PANEL_OF_STAGE = {
    "masks": "Masks",
    "draws": "Draw",
    "triplets": "Triplet",
    "hypotheses": "Hypothesis",
    "refinement": "Refinement",
    "result": "Result",
}
#: scene layers with a Layers checkbox: label and the stages that show them.
LAYERS = {
    "gt_mesh": ("GT mesh", ("masks", "triplets", "hypotheses", "refinement", "result")),
    "est_mesh": ("Estimate mesh", ("masks", "refinement", "result")),
    "cloud": ("Triangulated points (all x)", ("result",)),
    "grid": ("Table grid", STAGES),
    "world": ("World frame", STAGES),
}


def pose_kw(T: np.ndarray) -> dict[str, np.ndarray]:
    """``wxyz`` and ``position`` of a scene node at pose ``T`` (4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    return {"wxyz": SO3.from_matrix(T[:3, :3]).wxyz, "position": T[:3, 3].copy()}


def pose_of_handle(wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    """(4, 4) pose from a scene node's ``wxyz`` and ``position``."""
    T = np.eye(4)
    T[:3, :3] = SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    T[:3, 3] = position
    return T


class ViserDebugger:
    """A viser server showing every stage of one :class:`SceneRun` (see the module doc).

    Attributes:
        server: the ``viser.ViserServer``; ``url``: its local address.
        sr: the scene run shown (replaced by a re-run); ``vm``: its view model.
        handles: scene node handles by name (``"u1"``, ``"heat"``, ``"hyp_ghost"``, ...).
        gui: GUI handles by name (``"stage"``, ``"draw_slider"``, ``"probe_view"``, ...).
        stage: the 3D stage shown; ``panel``: the Stage button chosen.
        current: the :class:`DrawView` shown in the draws stage (a draw or a probe).
        last_saved: path of the last saved scene file.
    """

    def __init__(
        self,
        sr: SceneRun,
        port: int = 8080,
        host: str = "127.0.0.1",
        image_plane: float = 0.7,
        save_dir: str | Path | None = None,
        play_interval: float = 0.7,
        verbose: bool = False,
    ):
        """Start the server and build the scene.

        Args:
            sr: the traced run to show.
            port: first port tried (a busy port is skipped; see ``url``).
            host: interface to bind.
            image_plane: depth of each frustum's image plane as a fraction of its camera's
                distance to the object.
            save_dir: folder proposed for saved scenes (default: the working directory).
            play_interval: seconds between steps while a play toggle is on.
            verbose: let viser print its banner and connection log.
        """
        self._lock = threading.RLock()
        self._stop_event = threading.Event()
        self._stopped = False
        self._suppress = False
        self._rerun_thread: threading.Thread | None = None
        self.sr = sr
        self.image_plane = float(image_plane)
        self.save_dir = Path(save_dir) if save_dir is not None else Path.cwd()
        self.play_interval = float(play_interval)
        self.handles: dict[str, Any] = {}
        self.gui: dict[str, Any] = {}
        self.current: DrawView | None = None
        self.stage = "result"
        self.panel = "Result"
        self.last_saved: Path | None = None
        with contextlib.redirect_stdout(sys.stdout if verbose else io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.port = int(self.server.get_port())
        self.url = f"http://127.0.0.1:{self.port}"
        with self._lock:
            self._build()
        self._player = threading.Thread(
            target=workers.play_loop, args=(self,), name="viser-play", daemon=True
        )
        self._player.start()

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
        if self._player.is_alive() and threading.current_thread() is not self._player:
            self._player.join(timeout=2.0)
        self.server.stop()

    def __enter__(self) -> ViserDebugger:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def locked(self, fn: Callable[[], Any]) -> Callable[[Any], None]:
        """A GUI/scene callback running ``fn()`` under the lock in one atomic update."""

        def cb(_event: Any = None) -> None:
            with self._lock:
                if self._suppress:  # a value set by the debugger itself, not by the user
                    return
                with self.server.atomic():
                    fn()

        return cb

    def suppress_set(self, handle: Any, value: Any) -> None:
        """Set a GUI value without running its callbacks."""
        old = self._suppress
        self._suppress = True
        try:
            handle.value = value
        finally:
            self._suppress = old

    # ------------------------------------------------------------------ data

    @property
    def current_draw(self) -> Draw | None:
        """The trace :class:`Draw` shown in the draws stage."""
        return None if self.current is None else self.current.draw

    def _prepare(self) -> None:
        self.vm: RunView = build_view(self.sr)
        sc = self.vm.scene
        self.diam = sc.diameter
        self.views = self.sr.crops.views
        self.res = self.sr.crops.res
        self.centre = sc.centre
        self.n_draws = self.vm.n_draws
        self.draws: list[Draw] = self.vm.traced
        self.surface = sc.surface
        self.geoms = [
            ViewGeom.make(c.index, c.K_crop, c.cam_T_world, c.res, self.image_plane * c.distance)
            for c in sc.cameras
        ]
        self.rgb_images = [g.warp(c.rgb) for g, c in zip(self.geoms, sc.cameras, strict=True)]
        self.mask_images = [
            g.warp(style.mask_overlay(c.rgb, c.mask_prob)) if c.mask_prob is not None else img
            for g, c, img in zip(self.geoms, sc.cameras, self.rgb_images, strict=True)
        ]
        self.pt_mark = float(np.mean([g.px_size for g in self.geoms]))

    def draw_at(self, k: int) -> Draw:
        """Draw ``k`` of the run: from the trace if recorded, else recomputed exactly."""
        return self.vm.draw_artifact(k)

    # ------------------------------------------------------------------ build

    def _build(self) -> None:
        self._prepare()
        self.handles = {}
        self.gui = {}
        self._images_shown = "rgb"
        with self.server.atomic():
            scene.build_nodes(self)
            draws.build_nodes(self)
            triplets.build_nodes(self)
            hypotheses.build_nodes(self)
            self._build_gui()
            for label, folder in self.panels.items():
                folder.visible = label == self.panel
            self._set_stage(PANELS[self.panel])
            if self.n_draws:
                draws.show(self, self.vm.draw(0))
            if self.vm.triplets is not None:
                triplets.show(self, 0)
            if self.vm.hypotheses is not None:
                hypotheses.show(self, 0)
            if self.vm.refinement is not None:
                refinement.show(self, self.vm.refinement.n - 1, move_estimate=False)

    def _build_gui(self) -> None:
        gui, g, sr = self.server.gui, self.gui, self.sr
        inst = sr.instance
        g["title"] = gui.add_markdown(
            f"**EpiSurfEmb debugger** — scene {sr.scene_id:06d}, group {sr.group.group_id}, "
            f"GT {inst.gt_id} (obj {inst.obj_id}), {len(self.views)} views, "
            f"seed {sr.config.seed}  \n`{sr.command}`"
        )
        g["stage"] = gui.add_button_group("Stage", tuple(PANELS))
        g["stage"].on_click(self.locked(lambda: self.select(g["stage"].value)))
        g["stage_info"] = gui.add_markdown("")
        self.panels: dict[str, Any] = {}
        builders = {
            "Masks": lambda: gui.add_markdown(
                "Heat map over each crop: the mask probability (dark blue 0 -> yellow 1); "
                "magenta dots: every drawn u1."
            ),
            "Draw": lambda: draws.build_draw_gui(self),
            "Probe": lambda: draws.build_probe_gui(self),
            "Triplet": lambda: triplets.build_gui(self),
            "Hypothesis": lambda: hypotheses.build_gui(self),
            "Refinement": lambda: refinement.build_gui(self),
            "Result": lambda: result.build_gui(self),
        }
        for label, build in builders.items():
            with gui.add_folder(label) as folder:
                build()
            self.panels[label] = folder
        scene.build_layers_gui(self)
        workers.build_rerun_gui(self)
        export.build_gui(self)

    # ------------------------------------------------------------------ helpers

    def set_pose(self, handle: Any, T: np.ndarray) -> None:
        kw = pose_kw(T)
        handle.wxyz = kw["wxyz"]
        handle.position = kw["position"]

    def apply_layers(self) -> None:
        """Show each layer where its checkbox is on and the current stage uses it."""
        for node, (_label, stages) in LAYERS.items():
            if node in self.handles:
                on = self.gui[f"show_{node}"].value if f"show_{node}" in self.gui else True
                self.handles[node].visible = bool(on) and self.stage in stages

    def camera_view(self, which: str = "planes") -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) of a browser camera view (see :func:`.scene.camera_view`)."""
        return scene.camera_view(self, which)

    def look(self, which: str = "planes") -> None:
        """Move every connected browser's camera to a view (see :meth:`camera_view`)."""
        pos, at = self.camera_view(which)
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(pos)
                client.camera.look_at = tuple(at)

    def add_ghost(self, name: str) -> Any:
        """A ghost of the object mesh (a pose under inspection) at scene path ``name``."""
        vs = self.vm.scene
        return self.server.scene.add_mesh_simple(
            name,
            vertices=vs.verts,
            faces=vs.faces,
            flat_shading=False,
            color=style.GHOST_COLOR,
            opacity=0.5,
        )

    def add_stepper(
        self, key: str, label: str, noun: str, n: int | None, on_update: Callable[[], Any]
    ) -> None:
        """A slider ``gui[key + "_slider"]`` over ``n`` items (None: none, disabled) with
        Previous / Next buttons (``key + "_prev"``, ``key + "_next"``; they wrap)."""
        gui, g = self.server.gui, self.gui
        slider = f"{key}_slider"
        g[slider] = gui.add_slider(
            label, 0, max((n or 1) - 1, 1), 1, 0, disabled=n is None or n < 2
        )
        g[slider].on_update(self.locked(on_update))
        g[f"{key}_prev"] = gui.add_button(f"Previous {noun}", icon=viser.Icon.ARROW_LEFT)
        g[f"{key}_next"] = gui.add_button(f"Next {noun}", icon=viser.Icon.ARROW_RIGHT)
        g[f"{key}_prev"].on_click(self.locked(lambda: self.step_slider(slider, -1)))
        g[f"{key}_next"].on_click(self.locked(lambda: self.step_slider(slider, 1)))

    def step_slider(self, name: str, step: int) -> None:
        s = self.gui[name]
        if s.disabled:
            return
        lo, hi = int(s.min), int(s.max)
        s.value = lo + (int(s.value) - lo + step) % (hi - lo + 1)

    @staticmethod
    def set_points(h: Any, pts: np.ndarray, cols: np.ndarray) -> None:
        pts = np.asarray(pts, np.float32).reshape(-1, 3)
        if len(pts) == 0:
            h.visible = False
            return
        h.points = pts
        h.colors = np.asarray(cols, np.uint8).reshape(-1, 3)
        h.visible = True

    @staticmethod
    def set_lines(h: Any, segs: np.ndarray, cols: np.ndarray) -> None:
        segs = np.asarray(segs, np.float32).reshape(-1, 2, 3)
        if len(segs) == 0:
            h.visible = False
            return
        h.points = segs
        cols = np.asarray(cols, np.uint8)
        h.colors = np.broadcast_to(cols.reshape(-1, 1, 3), (len(segs), 2, 3)).copy()
        h.visible = True

    # ------------------------------------------------------------------ the stage control

    def select(self, what: str) -> None:
        """Show a stage: a Stage button label (``"Hypothesis"``) or a 3D stage name
        (``"hypotheses"``): its panel, its 3D nodes, the Stage buttons on it."""
        if what in PANELS:
            panel = what
        elif what in _PANEL_OF_STAGE:
            panel = _PANEL_OF_STAGE[what]
        else:
            raise ValueError(f"unknown stage {what!r}; one of {', '.join(PANELS)}")
        prev, self.panel = self.panel, panel
        if "stage" in self.gui and self.gui["stage"].value != panel:
            self.suppress_set(self.gui["stage"], panel)
        for label in (prev, panel):  # (only these two change)
            if label in getattr(self, "panels", {}):
                self.panels[label].visible = label == panel
        if PANELS[panel] != self.stage or prev == panel:
            self._set_stage(PANELS[panel])

    select_stage = select

    def enter(self, stage: str) -> None:
        """Enter a 3D stage from one of its panel's controls (keeps a Draw/Probe choice)."""
        if self.stage != stage:
            self.select(stage)

    def _set_stage(self, stage: str) -> None:
        prev, self.stage = self.stage, stage
        for st in STAGES[:4]:
            self.handles[f"stage_{st}"].visible = st == stage
        want = "masks" if stage == "masks" else "rgb"
        if self._images_shown != want:
            imgs = self.mask_images if want == "masks" else self.rgb_images
            for g, img in zip(self.geoms, imgs, strict=True):
                self.handles[f"frustum_{g.index}"].image = img
            self._images_shown = want
        draws.color_frustums(self)
        self.apply_layers()
        if stage == "refinement" and self.vm.refinement is not None:
            refinement.show(self, int(self.gui["refine_slider"].value))
        elif prev == "refinement":
            refinement.leave(self)
        if "stage_info" in self.gui:
            text = self.vm.scene.masks_text() if stage == "masks" else result.STAGE_TEXT[stage]
            self.gui["stage_info"].content = text

    # ------------------------------------------------------------------ public actions

    def probe(self, view: int, pix: tuple[int, int]) -> Draw:
        """Probe crop pixel ``pix`` = (x, y) of ``view`` live and show it (thread-safe)."""
        return draws.probe(self, view, pix)

    def rerun(self, wait: bool = False, **overrides: Any) -> threading.Thread | None:
        """Re-run the estimator in a worker thread (see :func:`.workers.start_rerun`)."""
        return workers.start_rerun(self, wait=wait, **overrides)

    def save_scene(self, path: str | Path | None = None, fmt: str | None = None) -> Path:
        """Save the 3D scene (see :func:`.export.save_scene`)."""
        return export.save_scene(self, path, fmt)

    def frustum_click_cb(self, view: int) -> Callable[[Any], None]:
        """The click callback of view ``view``'s frustum (probes the clicked pixel)."""
        return draws.frustum_click_cb(self, view)

    def time_step(self, n: int = 10) -> dict[str, float]:
        """Mean latency (ms) of stepping the draw slider and of a live probe, ``n`` of each
        (see :func:`.workers.time_step`)."""
        return workers.time_step(self, n)
