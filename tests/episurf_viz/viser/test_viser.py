"""The viser debugger: scene nodes follow the GUI, probes are right, saving never overwrites,
and a real browser renders the scene (slow)."""

from __future__ import annotations

import ast
import random
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from core.metrics.symmetry import symmetric_point_distance, symmetry_transforms
from core.trace import Correspondences, Hypotheses, Refinement, Triplets
from episurf_viz.run.actions import scene_actions
from episurf_viz.view import style
from episurf_viz.view.summary import result_markdown
from episurf_viz.viser import LAYERS, PANELS, ViserDebugger, pose_of_handle, unique_path
from episurf_viz.viser.geom import ViewGeom, camera_basis, occluded_share

torch.set_num_threads(1)


def _port() -> int:
    return random.randint(20_000, 60_000)


@pytest.fixture(scope="module")
def dbg(scene_run_fast, tmp_path_factory):
    d = ViserDebugger(scene_run_fast, port=_port(), save_dir=tmp_path_factory.mktemp("saved"))
    yield d
    d.stop()


def _pose(h) -> np.ndarray:
    return pose_of_handle(np.asarray(h.wxyz), np.asarray(h.position))


def test_server_url_and_stop(scene_run_fast):
    a = ViserDebugger(scene_run_fast, port=_port())
    try:
        b = ViserDebugger(scene_run_fast, port=a.port)  # busy port: skipped silently
        try:
            assert b.port != a.port
            assert b.url == f"http://127.0.0.1:{b.port}"
        finally:
            b.stop()
            b.stop()  # idempotent
    finally:
        a.stop()


def test_view_geometry_round_trip(scene_run_fast):
    """A crop pixel's point on the frustum image plane lies on that pixel's camera ray."""
    v = scene_run_fast.crops.views[1]
    g = ViewGeom.make(1, v.K_crop, v.cam_T_world, v.res, depth=300.0)
    pix = np.array([[0.0, 0.0], [111.5, 111.5], [200.0, 37.0]])
    pts = g.plane_points(pix, lift=1.0)
    cam = pts @ v.cam_T_world[:3, :3].T + v.cam_T_world[:3, 3]
    proj = cam @ v.K_crop.T
    np.testing.assert_allclose(proj[:, :2] / proj[:, 2:], pix, atol=1e-6)
    # the image plane is at the frustum depth, and a click ray maps back to the pixel
    vc = np.linalg.inv(g.world_T_vcam)
    np.testing.assert_allclose(pts @ vc[:3, :3].T[:, 2] + vc[2, 3], 300.0, atol=1e-6)
    o = v.world_T_cam[:3, 3]
    for p, q in zip(pix, pts, strict=True):
        np.testing.assert_allclose(g.pixel_of_ray(o, (q - o) / np.linalg.norm(q - o)), p, atol=1e-6)
    # the warped image keeps the crop centre at the centre (principal point centred)
    c = (v.res - 1) / 2
    h = g.H @ np.array([c, c, 1.0])
    np.testing.assert_allclose(h[:2] / h[2], [c, c], atol=1e-6)


def _check_heat(colors: np.ndarray, p: np.ndarray) -> None:
    """The heat map of p(c|u1) by its definition (not by the code that draws it): the
    likeliest sample hottest, samples under 1e-3 of it coldest, 10^-1.5 of it the middle
    anchor, and hotter colours never on less likely samples."""
    colors = np.asarray(colors, dtype=np.int64)
    top = int(np.argmax(p))
    assert tuple(colors[top]) == (255, 230, 40)
    cold = p < 1e-3 * p.max()
    assert cold.any() and (colors[cold] == (30, 20, 70)).all()
    lut = style.HEAT_LUT.astype(np.int64)
    idx = np.argmin(np.abs(colors[:, None] - lut[None]).sum(-1), axis=1)  # position in the map
    order = np.argsort(p, kind="stable")
    assert (np.diff(idx[order]) >= 0).all()
    with np.errstate(divide="ignore"):
        mid = np.abs(np.log10(p / p.max()) + 1.5) < 0.002
    if mid.any():
        assert np.abs(colors[mid] - (30, 150, 140)).max() <= 3


def _draw_slider(dbg):
    return dbg.draw_panel.handles.stepper.slider


def test_draw_slider_moves_u1_and_heat(dbg):
    draws = dbg.vm.traced
    assert len(draws) >= 2
    s = _draw_slider(dbg)
    nodes = dbg.draw_stage.nodes
    s.value = 1
    s.value = 0
    assert dbg.stage == "draws"
    frames = dbg.nodes.stage_frames
    assert frames["draws"].visible and not frames["hypotheses"].visible
    pos0 = np.array(nodes.u1.position)
    heat0 = np.array(nodes.heat.colors)
    s.value = 1
    pos1 = np.array(nodes.u1.position)
    heat1 = np.array(nodes.heat.colors)
    assert np.linalg.norm(pos1 - pos0) > 1.0
    assert (heat0 != heat1).any()
    d = draws[1]
    assert dbg.current.draw is d
    np.testing.assert_allclose(pos1, dbg.geoms[d.view].plane_points(d.pix[None])[0], atol=1e-4)
    _check_heat(heat1, d.p_c)
    # the u1 marker lies on the ray of u1
    r = pos1 - d.ray1_origin
    assert np.linalg.norm(np.cross(r / np.linalg.norm(r), d.ray1_dir)) < 1e-5
    # the next / previous buttons step (and wrap); the shown camera is highlighted
    stepper = dbg.draw_panel.handles.stepper
    stepper.next.value = True
    assert int(s.value) == 2 and dbg.current.draw is draws[2]
    cols = [tuple(int(c) for c in fr.color) for fr in dbg.nodes.frustums]
    assert cols[draws[2].view] == style.U1_COLOR
    assert cols.count(style.FRUSTUM_COLOR) == len(cols) - 1
    stepper.prev.value = True
    stepper.prev.value = True
    assert int(s.value) == 0


def test_draw_slider_covers_every_draw_of_the_run(dbg, scene_run_fast):
    """Beyond the traced draws, the slider recomputes draws exactly from the run."""
    from core.trace import MaskSamples

    s = _draw_slider(dbg)
    n = scene_run_fast.config.n_mask_samples
    assert dbg.vm.n_draws == n and int(s.max) == n - 1
    traced = dbg.vm.traced[1]
    again = scene_run_fast.run.draw(index=traced.index)
    np.testing.assert_allclose(again.p_c, traced.p_c, rtol=1e-5, atol=1e-8)
    np.testing.assert_array_equal(again.u2_pix, traced.u2_pix)
    k = n - 7
    assert k not in {d.index for d in dbg.vm.traced}
    s.value = k
    d = dbg.current.draw
    assert d.index == k and dbg.stage == "draws"
    ms = scene_run_fast.trace.one(MaskSamples)
    assert d.view == ms.view[k] and tuple(d.pix) == tuple(ms.pix[k])
    pos = np.array(dbg.draw_stage.nodes.u1.position)
    np.testing.assert_allclose(pos, dbg.geoms[d.view].plane_points(d.pix[None])[0], atol=1e-4)
    dbg.draw_panel.handles.stepper.next.value = True
    assert dbg.current.draw.index == k + 1
    s.value = 0


def test_draw_nodes_show_the_view_model(dbg):
    """Contract: what the draws stage shows is the view model's DrawView, node by node."""
    h = dbg.draw_stage.nodes
    for k in (0, 1, 2):
        _draw_slider(dbg).value = k
        dv = dbg.current
        assert dv.index == k and dv.draw is dbg.vm.draw_artifact(k)
        ok = dv.valid
        assert ok.any()
        np.testing.assert_allclose(np.asarray(h.x.points), dv.x[ok], atol=1e-3)
        np.testing.assert_array_equal(np.asarray(h.x.colors), dv.x_colors[ok])
        np.testing.assert_array_equal(np.asarray(h.u2.colors), dv.x_colors[ok])
        np.testing.assert_allclose(np.asarray(h.rays2.points), dv.rays2[ok], atol=1e-2)
        np.testing.assert_allclose(np.asarray(h.ray1.points)[0], dv.ray1, atol=1e-2)
        np.testing.assert_array_equal(np.asarray(h.heat.colors), dv.p_c_colors)
        np.testing.assert_array_equal(np.asarray(h.c.colors), dv.c_colors)
        _, _, cols = dv.line_points(None)
        np.testing.assert_array_equal(np.asarray(h.u2_density.colors), cols)
        assert dbg.draw_panel.handles.info.content == dv.text(dbg.vm.scene.diameter)
    # one c's distribution instead of the mean over c: the label maps to its c
    choice = dbg.draw_panel.handles.c_choice
    assert choice.options[0] == "all c" and len(choice.options) == dv.c.shape[0] + 1
    choice.value = choice.options[2]
    assert dbg.draw_stage.c_choice == 1
    _, _, cols = dbg.current.line_points(1)
    np.testing.assert_array_equal(np.asarray(h.u2_density.colors), cols)
    choice.value = "all c"
    assert dbg.draw_stage.c_choice is None


def test_result_colours_use_the_one_error_scale(dbg, scene_run_fast):
    """The x cloud: core's valid correspondences, coloured on the shared error scale."""
    corr = scene_run_fast.trace.one(Correspondences)
    cloud = dbg.nodes.cloud
    np.testing.assert_allclose(np.asarray(cloud.points), corr.x[corr.valid], atol=1e-3)
    want = style.err_colors(corr.x_err[corr.valid], dbg.vm.scene.diameter)
    np.testing.assert_array_equal(np.asarray(cloud.colors), want)
    at5 = np.abs(corr.x_err[corr.valid] / dbg.vm.scene.diameter - 0.05) < 1e-3
    assert at5.any()
    assert (
        np.abs(np.asarray(cloud.colors)[at5].astype(int) - (255, 220, 0)).max(axis=1) <= 6
    ).all()


def test_play_toggle_advances_draws(dbg):
    dbg.play_interval = 0.05
    s = _draw_slider(dbg)
    start = int(s.value)
    dbg.draw_panel.handles.play.value = True
    try:
        end = time.monotonic() + 10
        while int(s.value) == start and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        dbg.draw_panel.handles.play.value = False
    assert int(s.value) != start


def test_hypothesis_ghost_follows_rank(dbg, scene_run_fast):
    hyps = scene_run_fast.trace.one(Hypotheses)
    order = np.argsort(-hyps.total, kind="stable")
    assert order[0] == hyps.best
    h = dbg.hypothesis_panel.handles
    for rank in (3, 0, len(order) - 1):
        h.stepper.slider.value = rank
        assert dbg.stage == "hypotheses"
        np.testing.assert_allclose(_pose(h.ghost), hyps.poses[order[rank]], atol=1e-6)
        info = h.info.content
        assert f"rank {rank}" in info
        # the per-view terms shown are core's s_M, s_C and view totals, row by row
        rows = [ln for ln in info.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
        shown = np.array([[float(c) for c in ln.strip("| ").split(" | ")[1:]] for ln in rows])
        i = order[rank]
        want = np.stack(
            [hyps.per_view_mask[i], hyps.per_view_corr[i], hyps.per_view_total[i]], axis=1
        )
        np.testing.assert_allclose(shown, want, atol=6e-4)
    assert dbg.nodes.stage_frames["hypotheses"].visible


def test_triplet_stepper(dbg, scene_run_fast):
    tp = scene_run_fast.trace.one(Triplets)
    co = scene_run_fast.trace.one(Correspondences)
    h = dbg.triplet_panel.handles
    h.stepper.slider.value = 4
    assert dbg.stage == "triplets"
    np.testing.assert_allclose(_pose(h.ghost), tp.poses[4], atol=1e-6)
    seg = np.asarray(h.world.points)
    np.testing.assert_allclose(seg[:, 0], co.x[tp.idx[4]], atol=1e-3)
    obj = co.c[tp.idx[4]] @ tp.poses[4][:3, :3].T + tp.poses[4][:3, 3]
    np.testing.assert_allclose(np.asarray(h.obj.points)[:, 0], obj, atol=1e-3)
    assert "SNR" in h.info.content


def test_refinement_slider_moves_estimate(dbg, scene_run_fast):
    ref = scene_run_fast.trace.one(Refinement)
    slider, est = dbg.refinement_panel.handles.slider, dbg.nodes.est_mesh
    for i in (0, len(ref.poses) // 2, len(ref.poses) - 1):
        slider.value = i
        assert dbg.stage == "refinement"
        np.testing.assert_allclose(_pose(est), ref.poses[i], atol=1e-6)
    slider.value = 0
    dbg.controls.stage.value = "Result"  # leaving refinement puts the estimate back
    np.testing.assert_allclose(_pose(est), scene_run_fast.run.result.world_T_obj, atol=1e-6)
    assert est.visible and tuple(int(c) for c in est.color) == style.EST_COLOR


def test_one_stage_control(dbg):
    """The Stage buttons are the one control: choosing a panel shows its panel only and its
    3D stage; a panel's own slider enters that stage and the buttons follow."""
    assert tuple(dbg.controls.stage.options) == tuple(PANELS)
    for label, stage in PANELS.items():
        dbg.controls.stage.value = label  # a click on the button
        assert dbg.stage == stage and dbg.panel == label
        assert [k for k, f in dbg.folders.items() if f.visible] == [label]
        for st, frame in dbg.nodes.stage_frames.items():
            assert frame.visible == (st == stage)
    dbg.hypothesis_panel.handles.stepper.slider.value = 2
    assert dbg.stage == "hypotheses" and dbg.controls.stage.value == "Hypothesis"
    assert dbg.folders["Hypothesis"].visible and not dbg.folders["Result"].visible


def test_stage_buttons_and_layers(dbg):
    """Layers: each node shows where its layer is ticked and belongs to the stage; the x
    cloud starts off (Draw and Result show it once ticked)."""
    boxes = dbg.layers.handles.checkboxes
    assert set(boxes) == set(LAYERS)
    dbg.controls.stage.value = "Masks"
    frames = dbg.nodes.stage_frames
    assert frames["masks"].visible and not frames["draws"].visible
    assert "1500 u1s" in dbg.controls.info.content
    dbg.controls.stage.value = "Result"
    assert not dbg.nodes.cloud.visible
    assert dbg.nodes.gt_mesh.visible and dbg.nodes.est_mesh.visible
    boxes["cloud"].value = True
    assert dbg.nodes.cloud.visible
    dbg.controls.stage.value = "Draw"
    assert dbg.nodes.cloud.visible and not dbg.nodes.est_mesh.visible
    dbg.controls.stage.value = "Hypothesis"
    assert not dbg.nodes.cloud.visible
    boxes["cloud"].value = False
    dbg.controls.stage.value = "Draw"
    assert not dbg.nodes.cloud.visible
    dbg.controls.stage.value = "Result"
    assert not dbg.nodes.cloud.visible
    boxes["gt_mesh"].value = False
    assert not dbg.nodes.gt_mesh.visible
    boxes["gt_mesh"].value = True
    assert dbg.nodes.gt_mesh.visible
    md = dbg.result_panel.handles.errors.content
    assert md == result_markdown(dbg.sr)  # the table the recording's summary holds
    for key in ("MSSD", "% of diam", "MSPD", "rotation", "translation", "total"):
        assert key in md


def _inner_pixel(view) -> tuple[int, int]:
    """A visible object pixel far from the mask border."""
    m = cv2.erode(view.mask_visib.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    ys, xs = np.nonzero(m)
    assert len(xs) > 0
    k = int(np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2))
    return int(xs[k]), int(ys[k])


def test_probe_peaks_at_true_surface_point(dbg, scene_run_fast):
    sr = scene_run_fast
    v0 = sr.crops.views[0]
    x, y = _inner_pixel(v0)
    h = dbg.probe_panel.handles
    h.view.value = h.view.options[1]
    h.x.value = x
    h.view.value = h.view.options[0]
    h.y.value = y
    d = dbg.current.draw
    assert d.index == -1 and d.view == 0 and tuple(int(t) for t in d.pix) == (x, y)
    assert dbg.stage == "draws" and dbg.panel == "Probe"
    _check_heat(np.asarray(dbg.draw_stage.nodes.heat.colors), d.p_c)
    syms = torch.tensor(symmetry_transforms(sr.dataset.object(sr.crops.obj_id)))
    peak = torch.tensor(dbg.vm.scene.surface[int(np.argmax(d.p_c))], dtype=torch.float64)
    true = torch.tensor(v0.obj_coords[y, x], dtype=torch.float64)
    dist = float(symmetric_point_distance(peak, true, syms))
    assert dist < 3.0
    # the probe equals a direct call of the estimator's probe
    ref = sr.run.draw(view=0, pix=(x, y))
    np.testing.assert_allclose(d.p_c, ref.p_c, atol=1e-6)
    # the panel's text is the view model's, with the symmetry-aware GT distance
    dv = dbg.current
    assert h.info.content == dv.probe_text(dbg.vm.scene.diameter)
    np.testing.assert_allclose(dv.peak_err, dist, atol=1e-4)
    assert f"the peak is {dist:.1f} mm from it" in h.info.content


def test_click_on_frustum_probes_that_pixel(dbg):
    view, pix = 2, (60, 150)
    geom = dbg.geoms[view]
    o = dbg.vm.scene.cameras[view].world_T_cam[:3, 3]
    q = geom.plane_points(np.array([pix], float), lift=1.0)[0]
    event = SimpleNamespace(
        ray_origin=tuple(o), ray_direction=tuple((q - o) / np.linalg.norm(q - o))
    )
    dbg.probe_panel.click_callback(view)(event)
    d = dbg.current.draw
    assert d.view == view and tuple(int(t) for t in d.pix) == pix
    h = dbg.probe_panel.handles
    assert int(h.x.value) == pix[0] and int(h.y.value) == pix[1]
    assert h.view.value == h.view.options[view]


def test_callbacks_thread_safe(dbg):
    """Probes and rank changes from several threads leave one consistent state: the nodes
    show the draw the debugger says it shows, the ghost the rank its slider says."""
    errors: list[BaseException] = []
    hyp = dbg.hypothesis_panel.handles

    def worker(k: int) -> None:
        try:
            for i in range(3):
                if k % 2:
                    dbg.probe(k % len(dbg.geoms), (100 + i, 110))
                else:
                    hyp.stepper.slider.value = (k + i) % 5
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    ts = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(timeout=60)
    assert not errors
    dv = dbg.current
    assert dv.index == -1 and tuple(int(t) for t in dv.pix) == (102, 110)
    ok = dv.valid
    np.testing.assert_allclose(np.asarray(dbg.draw_stage.nodes.x.points), dv.x[ok], atol=1e-3)
    pos = dbg.geoms[dv.view].plane_points(dv.pix[None])[0]
    np.testing.assert_allclose(np.asarray(dbg.draw_stage.nodes.u1.position), pos, atol=1e-4)
    rank = int(hyp.stepper.slider.value)
    np.testing.assert_allclose(_pose(hyp.ghost), dbg.vm.hypotheses.poses[rank], atol=1e-6)


def test_save_scene_never_overwrites(dbg, tmp_path):
    target = tmp_path / "scene.html"
    h = dbg.share.handles
    h.path.value = str(target)
    h.format.value = "html"
    h.button.value = True  # clicking the button from Python
    first = dbg.share.last_saved
    assert first == target and target.stat().st_size > 10_000
    before = target.read_bytes()
    second = dbg.save_scene()
    assert second == tmp_path / "scene_1.html" and second.exists()
    assert target.read_bytes() == before
    assert str(second) in h.info.content
    v = dbg.save_scene(tmp_path / "scene", fmt="viser")
    assert v.suffix == ".viser" and v.stat().st_size > 1000
    assert unique_path(target) == tmp_path / "scene_2.html"


def test_time_step(dbg):
    """The latency measurement really steps the draw slider and probes (n of each)."""
    s = _draw_slider(dbg)
    s.value = 0
    t = dbg.time_step(n=3)
    assert int(s.value) == 3  # three steps taken
    assert dbg.current.index == -1  # the last action was a live probe
    for k in ("step_ms", "probe_ms", "step_max_ms", "probe_max_ms"):
        assert np.isfinite(t[k]) and 0 < t[k] < 2000, k
    assert t["step_max_ms"] >= t["step_ms"] and t["probe_max_ms"] >= t["probe_ms"]


def _first_view_numbers(cam_pos, look_at, fov, aspect, dbg) -> dict[str, float]:
    """Where the object and the images land on a page seen by a camera at ``cam_pos`` looking
    at ``look_at`` (vertical ``fov``, ``aspect``), in normalised page coordinates (-1..1)."""
    vs = dbg.vm.scene
    d = np.asarray(cam_pos, float) - np.asarray(look_at, float)
    d /= np.linalg.norm(d)
    r, u = camera_basis(d, np.array([0.0, 0.0, 1.0]))
    t = np.tan(fov / 2)

    def ndc(p: np.ndarray) -> np.ndarray:
        o = p - cam_pos
        z = o @ -d
        return np.stack([(o @ r) / z / (t * aspect), (o @ u) / z / t], axis=1)

    gt = vs.verts.astype(np.float64) @ vs.gt_pose[:3, :3].T + vs.gt_pose[:3, 3]
    obj = ndc(gt)
    mids = ndc(np.stack([g.plane_corners().mean(axis=0) for g in dbg.geoms]))
    quads = np.stack([g.plane_corners() for g in dbg.geoms])
    return {
        "object_height": float(obj[:, 1].max() - obj[:, 1].min()) / 2,  # share of the page
        "object_centre": float(np.abs(obj.mean(axis=0)).max()),
        "images_in": float(
            np.all((mids[:, 0] > -1) & (mids[:, 0] < 0.45) & (np.abs(mids[:, 1]) < 1))
        ),
        "hidden": occluded_share(np.asarray(cam_pos, float), gt[::20], quads),
    }


def test_first_view_frames_object_and_cameras(dbg):
    """The browser opens on the Result stage looking at the object from near the cameras'
    mean direction: the object about a fifth of the page height, in the middle, no image in
    front of it, every image's centre on the page; the x cloud off, both meshes on."""
    ic = dbg.server.initial_camera
    vs = dbg.vm.scene
    np.testing.assert_allclose(ic.look_at, vs.centre)
    first = dbg.camera_view("first")
    np.testing.assert_allclose(ic.position, first.position)
    n = _first_view_numbers(np.asarray(ic.position), np.asarray(ic.look_at), ic.fov, 1.5, dbg)
    assert n["object_height"] > 0.17 and n["object_centre"] < 0.1, n
    assert n["images_in"] == 1.0 and n["hidden"] == 0.0, n
    cams = np.array([c.world_T_cam[:3, 3] for c in vs.cameras]) - vs.centre
    toward = cams.mean(axis=0) / np.linalg.norm(cams.mean(axis=0))
    d = (ic.position - vs.centre) / np.linalg.norm(ic.position - vs.centre)
    assert d @ toward > np.cos(np.radians(31))
    # the view the first browser sees is the Result stage, meshes above no cloud
    fresh = ViserDebugger(dbg.sr, port=_port())
    try:
        assert fresh.panel == "Result" and fresh.stage == "result"
        assert fresh.nodes.est_mesh.visible and fresh.nodes.gt_mesh.visible
        assert not fresh.nodes.cloud.visible
    finally:
        fresh.stop()


def test_rerun_choices_map_labels_to_values(scene_run_fast):
    """The Re-run folder's dropdowns come from the command's actions and map their labels
    to scene, group and GT index without parsing; without actions there is no re-run."""
    actions = scene_actions(scene_run_fast)
    d = ViserDebugger(scene_run_fast, port=_port(), actions=actions)
    try:
        h = d.rerun_panel.handles
        assert tuple(h.scene.options) == tuple(f"{s:06d}" for s in actions.scene_ids)
        req = d.rerun_panel.request()
        sr = scene_run_fast
        assert (req.scene_id, req.group, req.instance) == (1, sr.group.group_id, sr.instance.gt_id)
        assert (req.seed, req.n_mask_samples) == (sr.config.seed, sr.config.n_mask_samples)
        insts = actions.instances(1, sr.group.group_id)
        assert len(h.instance.options) == len(insts) > 1
        h.instance.value = h.instance.options[1]
        assert d.rerun_panel.request().instance == insts[1].gt_id
        h.scene.value = h.scene.options[2]
        req = d.rerun_panel.request()
        assert req.scene_id == actions.scene_ids[2]
        assert req.group == actions.groups(req.scene_id)[0]
        assert req.instance == actions.instances(req.scene_id, req.group)[0].gt_id
    finally:
        d.stop()
    bare = ViserDebugger(scene_run_fast, port=_port())
    try:
        assert bare.rerun_panel is None
        with pytest.raises(RuntimeError):
            bare.rerun()
    finally:
        bare.stop()


def test_panels_have_a_narrow_context():
    """No viser module but app.py (and live.py, the page that hosts it while a run is
    estimated) imports app, imports inside a function, touches another object's private
    attribute or reaches core beyond core.trace (types and definitions)."""
    folder = Path(__file__).parents[3] / "episurf_viz" / "viser"
    for path in folder.glob("*.py"):
        tree = ast.parse(path.read_text())
        mods = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
        mods += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in mods if m.startswith("core") and m != "core.trace"], path
        if path.name not in ("app.py", "__init__.py", "live.py"):
            assert "episurf_viz.viser.app" not in mods, path
        top = {id(n) for n in tree.body}
        for block in tree.body:  # `if TYPE_CHECKING:` imports are top-level too
            if isinstance(block, ast.If) and getattr(block.test, "id", "") == "TYPE_CHECKING":
                top |= {id(n) for n in block.body}
        nested = [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)]
        assert all(id(n) in top for n in nested), f"{path}: import inside a function"
        private = [
            n.attr
            for n in ast.walk(tree)
            if isinstance(n, ast.Attribute)
            and n.attr.startswith("_")
            and not n.attr.startswith("__")
            and not (isinstance(n.value, ast.Name) and n.value.id in ("self", "cls"))
        ]
        assert not private, f"{path}: {private}"


@pytest.mark.slow
def test_rerun_rebuilds_scene(scene_run_fast):
    """A re-run shows each stage as it ends (the page rebuilt without the Re-run folder, the
    progress line naming the stage), then the new run with the folder back."""
    d = ViserDebugger(scene_run_fast, port=_port(), actions=scene_actions(scene_run_fast))
    shown: list[tuple[tuple[str, ...], bool, str]] = []
    replace = d._replace_run

    def watch(sr, status):
        replace(sr, status)
        shown.append((tuple(d.panels), d.rerun_panel is None, d.controls.progress.content))

    d._replace_run = watch
    try:
        h = d.rerun_panel.handles
        h.seed.value = 5
        h.masks.value = 300
        d.rerun(wait=True)
        assert [s[0] for s in shown[:5]] == [
            (),  # the new run's cameras, crops and GT, before any stage ends
            ("Masks",),
            ("Masks", "Draw"),
            ("Masks", "Draw", "Triplet"),
            ("Masks", "Draw", "Triplet", "Hypothesis"),
        ], shown
        assert all(no_folder and "re-running" in line for _, no_folder, line in shown[:5])
        assert shown[-1][0] == tuple(PANELS) and not shown[-1][1] and shown[-1][2] == ""
        assert "re-ran" in d.rerun_panel.handles.status.content
        assert d.sr is not scene_run_fast and d.sr.config.seed == 5
        assert d.sr.config.n_mask_samples == 300
        assert "seed 5" in d.controls.title.content
        d.hypothesis_panel.handles.stepper.slider.value = 1
        hyps = d.sr.trace.one(Hypotheses)
        np.testing.assert_allclose(
            _pose(d.hypothesis_panel.handles.ghost),
            hyps.poses[np.argsort(-hyps.total)[1]],
            atol=1e-6,
        )
    finally:
        d.stop()


# --------------------------------------------------------------------------- real browser


def _browser():
    try:
        from tests import browser  # tests/browser.py (shared Playwright helper)
    except ImportError:
        return None
    return browser if browser.have_chromium() else None


@pytest.mark.slow
@pytest.mark.skipif(_browser() is None, reason="needs /usr/bin/chromium and playwright")
def test_browser_first_view(scene_run_learned):
    """What a newcomer sees first, in a real browser (the shipped model, 1200 x 800): the
    camera the page reports frames the object (about a fifth of the page height, centred,
    not hidden) and every image's centre left of the GUI panel; the page shows the meshes
    (blue pixels) and not the red x cloud; every Stage button is there."""
    browser = _browser()
    d = ViserDebugger(scene_run_learned, port=_port())
    try:

        def loaded(page) -> bool:
            text = page.inner_text("body")
            if "Hypothesis" not in text or not page.query_selector("canvas"):
                return False
            png = browser.page_png(page, timeout=30)
            return png is not None and not browser.is_blank(png, region=(0, 0, 800, 800))

        page_kw = dict(width=1200, height=800, wait_for=loaded, timeout=180, wait_s=3)
        with browser.open_page(d.url, **page_kw) as page:
            browser.dismiss_notices(page)
            png = page.screenshot(timeout=60_000)
            text = page.inner_text("body")
            (client,) = d.server.get_clients().values()
            cam = client.camera
            pos, at, fov, aspect = (
                np.asarray(cam.position),
                np.asarray(cam.look_at),
                cam.fov,
                cam.aspect,
            )
        assert not browser.is_blank(png, region=(0, 0, 800, 800), min_colors=200)
        for word in ("Stage", "Draw", "Probe", "Triplet", "Hypothesis", "Refinement", "Result"):
            assert word in text, word
        assert "MSSD" in text
        np.testing.assert_allclose(pos, d.server.initial_camera.position, atol=1e-3)
        np.testing.assert_allclose(fov, d.server.initial_camera.fov, atol=1e-6)
        assert abs(aspect - 1.5) < 0.01
        n = _first_view_numbers(pos, at, fov, aspect, d)
        assert n["object_height"] > 0.17 and n["object_centre"] < 0.1, n
        assert n["images_in"] == 1.0 and n["hidden"] == 0.0, n
        img = browser.png_array(png)[:, 100:860].astype(int)  # left of the panel and gizmo
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        assert ((b > r + 40) & (b > 150)).mean() > 0.015  # the meshes
        assert ((r > 180) & (g < 90) & (b < 90)).mean() < 0.003  # the x cloud
    finally:
        d.stop()
