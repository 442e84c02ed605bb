"""Interactive viser debugger of one traced EpiSurfEmb run (``episurf-viz scene``).

The scene is the world frame in mm (a table frame with z up for the sample
scenes): the cameras as frustums showing their crops, the object mesh at the
GT pose and at the estimate, the triangulated points, and one group of nodes
per stage of the estimator that the GUI steps through:

- masks: the mask probabilities painted over the crops, and every drawn u1;
- draws: one u1 (a trace draw or a live probe of any pixel): its ray, p(c|u1)
  as a heat map on the surface samples, the epipolar lines in the other views
  with p(u2|u1,c) along them, the drawn u2s, their rays and the triangulated x's;
- triplets: both triangles of a triplet and its Kabsch pose as a ghost mesh;
- hypotheses: the scored poses in order of total score;
- refinement: the estimate mesh at each refinement iterate;
- result: the estimate, the GT and the errors.

Typical use::

    sr = run_scene(1)
    dbg = ViserDebugger(sr, port=8080)
    print(dbg.url)
    dbg.wait()          # until Ctrl+C (KeyboardInterrupt reaches the caller)
    dbg.stop()

Every callback takes one lock and batches its scene updates with
``server.atomic()``; GUI values can be set from Python (``dbg.gui["draw_slider"]
.value = 2`` runs the same callbacks in the calling thread).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import viser

from core.trace import (
    REFINE_DEFINITION,
    SCORE_DEFINITION,
    Correspondences,
    Draw,
    Hypotheses,
    Masks,
    MaskSamples,
    Refinement,
    Triplets,
)
from episurf_viz.scene_run import SceneRun
from episurf_viz.threads import reapply
from episurf_viz.viser_geom import (
    PALETTE,
    ViewGeom,
    error_colors,
    heat_colors,
    mask_overlay,
    ray_segments,
    rot_to_wxyz,
    transform,
    triangle_segments,
)

STAGES = ("masks", "draws", "triplets", "hypotheses", "refinement", "result")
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
_GT_COLOR = (60, 200, 110)
_EST_COLOR = (70, 130, 255)
_GHOST_COLOR = (255, 150, 30)
_FRUSTUM_COLOR = (40, 40, 40)
_ACTIVE_COLOR = (230, 30, 30)
#: scene layers with a Layers checkbox: label and the stages that show them.
LAYERS = {
    "gt_mesh": ("GT mesh", ("masks", "triplets", "hypotheses", "refinement", "result")),
    "est_mesh": ("Estimate mesh", ("masks", "refinement", "result")),
    "cloud": ("Triangulated points (all x)", ("result",)),
    "grid": ("Table grid", STAGES),
    "world": ("World frame", STAGES),
}


def unique_path(path: Path) -> Path:
    """``path`` if it does not exist, else the first free ``stem_1.ext``, ``stem_2.ext``, ..."""
    path = Path(path)
    if not path.exists():
        return path
    i = 1
    while True:
        cand = path.with_name(f"{path.stem}_{i}{path.suffix}")
        if not cand.exists():
            return cand
        i += 1


def _write_new(path: Path, data: bytes) -> Path:
    """Write ``data`` to a new file at ``path`` or a suffixed free name; never overwrites."""
    path = Path(path)
    while True:
        target = unique_path(path)
        try:
            with open(target, "xb") as f:  # exclusive create: a race cannot overwrite
                f.write(data)
            return target
        except FileExistsError:
            continue


def _definition_md(text: str) -> str:
    """A definition from core.trace as markdown (its first line bold, the rest as written)."""
    first, *rest = text.splitlines()
    return f"**{first}**  \n" + "\n".join(rest)


def _fmt(v: float | None, unit: str = "", digits: int = 2) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{digits}f}{unit}"


class ViserDebugger:
    """A viser server showing every stage of one :class:`SceneRun` (see the module doc).

    Attributes:
        server: the ``viser.ViserServer``; ``url``: its local address.
        sr: the scene run shown (replaced by a re-run).
        handles: scene node handles by name (``"u1"``, ``"heat"``, ``"hyp_ghost"``, ...).
        gui: GUI handles by name (``"stage"``, ``"draw_slider"``, ``"probe_view"``, ...).
        current_draw: the trace :class:`Draw` shown in the draws stage (a draw or a probe).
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
        self.current_draw: Draw | None = None
        self.stage = "result"
        self.last_saved: Path | None = None
        with contextlib.redirect_stdout(sys.stdout if verbose else io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.port = int(self.server.get_port())
        self.url = f"http://127.0.0.1:{self.port}"
        with self._lock:
            self._build()
        self._player = threading.Thread(target=self._play_loop, name="viser-play", daemon=True)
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

    def _locked(self, fn: Callable[..., Any]) -> Callable[[Any], None]:
        """A GUI/scene callback running ``fn()`` under the lock in one atomic update."""

        def cb(_event: Any = None) -> None:
            with self._lock:
                if self._suppress:  # a value set by the debugger itself, not by the user
                    return
                with self.server.atomic():
                    fn()

        return cb

    # ------------------------------------------------------------------ data

    def _prepare(self) -> None:
        sr = self.sr
        tr = sr.trace
        self.diam = float(sr.diameter)
        self.views = sr.crops.views
        self.res = sr.crops.res
        self.mesh = sr.dataset.mesh(sr.crops.obj_id)
        self.verts = np.asarray(self.mesh.vertices, dtype=np.float32)
        self.faces = np.asarray(self.mesh.faces, dtype=np.uint32)
        self.gt_pose = sr.crops.world_T_obj
        self.est_pose = np.asarray(sr.run.result.world_T_obj, dtype=np.float64)
        self.ref_pose = self.gt_pose if self.gt_pose is not None else self.est_pose
        centre_obj = self.verts.mean(axis=0).astype(np.float64)
        self.centre = transform(self.ref_pose, centre_obj[None])[0]
        self.geoms = []
        for i, v in enumerate(self.views):
            dist = float(np.linalg.norm(v.world_T_cam[:3, 3] - self.centre))
            self.geoms.append(
                ViewGeom.make(i, v.K_crop, v.cam_T_world, self.res, self.image_plane * dist)
            )
        self.surface = np.asarray(sr.run.surface.points, dtype=np.float32)
        self.masks = tr.get(Masks)
        self.mask_samples = tr.get(MaskSamples)
        self.draws: list[Draw] = tr.draws
        # every draw of the run can be stepped through: traced ones come from the trace,
        # the others are recomputed exactly on demand (``Run.draw(index=)``, ~10 ms)
        self._traced_draws = {d.index: d for d in self.draws}
        u1 = sr.run.u1_view
        self.n_draws = len(u1) if u1 is not None else len(self.draws)
        self.corr: Correspondences | None = tr.get(Correspondences)
        self.triplets: Triplets | None = tr.get(Triplets)
        self.hyps: Hypotheses | None = tr.get(Hypotheses)
        self.refine: Refinement | None = tr.get(Refinement)
        self.hyp_order = (
            np.argsort(-self.hyps.total, kind="stable") if self.hyps is not None else None
        )
        self.rgb_images = [g.warp(v.rgb) for g, v in zip(self.geoms, self.views, strict=True)]
        if self.masks is not None:
            self.mask_images = [
                g.warp(mask_overlay(v.rgb, self.masks.probs[i]))
                for i, (g, v) in enumerate(zip(self.geoms, self.views, strict=True))
            ]
        else:
            self.mask_images = self.rgb_images
        self.pt_mark = float(np.mean([g.px_size for g in self.geoms]))

    # ------------------------------------------------------------------ build

    def _build(self) -> None:
        self._prepare()
        self.handles = {}
        self.gui = {}
        self._images_shown = "rgb"
        with self.server.atomic():
            self._build_scene()
            self._build_gui()
            self._set_stage(self.stage)
            if self.n_draws:
                self._show_draw(self.draw_at(0))
            if self.triplets is not None:
                self._show_triplet(0)
            if self.hyps is not None:
                self._show_hyp(0)
            if self.refine is not None:
                self._show_refine(len(self.refine.poses) - 1, move_estimate=False)

    def _build_scene(self) -> None:
        sc = self.server.scene
        h = self.handles
        sc.set_up_direction("+z")
        cams = np.array([v.world_T_cam[:3, 3] for v in self.views])
        dist = float(np.linalg.norm(cams - self.centre, axis=1).max())
        pos, at = self.camera_view("planes")
        ic = self.server.initial_camera
        ic.position = tuple(pos)
        ic.look_at = tuple(at)
        ic.up = (0.0, 0.0, 1.0)
        ic.near = max(1.0, 0.01 * self.diam)
        ic.far = 100.0 * dist
        extent = float(np.ceil(2.4 * dist / 100.0) * 100.0)
        h["grid"] = sc.add_grid(
            "/grid",
            width=extent,
            height=extent,
            plane="xy",
            cell_size=50.0,
            section_size=250.0,
            fade_distance=6.0 * dist,
        )
        h["world"] = sc.add_frame(
            "/world", axes_length=0.6 * self.diam, axes_radius=0.012 * self.diam
        )
        for g, img in zip(self.geoms, self.rgb_images, strict=True):
            T = g.world_T_vcam
            fr = sc.add_camera_frustum(
                f"/cams/{g.index}",
                fov=g.fov,
                aspect=1.0,
                scale=g.frustum_scale,
                image=img,
                format="jpeg",
                jpeg_quality=90,
                wxyz=rot_to_wxyz(T[:3, :3]),
                position=T[:3, 3],
                thickness=1.5,
                thickness_units="screen",
                color=_FRUSTUM_COLOR,
            )
            fr.on_click(self._frustum_click_cb(g.index))
            h[f"frustum_{g.index}"] = fr
            v = self.views[g.index]
            h[f"label_{g.index}"] = sc.add_label(
                f"/cams/{g.index}/label", f"view {g.index} (im {v.im_id})", font_screen_scale=0.8
            )
        mesh_kw = dict(vertices=self.verts, faces=self.faces, flat_shading=False)
        if self.gt_pose is not None:
            h["gt_mesh"] = sc.add_mesh_simple(
                "/gt_mesh", color=_GT_COLOR, opacity=0.45, **mesh_kw, **self._pose_kw(self.gt_pose)
            )
        h["est_mesh"] = sc.add_mesh_simple(
            "/est_mesh", color=_EST_COLOR, opacity=0.9, **mesh_kw, **self._pose_kw(self.est_pose)
        )
        if self.corr is not None:
            ok = self.corr.valid & np.isfinite(self.corr.x).all(axis=1)
            err = self.corr.x_err[ok] if self.corr.x_err is not None else None
            h["cloud"] = sc.add_point_cloud(
                "/cloud",
                points=self.corr.x[ok].astype(np.float32),
                colors=error_colors(err, 0.05 * self.diam, int(ok.sum())),
                point_size=self.diam / 220.0,
                point_shape="circle",
                precision="float32",
            )
        # ---- stage groups
        for st in STAGES[:4]:
            h[f"stage_{st}"] = sc.add_frame(f"/stage_{st}", show_axes=False, visible=False)
        if self.mask_samples is not None:
            pts = np.zeros((len(self.mask_samples.view), 3), np.float32)
            for g in self.geoms:
                sel = self.mask_samples.view == g.index
                pts[sel] = g.plane_points(self.mask_samples.pix[sel])
            h["u1_samples"] = sc.add_point_cloud(
                "/stage_masks/u1",
                points=pts,
                colors=(255, 40, 200),
                point_size=2.0 * self.pt_mark,
                point_shape="circle",
                precision="float32",
            )
        self._build_draw_nodes()
        # triplets
        z3 = np.zeros((3, 2, 3), np.float32)
        h["tri_world"] = sc.add_line_segments(
            "/stage_triplets/world", z3, (0, 200, 255), thickness=3.0, thickness_units="screen"
        )
        h["tri_obj"] = sc.add_line_segments(
            "/stage_triplets/obj", z3, (255, 60, 160), thickness=3.0, thickness_units="screen"
        )
        h["tri_x"] = sc.add_point_cloud(
            "/stage_triplets/x",
            np.zeros((3, 3), np.float32),
            (0, 200, 255),
            point_size=self.diam / 30.0,
            point_shape="circle",
            precision="float32",
        )
        ghost_kw = dict(color=_GHOST_COLOR, opacity=0.5, **mesh_kw)
        h["tri_ghost"] = sc.add_mesh_simple("/stage_triplets/ghost", **ghost_kw)
        h["hyp_ghost"] = sc.add_mesh_simple("/stage_hypotheses/ghost", **ghost_kw)

    def _build_draw_nodes(self) -> None:
        sc, h, d = self.server.scene, self.handles, self.diam
        z = np.zeros((1, 3), np.float32)
        zs = np.zeros((1, 2, 3), np.float32)
        line_kw = dict(thickness=2.0, thickness_units="screen")
        pc_kw = dict(point_shape="circle", precision="float32")
        h["u1"] = sc.add_icosphere(
            "/stage_draws/u1", radius=4.0 * self.pt_mark, color=_ACTIVE_COLOR, subdivisions=2
        )
        h["ray1"] = sc.add_line_segments("/stage_draws/ray1", zs, _ACTIVE_COLOR, **line_kw)
        h["heat_frame"] = sc.add_frame(
            "/stage_draws/obj", show_axes=False, **self._pose_kw(self.ref_pose)
        )
        h["heat"] = sc.add_point_cloud(
            "/stage_draws/obj/p_c",
            self.surface,
            heat_colors(np.zeros(len(self.surface))),
            point_size=d / 80.0,
            **pc_kw,
        )
        h["c"] = sc.add_point_cloud(
            "/stage_draws/obj/c", z, PALETTE[:1], point_size=d / 25.0, **pc_kw
        )
        h["epi"] = sc.add_line_segments("/stage_draws/epi", zs, (255, 255, 255), **line_kw)
        h["u2_density"] = sc.add_point_cloud(
            "/stage_draws/p_u2", z, (0, 0, 0), point_size=1.6 * self.pt_mark, **pc_kw
        )
        h["u2"] = sc.add_point_cloud(
            "/stage_draws/u2", z, PALETTE[:1], point_size=5.0 * self.pt_mark, **pc_kw
        )
        h["rays2"] = sc.add_line_segments(
            "/stage_draws/rays2", zs, (200, 200, 200), thickness=1.2, thickness_units="screen"
        )
        h["x"] = sc.add_point_cloud("/stage_draws/x", z, PALETTE[:1], point_size=d / 35.0, **pc_kw)

    def _build_gui(self) -> None:
        gui, g, sr = self.server.gui, self.gui, self.sr
        inst = sr.instance
        g["title"] = gui.add_markdown(
            f"**EpiSurfEmb debugger** — scene {sr.scene_id:06d}, group {sr.group.group_id}, "
            f"GT {inst.gt_id} (obj {inst.obj_id}), {len(self.views)} views, "
            f"seed {sr.config.seed}  \n`{sr.command}`"
        )
        with gui.add_folder("Stage"):
            g["stage"] = gui.add_dropdown("Stage", STAGES, initial_value=self.stage)
            g["stage"].on_update(self._locked(lambda: self._set_stage(g["stage"].value)))
            g["stage_info"] = gui.add_markdown("")
        tabs = gui.add_tab_group()
        g["tabs"] = tabs
        with tabs.add_tab("Draw", icon=viser.Icon.LIST_NUMBERS):
            n = max(self.n_draws, 1)
            g["draw_slider"] = gui.add_slider(
                "Draw", 0, max(n - 1, 1), 1, 0, disabled=self.n_draws < 2
            )
            g["draw_slider"].on_update(self._locked(self._on_draw_slider))
            g["draw_prev"] = gui.add_button("Previous draw", icon=viser.Icon.ARROW_LEFT)
            g["draw_next"] = gui.add_button("Next draw", icon=viser.Icon.ARROW_RIGHT)
            g["draw_prev"].on_click(self._locked(lambda: self._step_slider("draw_slider", -1)))
            g["draw_next"].on_click(self._locked(lambda: self._step_slider("draw_slider", 1)))
            g["draw_play"] = gui.add_checkbox("Play draws", False)
            C = int(sr.config.n_c_per_u1)
            g["draw_c"] = gui.add_dropdown(
                "p(u2|u1,c) of", ["all c"] + [f"c{i}" for i in range(C)], initial_value="all c"
            )
            g["draw_c"].on_update(self._locked(self._refresh_draw))
            g["draw_info"] = gui.add_markdown("")
        with tabs.add_tab("Probe", icon=viser.Icon.CROSSHAIR):
            g["probe_view"] = gui.add_dropdown(
                "Probe view",
                [f"view {i} (im {v.im_id})" for i, v in enumerate(self.views)],
                initial_value=f"view 0 (im {self.views[0].im_id})",
            )
            c = self.res // 2
            g["probe_x"] = gui.add_slider("Probe x", 0, self.res - 1, 1, c)
            g["probe_y"] = gui.add_slider("Probe y", 0, self.res - 1, 1, c)
            for k in ("probe_view", "probe_x", "probe_y"):
                g[k].on_update(self._locked(self._probe_from_gui))
            g["probe_button"] = gui.add_button("Probe pixel", icon=viser.Icon.CROSSHAIR)
            g["probe_button"].on_click(self._locked(self._probe_from_gui))
            g["probe_click"] = gui.add_checkbox(
                "Click a camera image to probe", True, hint="click inside a frustum's image"
            )
            g["probe_info"] = gui.add_markdown("")
        with tabs.add_tab("Triplet", icon=viser.Icon.TRIANGLE):
            T = len(self.triplets.snr) if self.triplets is not None else 1
            g["triplet_slider"] = gui.add_slider(
                "Triplet", 0, max(T - 1, 1), 1, 0, disabled=self.triplets is None
            )
            g["triplet_slider"].on_update(self._locked(self._on_triplet_slider))
            g["triplet_prev"] = gui.add_button("Previous triplet", icon=viser.Icon.ARROW_LEFT)
            g["triplet_next"] = gui.add_button("Next triplet", icon=viser.Icon.ARROW_RIGHT)
            g["triplet_prev"].on_click(
                self._locked(lambda: self._step_slider("triplet_slider", -1))
            )
            g["triplet_next"].on_click(self._locked(lambda: self._step_slider("triplet_slider", 1)))
            g["triplet_info"] = gui.add_markdown("")
        with tabs.add_tab("Hypothesis", icon=viser.Icon.SORT_DESCENDING):
            H = len(self.hyps.total) if self.hyps is not None else 1
            g["hyp_slider"] = gui.add_slider(
                "Hypothesis rank", 0, max(H - 1, 1), 1, 0, disabled=self.hyps is None
            )
            g["hyp_slider"].on_update(self._locked(self._on_hyp_slider))
            g["hyp_prev"] = gui.add_button("Previous hypothesis", icon=viser.Icon.ARROW_LEFT)
            g["hyp_next"] = gui.add_button("Next hypothesis", icon=viser.Icon.ARROW_RIGHT)
            g["hyp_prev"].on_click(self._locked(lambda: self._step_slider("hyp_slider", -1)))
            g["hyp_next"].on_click(self._locked(lambda: self._step_slider("hyp_slider", 1)))
            g["hyp_info"] = gui.add_markdown("")
            with gui.add_folder("What the score is", expand_by_default=False):
                gui.add_markdown(_definition_md(SCORE_DEFINITION))
        with tabs.add_tab("Refinement", icon=viser.Icon.TRENDING_UP):
            n_it = len(self.refine.poses) if self.refine is not None else 1
            g["refine_slider"] = gui.add_slider(
                "Refinement iterate",
                0,
                max(n_it - 1, 1),
                1,
                max(n_it - 1, 0),
                disabled=self.refine is None,
            )
            g["refine_slider"].on_update(self._locked(self._on_refine_slider))
            g["refine_play"] = gui.add_checkbox("Play refinement", False)
            g["refine_info"] = gui.add_markdown("")
            with gui.add_folder("What the objective is", expand_by_default=False):
                gui.add_markdown(_definition_md(REFINE_DEFINITION))
        with gui.add_folder("Layers", expand_by_default=False):
            for node, (label, _stages) in LAYERS.items():
                key = f"show_{node}"
                g[key] = gui.add_checkbox(label, True, disabled=node not in self.handles)
                g[key].on_update(self._locked(self._apply_layers))
            for which, label, icon in (
                ("object", "View: the object", viser.Icon.FOCUS_2),
                ("planes", "View: object and images", viser.Icon.PHOTO),
                ("all", "View: all cameras", viser.Icon.CAMERA),
            ):
                g[f"view_{which}"] = gui.add_button(label, icon=icon)
                g[f"view_{which}"].on_click(self._locked(lambda w=which: self.look(w)))
        with gui.add_folder("Errors and timings"):
            g["errors"] = gui.add_markdown(self._errors_md())
        self._build_rerun_gui()
        with gui.add_folder("Share", expand_by_default=False):
            stem = f"episurf_scene_{sr.scene_id:06d}_g{sr.group.group_id}_gt{inst.gt_id}"
            g["save_path"] = gui.add_text("Save to", str(self.save_dir / f"{stem}.html"))
            g["save_format"] = gui.add_dropdown("Format", ("html", "viser"), initial_value="html")
            g["save_button"] = gui.add_button("Save scene", icon=viser.Icon.DEVICE_FLOPPY)
            g["save_button"].on_click(lambda _e: self.save_scene())
            g["save_info"] = gui.add_markdown("")

    def _build_rerun_gui(self) -> None:
        from core.groups import linked_instances, scene_groups

        gui, g, sr = self.server.gui, self.gui, self.sr
        ds = sr.dataset
        with gui.add_folder("Re-run", expand_by_default=False):
            g["rerun_scene"] = gui.add_dropdown(
                "Scene", [f"{s:06d}" for s in ds.scene_ids], initial_value=f"{sr.scene_id:06d}"
            )
            g["rerun_group"] = gui.add_dropdown("Group", ["0"])
            g["rerun_instance"] = gui.add_dropdown("Instance", ["0"])

            def fill_groups(keep: bool = False) -> None:
                groups = scene_groups(ds, int(g["rerun_scene"].value))
                opts = [str(x.group_id) for x in groups]
                g["rerun_group"].options = opts
                want = str(sr.group.group_id)
                g["rerun_group"].value = want if keep and want in opts else opts[0]

            def fill_instances(keep: bool = False) -> None:
                groups = scene_groups(ds, int(g["rerun_scene"].value))
                grp = groups[int(g["rerun_group"].value)]
                insts = linked_instances(ds, grp)
                opts = [f"GT {i.gt_id} (obj {i.obj_id}, {len(i.im_ids)} views)" for i in insts]
                g["rerun_instance"].options = opts or ["none"]
                want = [o for o in opts if o.startswith(f"GT {sr.instance.gt_id} ")]
                g["rerun_instance"].value = want[0] if keep and want else (opts or ["none"])[0]

            fill_groups(keep=True)
            fill_instances(keep=True)
            g["rerun_scene"].on_update(lambda _e: (fill_groups(), fill_instances()))
            g["rerun_group"].on_update(lambda _e: fill_instances())
            g["rerun_seed"] = gui.add_number("Seed", int(sr.config.seed), step=1)
            g["rerun_masks"] = gui.add_number(
                "Mask samples", int(sr.config.n_mask_samples), min=10, step=100
            )
            g["rerun_button"] = gui.add_button("Re-run", icon=viser.Icon.PLAYER_PLAY)
            g["rerun_button"].on_click(lambda _e: self.rerun())
            g["rerun_progress"] = gui.add_progress_bar(0.0, visible=False)
            g["rerun_status"] = gui.add_markdown("")

    # ------------------------------------------------------------------ helpers

    @staticmethod
    def _pose_kw(T: np.ndarray) -> dict[str, np.ndarray]:
        T = np.asarray(T, dtype=np.float64)
        return {"wxyz": rot_to_wxyz(T[:3, :3]), "position": T[:3, 3].copy()}

    def _set_pose(self, handle: Any, T: np.ndarray) -> None:
        kw = self._pose_kw(T)
        handle.wxyz = kw["wxyz"]
        handle.position = kw["position"]

    def _apply_layers(self) -> None:
        """Show each layer where its checkbox is on and the current stage uses it."""
        for node, (_label, stages) in LAYERS.items():
            if node in self.handles:
                on = self.gui[f"show_{node}"].value if f"show_{node}" in self.gui else True
                self.handles[node].visible = bool(on) and self.stage in stages

    def camera_view(self, which: str = "planes") -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) of a browser camera view, from the cameras' mean direction.

        ``which``: "object" (close to the object), "planes" (the object and the frustums'
        image planes; the initial view) or "all" (every camera).
        """
        cams = np.array([v.world_T_cam[:3, 3] for v in self.views])
        away = cams.mean(axis=0) - self.centre
        away /= max(np.linalg.norm(away), 1e-9)
        dist = float(np.linalg.norm(cams - self.centre, axis=1).max())
        d = {
            "object": 3.0 * self.diam,
            "planes": max(4.0 * self.diam, 0.6 * (1 - self.image_plane) * dist),
            "all": 1.3 * dist,
        }[which]
        return self.centre + away * d, self.centre.copy()

    def look(self, which: str = "planes") -> None:
        """Move every connected browser's camera to a view (see :meth:`camera_view`)."""
        pos, at = self.camera_view(which)
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(pos)
                client.camera.look_at = tuple(at)

    def _step_slider(self, name: str, step: int) -> None:
        s = self.gui[name]
        if s.disabled:
            return
        lo, hi = int(s.min), int(s.max)
        s.value = lo + (int(s.value) - lo + step) % (hi - lo + 1)

    @staticmethod
    def _set_points(h: Any, pts: np.ndarray, cols: np.ndarray) -> None:
        pts = np.asarray(pts, np.float32).reshape(-1, 3)
        if len(pts) == 0:
            h.visible = False
            return
        h.points = pts
        h.colors = np.asarray(cols, np.uint8).reshape(-1, 3)
        h.visible = True

    @staticmethod
    def _set_lines(h: Any, segs: np.ndarray, cols: np.ndarray) -> None:
        segs = np.asarray(segs, np.float32).reshape(-1, 2, 3)
        if len(segs) == 0:
            h.visible = False
            return
        h.points = segs
        cols = np.asarray(cols, np.uint8)
        h.colors = np.broadcast_to(cols.reshape(-1, 1, 3), (len(segs), 2, 3)).copy()
        h.visible = True

    # ------------------------------------------------------------------ stages

    def _set_stage(self, stage: str) -> None:
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; one of {', '.join(STAGES)}")
        prev, self.stage = self.stage, stage
        if "stage" in self.gui and self.gui["stage"].value != stage:
            self._suppress_set(self.gui["stage"], stage)
        for st in STAGES[:4]:
            self.handles[f"stage_{st}"].visible = st == stage
        want = "masks" if stage == "masks" else "rgb"
        if self._images_shown != want:
            imgs = self.mask_images if want == "masks" else self.rgb_images
            for g, img in zip(self.geoms, imgs, strict=True):
                self.handles[f"frustum_{g.index}"].image = img
            self._images_shown = want
        for g in self.geoms:
            active = stage == "draws" and self.current_draw is not None
            hit = active and self.current_draw.view == g.index
            self.handles[f"frustum_{g.index}"].color = _ACTIVE_COLOR if hit else _FRUSTUM_COLOR
        self._apply_layers()
        if stage == "refinement" and self.refine is not None:
            self._show_refine(int(self.gui["refine_slider"].value))
        elif prev == "refinement":
            self._set_pose(self.handles["est_mesh"], self.est_pose)
        info = {
            "masks": self._masks_md(),
            "draws": "A u1 draw or a probe: see the Draw and Probe folders.",
            "triplets": "Cyan: world triangle (x); pink: object triangle (pose @ c).",
            "hypotheses": "Orange ghost: the hypothesis at the chosen rank by total score.",
            "refinement": "Blue mesh: the estimate at the chosen refinement iterate.",
            "result": "Blue: estimate; green: GT; points: triangulated x (green good, red at "
            "5 % of the diameter).",
        }[stage]
        if "stage_info" in self.gui:
            self.gui["stage_info"].content = info

    def _suppress_set(self, handle: Any, value: Any) -> None:
        old = self._suppress
        self._suppress = True
        try:
            handle.value = value
        finally:
            self._suppress = old

    def _enter(self, stage: str) -> None:
        if self.stage != stage:
            self._set_stage(stage)

    def _masks_md(self) -> str:
        if self.mask_samples is None:
            return "No mask samples in this run (single view)."
        counts = np.bincount(self.mask_samples.view, minlength=len(self.views))
        per = ", ".join(f"v{i}: {c}" for i, c in enumerate(counts))
        return f"Mask probabilities over the crops; {len(self.mask_samples.view)} u1s ({per})."

    # ------------------------------------------------------------------ draws / probe

    def draw_at(self, k: int) -> Draw:
        """Draw ``k`` of the run (0 <= k < ``n_draws``): from the trace if it was recorded,
        else recomputed exactly from the run's stored uniforms."""
        if k in self._traced_draws:
            return self._traced_draws[k]
        return self.sr.run.draw(index=k)

    def _on_draw_slider(self) -> None:
        if self.n_draws == 0:
            return
        k = int(np.clip(self.gui["draw_slider"].value, 0, self.n_draws - 1))
        self._show_draw(self.draw_at(k))
        self._enter("draws")

    def _refresh_draw(self) -> None:
        if self.current_draw is not None:
            self._show_draw(self.current_draw)

    def _probe_from_gui(self) -> None:
        v = int(self.gui["probe_view"].value.split()[1])
        self._probe_safe(v, (int(self.gui["probe_x"].value), int(self.gui["probe_y"].value)))

    def _probe_safe(self, view: int, pix: tuple[int, int]) -> None:
        """A probe from the GUI: an estimator error is shown in the Probe tab, not raised."""
        try:
            self.probe(view, pix)
        except Exception as e:  # e.g. a run whose problem cannot be probed
            self.gui["probe_info"].content = f"probe failed: `{type(e).__name__}: {e}`"

    def _frustum_click_cb(self, view: int) -> Callable[[Any], None]:
        def cb(event: Any) -> None:
            if self._suppress or not self.gui["probe_click"].value:
                return
            uv = self.geoms[view].pixel_of_ray(event.ray_origin, event.ray_direction)
            if uv is None:
                return
            x, y = (int(round(float(t))) for t in uv)
            if 0 <= x < self.res and 0 <= y < self.res:
                self._probe_safe(view, (x, y))

        return cb

    def probe(self, view: int, pix: tuple[int, int]) -> Draw:
        """Probe crop pixel ``pix`` = (x, y) of ``view`` live and show it (thread-safe)."""
        with self._lock, self.server.atomic():
            g = self.gui
            self._suppress_set(g["probe_view"], g["probe_view"].options[view])
            self._suppress_set(g["probe_x"], int(pix[0]))
            self._suppress_set(g["probe_y"], int(pix[1]))
            d = self.sr.run.draw(view=int(view), pix=(int(pix[0]), int(pix[1])))
            self._show_draw(d)
            self._enter("draws")
            g["probe_info"].content = self._probe_md(d)
            return d

    def _probe_md(self, d: Draw) -> str:
        k = int(np.argmax(d.p_c))
        lines = [
            f"view {d.view}, u1 = ({int(d.pix[0])}, {int(d.pix[1])}); "
            f"peak p(c|u1) = {d.p_c[k]:.3g} at surface sample {k}"
        ]
        v = self.views[d.view]
        if v.obj_coords is not None and v.mask_full is not None:
            x, y = int(d.pix[0]), int(d.pix[1])
            if v.mask_full[y, x]:
                true = v.obj_coords[y, x].astype(np.float64)
                dist = float(np.linalg.norm(self.surface[k] - true))
                lines.append(f"GT surface point here; peak is {dist:.1f} mm from it (no sym.)")
            else:
                lines.append("GT: this pixel is off the object")
        return "  \n".join(lines)

    def _draw_valid(self, d: Draw) -> np.ndarray:
        """(C, K) bool: u2s with a finite triangulation in front of both cameras."""
        x = d.x.astype(np.float64)
        ok = np.isfinite(x).all(axis=-1) & (d.u2_view != d.view) & (d.u2_view >= 0)
        t1 = np.einsum("ckj,j->ck", np.nan_to_num(x) - d.ray1_origin, d.ray1_dir)
        t2 = np.einsum("ckj,ckj->ck", np.nan_to_num(x) - d.ray2_origin, d.ray2_dir)
        return ok & (t1 > 0) & (t2 > 0)

    def _show_draw(self, d: Draw) -> None:
        """Update every node of the draws stage in place for draw ``d``."""
        h = self.handles
        self.current_draw = d
        geom = self.geoms[d.view]
        C, K = d.x.shape[:2]
        # u1 marker and its ray
        u1 = geom.plane_points(d.pix[None])[0]
        h["u1"].position = u1
        valid = self._draw_valid(d)
        x = np.nan_to_num(d.x.astype(np.float64))
        margin = 0.25 * self.diam
        if valid.any():
            t1 = float(((x[valid] - d.ray1_origin) @ d.ray1_dir).max()) + margin
        else:
            t1 = float(np.linalg.norm(self.centre - d.ray1_origin)) + 0.6 * self.diam
        self._set_lines(
            h["ray1"], ray_segments(d.ray1_origin[None], d.ray1_dir[None], [t1]), _ACTIVE_COLOR
        )
        # p(c|u1) on the surface samples, the drawn c's
        h["heat"].colors = heat_colors(d.p_c)
        self._set_points(h["c"], d.c, PALETTE[np.arange(C) % len(PALETTE)])
        # epipolar lines and p(u2|u1,c) along them
        segs, dens_pts, dens_val = [], [], []
        for line in d.lines:
            g = self.geoms[line.view]
            if np.isfinite(line.segment).all():
                segs.append(g.plane_points(line.segment))
            if len(line.pix):
                dens_pts.append(g.plane_points(line.pix, lift=0.99))
                dens_val.append(line.log_p_u2)
        self._set_lines(h["epi"], np.array(segs).reshape(-1, 2, 3), (255, 255, 255))
        if dens_pts:
            logp = np.concatenate(dens_val, axis=1).astype(np.float64)  # (C, L_all)
            top = logp.max(axis=1, keepdims=True)
            p = np.where(np.isfinite(top), np.exp(logp - np.where(np.isfinite(top), top, 0)), 0)
            p = p / np.maximum(p.sum(axis=1, keepdims=True), 1e-300)
            choice = self.gui["draw_c"].value if "draw_c" in self.gui else "all c"
            if choice == "all c":
                peak = p / np.maximum(p.max(axis=1, keepdims=True), 1e-300)
                val = peak.max(axis=0)
            else:
                val = p[min(int(choice[1:]), C - 1)]
            keep = val >= 1e-3 * max(float(val.max()), 1e-300)  # the heat map's 3 decades
            pts = np.concatenate(dens_pts)
            self._set_points(h["u2_density"], pts[keep], heat_colors(val)[keep])
        else:
            self._set_points(h["u2_density"], np.zeros((0, 3)), np.zeros((0, 3)))
        # drawn u2s, their rays, triangulated x's (one colour per c)
        col_ck = np.repeat(PALETTE[np.arange(C) % len(PALETTE)][:, None], K, axis=1)
        u2_pts = np.zeros((C, K, 3))
        for w in np.unique(d.u2_view):
            if 0 <= w < len(self.geoms):
                sel = d.u2_view == w
                u2_pts[sel] = self.geoms[int(w)].plane_points(d.u2_pix[sel])
        shown = (d.u2_view >= 0) & (d.u2_view < len(self.geoms)) & (d.u2_view != d.view)
        self._set_points(h["u2"], u2_pts[shown], col_ck[shown])
        t2 = np.einsum("ckj,ckj->ck", x - d.ray2_origin, d.ray2_dir) + margin
        self._set_lines(
            h["rays2"],
            ray_segments(d.ray2_origin[valid], d.ray2_dir[valid], t2[valid]),
            col_ck[valid],
        )
        self._set_points(h["x"], x[valid], col_ck[valid])
        for g in self.geoms:
            on = self.stage == "draws" and g.index == d.view
            h[f"frustum_{g.index}"].color = _ACTIVE_COLOR if on else _FRUSTUM_COLOR
        if "draw_info" in self.gui:
            self.gui["draw_info"].content = self._draw_md(d, valid)

    def _draw_md(self, d: Draw, valid: np.ndarray) -> str:
        what = "live probe" if d.index < 0 else f"draw {d.index} of the run"
        C, K = valid.shape
        out = [
            f"**{what}**: view {d.view}, u1 = ({int(d.pix[0])}, {int(d.pix[1])}); "
            f"{int(valid.sum())}/{C * K} x triangulated"
        ]
        if d.c_err is not None:
            out.append("c error (mm): " + ", ".join(f"{e:.1f}" for e in d.c_err))
        if d.x_err is not None and valid.any():
            e = d.x_err[valid]
            good = float((e < 0.05 * self.diam).mean() * 100)
            out.append(f"x error: median {np.median(e):.1f} mm; {good:.0f} % < 5 % of diam.")
        return "  \n".join(out)

    # ------------------------------------------------------------------ triplets / hypotheses

    def _on_triplet_slider(self) -> None:
        if self.triplets is None:
            return
        self._show_triplet(int(self.gui["triplet_slider"].value))
        self._enter("triplets")

    def _show_triplet(self, t: int) -> None:
        tp, co, h = self.triplets, self.corr, self.handles
        t = int(np.clip(t, 0, len(tp.snr) - 1))
        pose = tp.poses[t]
        self._set_pose(h["tri_ghost"], pose)
        md = [f"**triplet {t}** of {len(tp.snr)} best (of {tp.n_drawn} drawn): SNR {tp.snr[t]:.3g}"]
        if tp.pose_err is not None:
            md.append(
                f"Kabsch pose error {tp.pose_err[t]:.1f} mm "
                f"({100 * tp.pose_err[t] / self.diam:.1f} % of diam.)"
            )
        if co is not None:
            idx = tp.idx[t]
            xw = co.x[idx].astype(np.float64)
            xo = transform(pose, co.c[idx].astype(np.float64))
            self._set_lines(h["tri_world"], triangle_segments(xw), (0, 200, 255))
            self._set_lines(h["tri_obj"], triangle_segments(xo), (255, 60, 160))
            self._set_points(h["tri_x"], xw, np.array([(0, 200, 255)] * 3))
            res = np.linalg.norm(xw - xo, axis=1)
            md.append("residuals |x − T c| (mm): " + ", ".join(f"{r:.1f}" for r in res))
            if co.x_err is not None:
                md.append("x errors (mm): " + ", ".join(f"{e:.1f}" for e in co.x_err[idx]))
        self.gui["triplet_info"].content = "  \n".join(md)

    def _on_hyp_slider(self) -> None:
        if self.hyps is None:
            return
        self._show_hyp(int(self.gui["hyp_slider"].value))
        self._enter("hypotheses")

    def hyp_index(self, rank: int) -> int:
        """Index into the trace's Hypotheses of the hypothesis at ``rank`` by total score."""
        return int(self.hyp_order[int(rank)])

    def _show_hyp(self, rank: int) -> None:
        hp = self.hyps
        rank = int(np.clip(rank, 0, len(hp.total) - 1))
        i = self.hyp_index(rank)
        self._set_pose(self.handles["hyp_ghost"], hp.poses[i])
        md = [
            f"**rank {rank}** (hypothesis {i}{', the winner' if i == hp.best else ''})",
            f"mask {hp.mask_score[i]:.3f} · corr {hp.corr_score[i]:.3f} · "
            f"total **{hp.total[i]:.3f}**",
        ]
        if hp.per_view_mask is not None:
            md.append("| view | s_M (nats) | s_C (nats) | s_M/log 2 + s_C/log N |")
            md.append("|---|---|---|---|")
            for v in range(hp.per_view_mask.shape[1]):
                md.append(
                    f"| {v} | {hp.per_view_mask[i, v]:.3f} | {hp.per_view_corr[i, v]:.3f} | "
                    f"{hp.per_view_total[i, v]:.3f} |"
                )
        if hp.pose_err is not None:
            md.append(
                f"pose error {hp.pose_err[i]:.1f} mm ({100 * hp.pose_err[i] / self.diam:.1f} %)"
            )
        self.gui["hyp_info"].content = "  \n".join(md)

    # ------------------------------------------------------------------ refinement / result

    def _on_refine_slider(self) -> None:
        if self.refine is None:
            return
        self._enter("refinement")
        self._show_refine(int(self.gui["refine_slider"].value))

    def _show_refine(self, i: int, move_estimate: bool = True) -> None:
        rf = self.refine
        i = int(np.clip(i, 0, len(rf.poses) - 1))
        if move_estimate:
            self._set_pose(self.handles["est_mesh"], rf.poses[i])
        md = [
            f"**iterate {i}** of {len(rf.poses) - 1}: objective {rf.objective[i]:.4f} nats/point"
        ]
        md.append(f"start {rf.objective[0]:.4f} → end {rf.objective[-1]:.4f}")
        verdict = "kept" if rf.accepted else "**rejected** (estimate stays at the start pose)"
        # the reference always keeps the refined pose (refine_keep_if_better: the guard)
        md.append(f"pose score {rf.score_start:.4f} → {rf.score_end:.4f}: refinement {verdict}")
        if rf.pose_err is not None:
            md.append(f"pose error {rf.pose_err[i]:.2f} mm (start {rf.pose_err[0]:.2f} mm)")
        self.gui["refine_info"].content = "  \n".join(md)

    def _errors_md(self) -> str:
        res = self.sr.run.result
        out = [f"method **{res.method}**, score {res.score:.3f}"]
        e = res.errors
        u = getattr(res, "errors_unrefined", None)  # newer traces: the pose before refinement
        if e is not None:

            def row(name: str, key: str, unit: str) -> str:
                cells = [_fmt(e.get(key), unit)]
                if key == "mssd_mm":
                    cells[0] += f" ({100 * e[key] / self.diam:.2f} % of diam.)"
                if u is not None:
                    cells.append(_fmt(u.get(key), unit))
                return f"| {name} | " + " | ".join(cells) + " |"

            head = "| error | refined | unrefined |" if u is not None else "| error | value |"
            out += [head, "|---" * (3 if u is not None else 2) + "|"]
            out += [
                row("MSSD", "mssd_mm", " mm"),
                row("MSPD", "mspd_px", " px"),
                row("rotation", "rot_deg", "°"),
                row("translation", "trans_mm", " mm"),
            ]
        else:
            out.append("no GT: errors unknown")
        t = res.timings
        out += ["", "| stage | s |", "|---|---|"]
        out += [f"| {k} | {v:.2f} |" for k, v in t.items()]
        out.append(f"| **total** | **{sum(t.values()):.2f}** |")
        return "\n".join(out)

    # ------------------------------------------------------------------ play

    def _play_loop(self) -> None:
        while not self._stop_event.wait(self.play_interval):
            try:
                with self._lock:
                    if self._stopped:
                        return
                    for play, slider in (
                        ("draw_play", "draw_slider"),
                        ("refine_play", "refine_slider"),
                    ):
                        if play in self.gui and self.gui[play].value:
                            with self.server.atomic():
                                self._step_slider(slider, 1)
            except Exception:  # a rebuild may swap handles under us; try again next tick
                continue

    # ------------------------------------------------------------------ re-run

    def rerun(self, wait: bool = False, **overrides: Any) -> threading.Thread | None:
        """Re-run the estimator in a worker thread with the Re-run folder's settings
        (``overrides`` of ``run_scene`` arguments win), then rebuild the scene.

        Returns the worker thread (joined first if ``wait``), or None if one is running.
        """
        with self._lock:
            if self._rerun_thread is not None and self._rerun_thread.is_alive():
                return None
            g = self.gui
            inst_label = g["rerun_instance"].value
            kwargs: dict[str, Any] = dict(
                scene_id=int(g["rerun_scene"].value),
                group=int(g["rerun_group"].value),
                instance=int(inst_label.split()[1]) if inst_label.startswith("GT ") else None,
                seed=int(g["rerun_seed"].value),
                n_mask_samples=int(g["rerun_masks"].value),
            )
            kwargs.update(overrides)
            self._rerun_thread = threading.Thread(
                target=self._rerun_worker, args=(kwargs,), name="viser-rerun", daemon=True
            )
            self._rerun_thread.start()
            thread = self._rerun_thread
        if wait:
            thread.join()
        return thread

    def _rerun_worker(self, kw: dict[str, Any]) -> None:
        from episurf_viz.scene_run import run_scene

        g = self.gui
        status, bar, button = g["rerun_status"], g["rerun_progress"], g["rerun_button"]
        sr = self.sr
        cfg = dataclasses.replace(
            sr.config, seed=int(kw.pop("seed")), n_mask_samples=int(kw.pop("n_mask_samples"))
        )
        t0 = time.perf_counter()

        def say(step: str) -> None:
            k = RUN_STEPS.index(step) if step in RUN_STEPS else 0
            bar.value = 100.0 * (k + 0.5) / len(RUN_STEPS)
            status.content = f"re-running: **{step}** ({time.perf_counter() - t0:.1f} s)"

        button.disabled = True
        bar.visible = True
        reapply()  # --threads auto: the cores idle now
        try:
            new = run_scene(
                kw.pop("scene_id"),
                dataset=sr.dataset.root,
                split=sr.dataset.split_path.name,
                model=sr.model_spec,
                seed=cfg.seed,
                device=str(sr.run.problem.device),
                draws=max(len(sr.trace.draws), 1),
                config=cfg,
                progress=say,
                command=f"{sr.command.split(' (re-run')[0]} (re-run from the viser GUI)",
                **kw,
            )
        except Exception as e:  # shown in the GUI; the old scene stays
            status.content = f"re-run failed: `{type(e).__name__}: {e}`"
            bar.visible = False
            button.disabled = False
            return
        with self._lock:
            if self._stopped:
                return
            self.sr = new
            self.current_draw = None
            self.server.gui.reset()
            self.server.scene.reset()
            self._build()
            self.gui["rerun_status"].content = (
                f"re-ran in {time.perf_counter() - t0:.1f} s (seed {cfg.seed}, "
                f"{cfg.n_mask_samples} mask samples)"
            )

    # ------------------------------------------------------------------ save / bench

    def save_scene(self, path: str | Path | None = None, fmt: str | None = None) -> Path:
        """Save the current 3D scene (not the GUI) as a standalone page or ``.viser`` file.

        Never overwrites: a numeric suffix is added if the file exists. The path written is
        shown in the Share folder and returned.
        """
        with self._lock:
            g = self.gui
            fmt = fmt or g["save_format"].value
            path = Path(path or g["save_path"].value).expanduser()
            suffix = ".html" if fmt == "html" else ".viser"
            if path.suffix != suffix:
                path = path.with_suffix(suffix)
            ser = self.server.get_scene_serializer()
            if fmt == "html":
                data = ser.as_html().encode("utf-8")
            else:
                data = ser.serialize()
        if not path.parent.is_dir():
            g["save_info"].content = f"folder `{path.parent}` does not exist"
            raise FileNotFoundError(f"folder {path.parent} does not exist")
        out = _write_new(path, data)
        self.last_saved = out
        g["save_info"].content = f"saved `{out}` ({len(data) / 1e6:.1f} MB)"
        return out

    def time_step(self, n: int = 10) -> dict[str, float]:
        """Mean latency (ms) of stepping the draw slider and of a live probe, ``n`` of each.

        Returns ``{"step_ms", "probe_ms", "step_max_ms", "probe_max_ms", "n"}`` (step values
        are NaN when the run has fewer than 2 draws).
        """
        rng = np.random.default_rng(0)
        steps, probes = [], []
        for _ in range(n):
            if self.n_draws >= 2:
                t0 = time.perf_counter()
                self._locked(lambda: self._step_slider("draw_slider", 1))()
                steps.append(time.perf_counter() - t0)
            v = int(rng.integers(len(self.views)))
            if self.masks is not None:
                ys, xs = np.nonzero(self.masks.probs[v] > 0.5)
            else:
                ys = xs = np.array([], dtype=np.int64)
            if len(xs):
                j = int(rng.integers(len(xs)))
                pix = (int(xs[j]), int(ys[j]))
            else:
                pix = (self.res // 2, self.res // 2)
            t0 = time.perf_counter()
            self.probe(v, pix)
            probes.append(time.perf_counter() - t0)

        def ms(a: list[float], f: Callable) -> float:
            return float(f(a) * 1000) if a else float("nan")

        return {
            "step_ms": ms(steps, np.mean),
            "probe_ms": ms(probes, np.mean),
            "step_max_ms": ms(steps, np.max),
            "probe_max_ms": ms(probes, np.max),
            "n": int(n),
        }
