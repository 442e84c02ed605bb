"""The viser debugger: scene nodes follow the GUI, probes are right, saving never overwrites,
and a real browser renders the scene (slow)."""

from __future__ import annotations

import random
import threading
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from core.metrics.symmetry import symmetric_point_distance, symmetry_transforms
from core.trace import Correspondences, Hypotheses, Refinement, Triplets
from episurf_viz.view import style
from episurf_viz.view.summary import result_markdown
from episurf_viz.viser import PANELS, ViserDebugger, pose_of_handle, unique_path
from episurf_viz.viser.geom import ViewGeom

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


def test_draw_slider_moves_u1_and_heat(dbg):
    draws = dbg.draws
    assert len(draws) >= 2
    s = dbg.gui["draw_slider"]
    s.value = 1
    s.value = 0
    assert dbg.stage == "draws"
    assert dbg.handles["stage_draws"].visible and not dbg.handles["stage_hypotheses"].visible
    pos0 = np.array(dbg.handles["u1"].position)
    heat0 = np.array(dbg.handles["heat"].colors)
    s.value = 1
    pos1 = np.array(dbg.handles["u1"].position)
    heat1 = np.array(dbg.handles["heat"].colors)
    assert np.linalg.norm(pos1 - pos0) > 1.0
    assert (heat0 != heat1).any()
    d = draws[1]
    assert dbg.current_draw is d
    np.testing.assert_allclose(pos1, dbg.geoms[d.view].plane_points(d.pix[None])[0], atol=1e-4)
    _check_heat(heat1, d.p_c)
    # the u1 marker lies on the ray of u1
    r = pos1 - d.ray1_origin
    assert np.linalg.norm(np.cross(r / np.linalg.norm(r), d.ray1_dir)) < 1e-5
    # the next / previous buttons step (and wrap)
    dbg.gui["draw_next"].value = True
    assert int(s.value) == 2 and dbg.current_draw is draws[2]
    dbg.gui["draw_prev"].value = True
    dbg.gui["draw_prev"].value = True
    assert int(s.value) == 0


def test_draw_slider_covers_every_draw_of_the_run(dbg, scene_run_fast):
    """Beyond the traced draws, the slider recomputes draws exactly from the run."""
    from core.trace import MaskSamples

    s = dbg.gui["draw_slider"]
    n = scene_run_fast.config.n_mask_samples
    assert dbg.n_draws == n and int(s.max) == n - 1
    traced = dbg.draws[1]
    again = scene_run_fast.run.draw(index=traced.index)
    np.testing.assert_allclose(again.p_c, traced.p_c, rtol=1e-5, atol=1e-8)
    np.testing.assert_array_equal(again.u2_pix, traced.u2_pix)
    k = n - 7
    assert k not in {d.index for d in dbg.draws}
    s.value = k
    d = dbg.current_draw
    assert d.index == k and dbg.stage == "draws"
    ms = scene_run_fast.trace.one(MaskSamples)
    assert d.view == ms.view[k] and tuple(d.pix) == tuple(ms.pix[k])
    pos = np.array(dbg.handles["u1"].position)
    np.testing.assert_allclose(pos, dbg.geoms[d.view].plane_points(d.pix[None])[0], atol=1e-4)
    dbg.gui["draw_next"].value = True
    assert dbg.current_draw.index == k + 1
    s.value = 0


def test_draw_nodes_show_the_view_model(dbg):
    """Contract: what the draws stage shows is the view model's DrawView, node by node."""
    for k in (0, 1, 2):
        dbg.gui["draw_slider"].value = k
        dv = dbg.current
        assert dv.index == k and dv.draw is dbg.vm.draw_artifact(k)
        ok = dv.valid
        assert ok.any()
        h = dbg.handles
        np.testing.assert_allclose(np.asarray(h["x"].points), dv.x[ok], atol=1e-3)
        np.testing.assert_array_equal(np.asarray(h["x"].colors), dv.x_colors[ok])
        np.testing.assert_array_equal(np.asarray(h["u2"].colors), dv.x_colors[ok])
        rays = np.asarray(h["rays2"].points)
        np.testing.assert_allclose(rays, dv.rays2[ok], atol=1e-2)
        np.testing.assert_allclose(np.asarray(h["ray1"].points)[0], dv.ray1, atol=1e-2)
        np.testing.assert_array_equal(np.asarray(h["heat"].colors), dv.p_c_colors)
        np.testing.assert_array_equal(np.asarray(h["c"].colors), dv.c_colors)
        _, _, cols = dv.line_points(None)
        np.testing.assert_array_equal(np.asarray(h["u2_density"].colors), cols)
    # one c's distribution instead of the mean over c
    dbg.gui["draw_c"].value = "c1"
    _, _, cols = dbg.current.line_points(1)
    np.testing.assert_array_equal(np.asarray(dbg.handles["u2_density"].colors), cols)
    dbg.gui["draw_c"].value = "all c"


def test_result_colours_use_the_one_error_scale(dbg, scene_run_fast):
    """The x cloud: core's valid correspondences, coloured on the shared error scale."""
    corr = scene_run_fast.trace.one(Correspondences)
    cloud = dbg.handles["cloud"]
    np.testing.assert_allclose(np.asarray(cloud.points), corr.x[corr.valid], atol=1e-3)
    want = style.err_colors(corr.x_err[corr.valid], dbg.diam)
    np.testing.assert_array_equal(np.asarray(cloud.colors), want)
    at5 = np.abs(corr.x_err[corr.valid] / dbg.diam - 0.05) < 1e-3
    assert at5.any()
    assert (
        np.abs(np.asarray(cloud.colors)[at5].astype(int) - (255, 220, 0)).max(axis=1) <= 6
    ).all()


def test_play_toggle_advances_draws(dbg):
    dbg.play_interval = 0.05
    s = dbg.gui["draw_slider"]
    start = int(s.value)
    dbg.gui["draw_play"].value = True
    try:
        end = time.monotonic() + 10
        while int(s.value) == start and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        dbg.gui["draw_play"].value = False
    assert int(s.value) != start


def test_hypothesis_ghost_follows_rank(dbg, scene_run_fast):
    hyps = scene_run_fast.trace.one(Hypotheses)
    order = np.argsort(-hyps.total, kind="stable")
    assert order[0] == hyps.best
    for rank in (3, 0, len(order) - 1):
        dbg.gui["hyp_slider"].value = rank
        assert dbg.stage == "hypotheses"
        np.testing.assert_allclose(
            _pose(dbg.handles["hyp_ghost"]), hyps.poses[order[rank]], atol=1e-6
        )
        info = dbg.gui["hyp_info"].content
        assert f"rank {rank}" in info
        # the per-view terms shown are core's s_M, s_C and view totals, row by row
        rows = [ln for ln in info.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
        shown = np.array([[float(c) for c in ln.strip("| ").split(" | ")[1:]] for ln in rows])
        h = order[rank]
        want = np.stack(
            [hyps.per_view_mask[h], hyps.per_view_corr[h], hyps.per_view_total[h]], axis=1
        )
        np.testing.assert_allclose(shown, want, atol=6e-4)
    assert dbg.handles["stage_hypotheses"].visible


def test_triplet_stepper(dbg, scene_run_fast):
    tp = scene_run_fast.trace.one(Triplets)
    co = scene_run_fast.trace.one(Correspondences)
    dbg.gui["triplet_slider"].value = 4
    assert dbg.stage == "triplets"
    np.testing.assert_allclose(_pose(dbg.handles["tri_ghost"]), tp.poses[4], atol=1e-6)
    seg = np.asarray(dbg.handles["tri_world"].points)
    np.testing.assert_allclose(seg[:, 0], co.x[tp.idx[4]], atol=1e-3)
    obj = co.c[tp.idx[4]] @ tp.poses[4][:3, :3].T + tp.poses[4][:3, 3]
    np.testing.assert_allclose(np.asarray(dbg.handles["tri_obj"].points)[:, 0], obj, atol=1e-3)
    assert "SNR" in dbg.gui["triplet_info"].content


def test_refinement_slider_moves_estimate(dbg, scene_run_fast):
    ref = scene_run_fast.trace.one(Refinement)
    for i in (0, len(ref.poses) // 2, len(ref.poses) - 1):
        dbg.gui["refine_slider"].value = i
        assert dbg.stage == "refinement"
        np.testing.assert_allclose(_pose(dbg.handles["est_mesh"]), ref.poses[i], atol=1e-6)
    dbg.gui["refine_slider"].value = 0
    dbg.gui["stage"].value = "Result"  # leaving refinement puts the estimate back
    np.testing.assert_allclose(
        _pose(dbg.handles["est_mesh"]), scene_run_fast.run.result.world_T_obj, atol=1e-6
    )
    assert dbg.handles["cloud"].visible and dbg.handles["est_mesh"].visible


def test_one_stage_control(dbg):
    """The Stage buttons are the one control: choosing a panel shows its panel only and its
    3D stage; a panel's own slider enters that stage and the buttons follow."""
    want = {
        "Masks": "masks",
        "Draw": "draws",
        "Probe": "draws",
        "Triplet": "triplets",
        "Hypothesis": "hypotheses",
        "Refinement": "refinement",
        "Result": "result",
    }
    assert dict(PANELS) == want
    for label, stage in want.items():
        dbg.gui["stage"].value = label  # a click on the button
        assert dbg.stage == stage and dbg.panel == label
        assert [k for k, f in dbg.panels.items() if f.visible] == [label]
        for st in ("masks", "draws", "triplets", "hypotheses"):
            assert dbg.handles[f"stage_{st}"].visible == (st == stage)
    dbg.gui["hyp_slider"].value = 2
    assert dbg.stage == "hypotheses" and dbg.gui["stage"].value == "Hypothesis"
    assert dbg.panels["Hypothesis"].visible and not dbg.panels["Result"].visible


def test_stage_buttons_and_layers(dbg):
    dbg.gui["stage"].value = "Masks"
    assert dbg.handles["stage_masks"].visible and not dbg.handles["stage_draws"].visible
    assert "1500 u1s" in dbg.gui["stage_info"].content
    dbg.gui["stage"].value = "Result"
    dbg.gui["show_gt_mesh"].value = False
    assert not dbg.handles["gt_mesh"].visible
    dbg.gui["show_gt_mesh"].value = True
    assert dbg.handles["gt_mesh"].visible
    md = dbg.gui["errors"].content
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
    g = dbg.gui
    g["probe_view"].value = g["probe_view"].options[1]
    g["probe_x"].value = x
    g["probe_view"].value = g["probe_view"].options[0]
    g["probe_y"].value = y
    d = dbg.current_draw
    assert d.index == -1 and d.view == 0 and tuple(int(t) for t in d.pix) == (x, y)
    assert dbg.stage == "draws" and dbg.panel == "Probe"
    _check_heat(np.asarray(dbg.handles["heat"].colors), d.p_c)
    syms = torch.tensor(symmetry_transforms(sr.dataset.object(sr.crops.obj_id)))
    peak = torch.tensor(dbg.surface[int(np.argmax(d.p_c))], dtype=torch.float64)
    true = torch.tensor(v0.obj_coords[y, x], dtype=torch.float64)
    assert float(symmetric_point_distance(peak, true, syms)) < 3.0
    # the probe equals a direct call of the estimator's probe
    ref = sr.run.draw(view=0, pix=(x, y))
    np.testing.assert_allclose(d.p_c, ref.p_c, atol=1e-6)
    assert "peak p(c|u1)" in g["probe_info"].content


def test_click_on_frustum_probes_that_pixel(dbg):
    view, pix = 2, (60, 150)
    geom = dbg.geoms[view]
    o = dbg.views[view].world_T_cam[:3, 3]
    q = geom.plane_points(np.array([pix], float), lift=1.0)[0]
    event = SimpleNamespace(
        ray_origin=tuple(o), ray_direction=tuple((q - o) / np.linalg.norm(q - o))
    )
    dbg.frustum_click_cb(view)(event)
    d = dbg.current_draw
    assert d.view == view and tuple(int(t) for t in d.pix) == pix
    assert int(dbg.gui["probe_x"].value) == pix[0] and int(dbg.gui["probe_y"].value) == pix[1]


def test_callbacks_thread_safe(dbg):
    """Probes and rank changes from several threads leave one consistent state: the nodes
    show the draw the debugger says it shows, the ghost the rank its slider says."""
    errors: list[BaseException] = []

    def worker(k: int) -> None:
        try:
            for i in range(3):
                if k % 2:
                    dbg.probe(k % len(dbg.views), (100 + i, 110))
                else:
                    dbg.gui["hyp_slider"].value = (k + i) % 5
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
    np.testing.assert_allclose(np.asarray(dbg.handles["x"].points), dv.x[ok], atol=1e-3)
    pos = dbg.geoms[dv.view].plane_points(dv.pix[None])[0]
    np.testing.assert_allclose(np.asarray(dbg.handles["u1"].position), pos, atol=1e-4)
    rank = int(dbg.gui["hyp_slider"].value)
    np.testing.assert_allclose(
        _pose(dbg.handles["hyp_ghost"]), dbg.vm.hypotheses.poses[rank], atol=1e-6
    )


def test_save_scene_never_overwrites(dbg, tmp_path):
    target = tmp_path / "scene.html"
    dbg.gui["save_path"].value = str(target)
    dbg.gui["save_format"].value = "html"
    dbg.gui["save_button"].value = True  # clicking the button from Python
    first = dbg.last_saved
    assert first == target and target.stat().st_size > 10_000
    before = target.read_bytes()
    second = dbg.save_scene()
    assert second == tmp_path / "scene_1.html" and second.exists()
    assert target.read_bytes() == before
    assert str(second) in dbg.gui["save_info"].content
    v = dbg.save_scene(tmp_path / "scene", fmt="viser")
    assert v.suffix == ".viser" and v.stat().st_size > 1000
    assert unique_path(target) == tmp_path / "scene_2.html"


def test_time_step(dbg):
    """The latency measurement really steps the draw slider and probes (n of each)."""
    s = dbg.gui["draw_slider"]
    s.value = 0
    t = dbg.time_step(n=3)
    assert int(s.value) == 3  # three steps taken
    assert dbg.current.index == -1  # the last action was a live probe
    for k in ("step_ms", "probe_ms", "step_max_ms", "probe_max_ms"):
        assert np.isfinite(t[k]) and 0 < t[k] < 2000, k
    assert t["step_max_ms"] >= t["step_ms"] and t["probe_max_ms"] >= t["probe_ms"]


@pytest.mark.slow
def test_rerun_rebuilds_scene(scene_run_fast):
    d = ViserDebugger(scene_run_fast, port=_port())
    try:
        d.gui["rerun_seed"].value = 5
        d.gui["rerun_masks"].value = 300
        d.rerun(wait=True)
        assert "re-ran" in d.gui["rerun_status"].content
        assert d.sr is not scene_run_fast and d.sr.config.seed == 5
        assert d.sr.config.n_mask_samples == 300
        assert "seed 5" in d.gui["title"].content
        d.gui["hyp_slider"].value = 1
        hyps = d.sr.trace.one(Hypotheses)
        np.testing.assert_allclose(
            _pose(d.handles["hyp_ghost"]), hyps.poses[np.argsort(-hyps.total)[1]], atol=1e-6
        )
    finally:
        d.stop()


# --------------------------------------------------------------------------- real browser


def _browser():
    try:
        import browser  # tests/test_viz/browser.py (shared Playwright helper)
    except ImportError:
        return None
    return browser if browser.have_chromium() else None


@pytest.mark.slow
@pytest.mark.skipif(_browser() is None, reason="needs /usr/bin/chromium and playwright")
def test_browser_renders_scene(scene_run_fast):
    browser = _browser()
    d = ViserDebugger(scene_run_fast, port=_port())
    try:

        def loaded(page) -> bool:
            text = page.inner_text("body")
            if "Hypothesis" not in text or not page.query_selector("canvas"):
                return False
            png = browser.page_png(page, timeout=30)
            return png is not None and not browser.is_blank(png, region=(0, 0, 1200, 1000))

        with browser.open_page(d.url, wait_for=loaded, timeout=120, wait_s=3) as page:
            d.look("planes")
            page.wait_for_timeout(3000)
            png = page.screenshot(timeout=60_000)
            text = page.inner_text("body")
        with open("/tmp/viser_screenshot.png", "wb") as f:
            f.write(png)
        assert not browser.is_blank(png, region=(0, 0, 1200, 1000), min_colors=200)
        for word in (
            "Stage",
            "Draw",
            "Probe",
            "Triplet",
            "Hypothesis",
            "Refinement",
            "Result",
            "MSSD",
        ):
            assert word in text, word
    finally:
        d.stop()
