"""The rerun recording: every stage's entities, determinism, safety, checking and serving."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import json
import os
import shutil
import socket
import subprocess
import time
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from core.errors import DataError
from core.trace import Correspondences, Hypotheses, MemoryTrace, Refinement, Triplets
from episurf_viz.rerun import (
    LiveRecording,
    check_recording,
    entities,
    recording_id,
    rerun_binary,
    serve_recording,
    write_recording,
)
from episurf_viz.rerun import recording as rerun_recording
from episurf_viz.run.scene_run import SceneRun
from episurf_viz.run.versions import dependency_versions
from episurf_viz.view import build_view, style
from episurf_viz.view.summary import result_markdown
from tests.helpers import live_views

TIMELINES = {"draw", "triplet", "hypothesis", "refine_iter"}


# ------------------------------------------------------------------------------ helpers


@pytest.fixture(scope="module")
def rrd(scene_run_fast, tmp_path_factory) -> Path:
    """The fast run's recording, written once for the module."""
    path = tmp_path_factory.mktemp("rrd") / "fast.rrd"
    write_recording(scene_run_fast, path)
    return path


def _chunks(path: Path, blueprint: bool = False) -> list:
    st = path.stat()
    return _read_chunks(str(path), st.st_mtime_ns, st.st_size, blueprint)


@functools.lru_cache(maxsize=8)
def _read_chunks(path: str, _mtime: int, _size: int, blueprint: bool) -> list:
    reader = RrdReader(path)
    store = reader.blueprints()[0] if blueprint else None
    return list(reader.stream(store=store).to_chunks())


def _rows(path: Path) -> dict[tuple[str, str | None], int]:
    """Rows per (entity, timeline); timeline None for static rows (chunks summed)."""
    rows: dict[tuple[str, str | None], int] = defaultdict(int)
    for c in _chunks(path):
        if c.is_static:
            rows[(c.entity_path, None)] += c.num_rows
        for t in c.timeline_names:
            rows[(c.entity_path, t)] += c.num_rows
    return dict(rows)


def _column(path: Path, entity: str, name: str, timeline: str) -> dict[int, object]:
    """{time: value} of one component column of an entity on a timeline."""
    out = {}
    for c in _chunks(path):
        if c.entity_path != entity or c.is_static:
            continue
        rb = c.to_record_batch()
        if name not in rb.schema.names or timeline not in rb.schema.names:
            continue
        for t, v in zip(rb.column(timeline).to_pylist(), rb.column(name).to_pylist(), strict=True):
            if v is not None:
                out[t] = v
    return out


def _static(path: Path, entity: str, name: str):
    for c in _chunks(path):
        if c.entity_path == entity and c.is_static:
            rb = c.to_record_batch()
            if name in rb.schema.names:
                return rb.column(name).to_pylist()[-1]
    raise AssertionError(f"no static {name} at {entity}")


def _canonical(path: Path) -> list[tuple]:
    """Decoded content: one (entity, static, {column: hash}) per row, rerun's ids dropped.

    Chunk and row ids are time-based (they differ between writes) and the order in which
    the batcher flushes entities is not fixed, so rows are compared as a sorted multiset.
    """
    rows = []
    for c in _chunks(path):
        rb = c.to_record_batch()
        names = [n for n in rb.schema.names if n != "rerun.controls.RowId"]
        cols = {n: rb.column(n).to_pylist() for n in names}
        for i in range(rb.num_rows):
            cells = tuple(
                (n, hashlib.sha1(repr(cols[n][i]).encode()).hexdigest()) for n in sorted(names)
            )
            rows.append((c.entity_path, c.is_static, cells))
    return sorted(rows)


def _blueprint_paths(path: Path) -> set[str]:
    """Every entity path the file's default blueprint names: each view's origin and the
    path of each of its content rules (``$origin`` resolved; ``+ ``, ``- `` and ``/**``
    stripped)."""
    origins: dict[str, str] = {}
    rules: dict[str, list[str]] = {}
    for c in _chunks(path, blueprint=True):
        rb = c.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            origins[c.entity_path] = rb.column("ViewBlueprint:space_origin").to_pylist()[-1][0]
        if "ViewContents:query" in rb.schema.names:
            view = c.entity_path.removesuffix("/ViewContents")
            rules[view] = rb.column("ViewContents:query").to_pylist()[-1]
    assert origins and set(rules) <= set(origins)
    named = set(origins.values())
    for view, view_rules in rules.items():
        for rule in view_rules:
            rule = rule.removeprefix("+ ").removeprefix("- ").removesuffix("/**")
            named.add(rule.replace("$origin", origins[view]))
    return named


def _verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(rerun_binary()), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )


# ------------------------------------------------------------------------------ content


def test_every_stage_is_recorded(scene_run_fast, rrd):
    sr = scene_run_fast
    rows = _rows(rrd)
    V, n_draws = len(sr.crops), len(sr.trace.draws)
    assert n_draws > 0
    timelines = {t for _, t in rows if t is not None}
    assert timelines == TIMELINES  # no log_time / log_tick columns
    for i in range(V):
        cam = f"world/cams/v{i}"
        for ent in (cam, f"{cam}/crop", f"{cam}/crop/rgb", f"{cam}/crop/mask", f"{cam}/full"):
            assert rows.get((f"/{ent}", None)) == 1, ent
        assert rows[(f"/{cam}/full/rgb", None)] == 1
        assert rows[(f"/{cam}/full/crop_box", None)] == 1
        for ent in ("u1", "epiline", "p_u2", "u2"):
            assert rows[(f"/{cam}/crop/{ent}", "draw")] == n_draws, ent
    for ent in ("world/draw/x", "world/draw/ray1", "world/draw/ray2", "world/draw/surface/c"):
        assert rows[(f"/{ent}", "draw")] == n_draws, ent
    assert rows[("/plots/draw/p_u2", "draw")] == n_draws
    # p_c: positions once (draw 0) + colours per draw
    assert rows[("/world/draw/surface/p_c", "draw")] == n_draws + 1
    for ent in ("world/gt", "world/gt/mesh", "world/estimate", "world/estimate/mesh", "world"):
        assert rows[(f"/{ent}", None)] == 1, ent
    assert rows[("/world/corr", None)] == 1

    n_trip = len(sr.trace.one(Triplets).snr)
    for ent in ("world/triplet/x", "world/triplet/c_pose", "world/triplet/c_gt"):
        assert rows[(f"/{ent}", "triplet")] == n_trip, ent
    assert rows[("/world/triplet/pose", "triplet")] == n_trip
    assert rows[("/plots/triplet/snr", "triplet")] == n_trip

    n_hyp = len(sr.trace.one(Hypotheses).total)
    assert rows[("/world/hypothesis", "hypothesis")] == n_hyp
    assert rows[("/world/hypothesis/mesh", "hypothesis")] == 1
    assert rows[("/info/hypothesis", "hypothesis")] == n_hyp
    for s in ("total", "mask", "corr"):
        assert rows[(f"/plots/hypothesis/score/{s}", "hypothesis")] == n_hyp
    assert rows[("/plots/hypothesis/pose_err_mm", "hypothesis")] == n_hyp

    n_ref = len(sr.trace.one(Refinement).poses)
    assert rows[("/world/refine", "refine_iter")] == n_ref
    assert rows[("/plots/refine/objective", "refine_iter")] == n_ref
    assert rows[("/plots/refine/pose_err_mm", "refine_iter")] == n_ref

    for ent in ("info/summary", "info/config", "__properties/episurf", "__properties/errors"):
        assert rows[(f"/{ent}", None)] >= 1, ent
    assert _chunks(rrd, blueprint=True), "no default blueprint in the file"
    assert _verify(rrd).returncode == 0


def test_recording_writes_the_named_entities_and_the_blueprint_shows_them(scene_run_fast, rrd):
    """The entity paths in the file are exactly those :mod:`episurf_viz.rerun.entities`
    names, and every path the default blueprint names is one of them or a parent of some."""
    n_views = len(scene_run_fast.crops)
    rows = _rows(rrd)
    written = {e.removeprefix("/") for e, _ in rows if not e.startswith("/__properties")}
    assert written == entities.written_paths(n_views)
    assert {t for _, t in rows if t is not None} == set(entities.TIMELINES)
    named = _blueprint_paths(rrd)
    assert {entities.WORLD, entities.view(n_views - 1).full, entities.INFO_HYPOTHESIS} <= named
    for path in named:
        assert any(w == path or w.startswith(f"{path}/") for w in written), path


def test_logged_values_match_the_trace(scene_run_fast, rrd):
    sr = scene_run_fast
    draws = sr.trace.draws
    # u1 on its own crop, +0.5 px into rerun's pixel convention; empty in the others
    for v in range(len(sr.crops)):
        got = _column(rrd, f"/world/cams/v{v}/crop/u1", "Points2D:positions", "draw")
        assert sorted(got) == list(range(len(draws)))
        for i, d in enumerate(draws):
            if d.view == v:
                np.testing.assert_allclose(got[i], [d.pix + 0.5], atol=1e-4)
            else:
                assert got[i] == []
    # hypotheses ranked by total score: rank 0 is core's winner, totals never increase
    hyp = sr.trace.one(Hypotheses)
    trans = _column(rrd, "/world/hypothesis", "Transform3D:translation", "hypothesis")
    np.testing.assert_allclose(trans[0][0], hyp.poses[hyp.best][:3, 3], rtol=1e-5, atol=1e-3)
    totals = _column(rrd, "/plots/hypothesis/score/total", "Scalars:scalars", "hypothesis")
    shown = np.array([totals[r][0] for r in range(len(hyp.total))])
    assert shown[0] == pytest.approx(hyp.total[hyp.best])
    assert (np.diff(shown) <= 0).all()
    assert sorted(shown) == pytest.approx(sorted(hyp.total))  # every hypothesis, once
    for r in (1, len(shown) // 2, len(shown) - 1):  # each rank's pose is its score's
        h = int(np.flatnonzero(hyp.total == shown[r])[0])
        np.testing.assert_allclose(trans[r][0], hyp.poses[h][:3, 3], rtol=1e-5, atol=1e-3)
    # refinement objective per iterate
    ref = sr.trace.one(Refinement)
    obj = _column(rrd, "/plots/refine/objective", "Scalars:scalars", "refine_iter")
    assert [obj[i][0] for i in range(len(ref.objective))] == pytest.approx(ref.objective)
    # valid correspondences only
    corr = sr.trace.one(Correspondences)
    pts = _static(rrd, "/world/corr", "Points3D:positions")
    np.testing.assert_allclose(np.array(pts), corr.x[corr.valid], atol=1e-3)
    # reproducibility info
    assert _static(rrd, "/__properties/episurf", "command") == [sr.command]
    assert _static(rrd, "/__properties/episurf", "preset") == [sr.preset]  # custom here
    stored = json.loads(_static(rrd, "/__properties/episurf", "config")[0])
    assert stored == sr.config.to_dict()  # the full config
    versions = json.loads(_static(rrd, "/__properties/episurf", "versions")[0])
    assert versions == dependency_versions()
    assert versions["manifold3d"] == importlib.metadata.version("manifold3d")
    summary_text = _static(rrd, "/info/summary", "TextDocument:text")[0]
    assert f"torch {versions['torch']}" in summary_text
    assert sr.command in _static(rrd, "/info/summary", "TextDocument:text")[0]
    assert result_markdown(sr) in summary_text  # the table the viser Result panel shows
    assert RrdReader(rrd).recordings()[0].recording_id == recording_id(sr)
    assert _static(rrd, "/__properties/write", "complete") == [True]


def _colors(packed: list[int]) -> np.ndarray:
    """rerun's packed 0xRRGGBBAA colours -> (N, 3) uint8 RGB."""
    c = np.asarray(packed, dtype=np.uint64)
    return np.stack([(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255], axis=1).astype(np.uint8)


def test_recording_shows_the_view_model(scene_run_fast, rrd):
    """Contract: per draw, what the recording holds (read back from the file) is the view
    model's: valid x's and their error colours, u2s, p(u2) points, rays, p(c|u1) colours."""
    vm = build_view(scene_run_fast)
    dvs = vm.traced_views()
    x = _column(rrd, "/world/draw/x", "Points3D:positions", "draw")
    xc = _column(rrd, "/world/draw/x", "Points3D:colors", "draw")
    ray1 = _column(rrd, "/world/draw/ray1", "LineStrips3D:strips", "draw")
    rays2 = _column(rrd, "/world/draw/ray2", "LineStrips3D:strips", "draw")
    heat = _column(rrd, "/world/draw/surface/p_c", "Points3D:colors", "draw")
    for i, dv in enumerate(dvs):
        ok = dv.valid
        np.testing.assert_allclose(np.array(x[i]), dv.x[ok], atol=1e-3)
        np.testing.assert_array_equal(_colors(xc[i]), dv.x_colors[ok])
        np.testing.assert_allclose(np.array(ray1[i][0]), dv.ray1, atol=1e-2)
        np.testing.assert_allclose(np.array(rays2[i]), dv.rays2[ok], atol=1e-2)
        np.testing.assert_array_equal(_colors(heat[i]), dv.p_c_colors)
        views, pix, cols = dv.line_points(None)
        start = 0
        for v, p in zip(views, pix, strict=True):
            base = f"/world/cams/v{v}/crop"
            got = _column(rrd, f"{base}/p_u2", "Points2D:positions", "draw")[i]
            np.testing.assert_allclose(np.array(got).reshape(-1, 2), p + 0.5, atol=1e-4)
            gc = _column(rrd, f"{base}/p_u2", "Points2D:colors", "draw")[i]
            np.testing.assert_array_equal(_colors(gc), cols[start : start + len(p)])
            start += len(p)
            u2 = _column(rrd, f"{base}/u2", "Points2D:positions", "draw")[i]
            sel = ok & (dv.u2_view == v)
            np.testing.assert_allclose(np.array(u2).reshape(-1, 2), dv.u2_pix[sel] + 0.5, atol=1e-4)
    # the same error scale as the viser debugger: 5 % of the diameter is yellow
    assert tuple(style.err_colors(np.array([0.05 * vm.scene.diameter]), vm.scene.diameter)[0]) == (
        255,
        220,
        0,
    )
    cloud_c = _colors(_static(rrd, "/world/corr", "Points3D:colors"))
    np.testing.assert_array_equal(cloud_c, vm.scene.cloud_colors)
    # per triplet: its closed triangles (one strip each), colour and radius
    tv = vm.triplets
    for ent, tris, color in (
        ("x", tv.x, style.TRIANGLE_X_COLOR),
        ("c_pose", tv.c_pose, style.TRIANGLE_C_COLOR),
        ("c_gt", tv.c_gt, style.GT_COLOR),
    ):
        strips = _column(rrd, f"/world/triplet/{ent}", "LineStrips3D:strips", "triplet")
        colors = _column(rrd, f"/world/triplet/{ent}", "LineStrips3D:colors", "triplet")
        radii = _column(rrd, f"/world/triplet/{ent}", "LineStrips3D:radii", "triplet")
        assert sorted(strips) == list(range(tv.n)), ent
        for t in (0, tv.n // 2, tv.n - 1):
            want = np.concatenate([tris[t], tris[t][:1]])
            np.testing.assert_allclose(np.array(strips[t][0]), want, rtol=1e-6, atol=1e-4)
            assert tuple(_colors(colors[t])[0]) == color, ent
            assert radii[t] == pytest.approx([0.4 * 0.004 * vm.scene.diameter]), ent


def test_same_run_writes_the_same_content(scene_run_fast, tmp_path):
    """Decoded content is identical; the bytes are not (rerun's chunk/row ids are time-based)."""
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    write_recording(scene_run_fast, a)
    write_recording(scene_run_fast, b)
    assert _canonical(a) == _canonical(b)
    ids = {RrdReader(p).recordings()[0].recording_id for p in (a, b)}
    assert ids == {recording_id(scene_run_fast)}


def _without_gt(sr):
    """The same run as if the dataset had no GT: no GT pose, no errors anywhere."""
    arts = []
    for a in sr.trace.artifacts:
        names = {f.name for f in dataclasses.fields(a)}
        kw = {k: None for k in ("c_err", "x_err", "pose_err", "errors", "world_T_obj_gt")}
        arts.append(dataclasses.replace(a, **{k: v for k, v in kw.items() if k in names}))
    trace = MemoryTrace(draws_wanted=sr.trace.draw_indices, artifacts=arts)
    result = dataclasses.replace(sr.run.result, errors=None)
    return dataclasses.replace(
        sr,
        inputs=dataclasses.replace(
            sr.inputs, crops=dataclasses.replace(sr.crops, world_T_obj=None)
        ),
        run=dataclasses.replace(sr.run, result=result, trace=trace),
        trace=trace,
    )


def test_recording_without_gt(scene_run_fast, tmp_path):
    path = tmp_path / "no_gt.rrd"
    write_recording(_without_gt(scene_run_fast), path)
    check_recording(path)
    rows = _rows(path)
    assert ("/world/gt/mesh", None) not in rows
    assert ("/world/triplet/c_gt", "triplet") not in rows
    assert ("/plots/hypothesis/pose_err_mm", "hypothesis") not in rows
    assert rows[("/world/estimate/mesh", None)] == 1
    assert rows[("/world/draw/x", "draw")] == len(scene_run_fast.trace.draws)


# ------------------------------------------------------------------------------ live


def test_a_live_recording_logs_each_stage_when_it_ends_and_equals_the_written_one(
    scene_run_fast, tmp_path
):
    """Fed the live views of the run (each stage's end) and then the run, the live
    recording holds what ``write_recording`` writes for the finished run; the stages that
    need the finished run (the estimate, refinement, summary) wait for it."""
    live = LiveRecording(tmp_path / "live.rrd")
    live.update(SceneRun.live(scene_run_fast.inputs, MemoryTrace(), scene_run_fast.command))
    assert live.written == ["detections", "cameras"]  # before any stage: the cameras
    logged = []
    for view in live_views(scene_run_fast):
        live.update(view)
        logged.append(list(live.written))
    assert logged[0] == ["detections", "cameras", "masks"]
    assert logged[-1][-1] == "hypotheses" and "objects" not in logged[-1]
    live.update(scene_run_fast)
    live.close()
    write_recording(scene_run_fast, tmp_path / "written.rrd")
    assert _canonical(tmp_path / "live.rrd") == _canonical(tmp_path / "written.rrd")
    assert _chunks(tmp_path / "live.rrd", blueprint=True), "no default blueprint"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live.rrd", "written.rrd"]


def test_a_live_recording_cut_short_is_kept_and_says_what_it_holds(scene_run_fast, tmp_path):
    path = tmp_path / "cut.rrd"
    live = LiveRecording(path)
    for view in live_views(scene_run_fast)[:2]:  # u1s, then the draws: then an error
        live.update(view)
    live.close()
    check_recording(path)
    rows = _rows(path)
    assert rows[("/world/draw/x", "draw")] == len(scene_run_fast.trace.draws)
    assert ("/world/hypothesis", "hypothesis") not in rows
    assert ("/world/estimate/mesh", None) not in rows
    assert _static(path, "/__properties/write", "complete") == [False]
    assert _static(path, "/__properties/write", "stages") == [
        "detections,cameras,masks,draws,correspondences"
    ]
    with pytest.raises(DataError, match="exists; pass --force"):
        LiveRecording(path)


def test_a_live_run_without_gt_is_recorded_when_it_is_done(scene_run_fast, tmp_path):
    """Without GT there is no pose to centre the scene on until the estimate: nothing is
    logged before, and a run that never ends leaves no file."""
    no_gt = _without_gt(scene_run_fast)
    live = LiveRecording(tmp_path / "never.rrd")
    for view in live_views(no_gt):
        live.update(view)
    assert live.written == []
    live.close()
    assert list(tmp_path.iterdir()) == []
    live = LiveRecording(tmp_path / "done.rrd")
    live.update(no_gt)
    live.close()
    write_recording(no_gt, tmp_path / "written.rrd")
    assert _canonical(tmp_path / "done.rrd") == _canonical(tmp_path / "written.rrd")


# ------------------------------------------------------------------------------ safety


def test_refuses_to_overwrite_without_force(scene_run_fast, tmp_path):
    path = tmp_path / "out.rrd"
    path.write_bytes(b"keep me")
    with pytest.raises(DataError, match="exists; pass --force"):
        write_recording(scene_run_fast, path)
    assert path.read_bytes() == b"keep me"
    write_recording(scene_run_fast, path, force=True)
    check_recording(path)
    with pytest.raises(DataError, match=r"\.rrd"):
        write_recording(scene_run_fast, tmp_path / "out.txt")
    with pytest.raises(DataError, match="does not exist"):
        write_recording(scene_run_fast, tmp_path / "nope" / "out.rrd")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.rrd"]  # no temp files left


def test_ctrl_c_still_leaves_a_valid_file(scene_run_fast, tmp_path, monkeypatch):
    def interrupt(rec, ctx):
        raise KeyboardInterrupt

    stages = rerun_recording.STAGES
    cut = stages.index(rerun_recording.log_draws) + 1
    monkeypatch.setattr(rerun_recording, "STAGES", (*stages[:cut], interrupt, *stages[cut:]))
    path = tmp_path / "partial.rrd"
    with pytest.raises(KeyboardInterrupt):
        write_recording(scene_run_fast, path)
    assert _verify(path).returncode == 0
    check_recording(path)
    rows = _rows(path)
    assert rows[("/world/draw/x", "draw")] == len(scene_run_fast.trace.draws)
    assert ("/world/hypothesis", "hypothesis") not in rows
    assert _static(path, "/__properties/write", "complete") == [False]
    assert _static(path, "/__properties/write", "stages")[0].endswith("draws")
    assert [p.name for p in tmp_path.iterdir()] == ["partial.rrd"]


def test_a_failure_leaves_no_file(scene_run_fast, tmp_path, monkeypatch):
    def boom(rec, ctx):
        raise RuntimeError("boom")

    monkeypatch.setattr(rerun_recording, "STAGES", (*rerun_recording.STAGES[:3], boom))
    with pytest.raises(RuntimeError):
        write_recording(scene_run_fast, tmp_path / "x.rrd")
    assert list(tmp_path.iterdir()) == []


def test_check_recording_errors(rrd, tmp_path):
    check_recording(rrd)
    cases = {
        tmp_path / "missing.rrd": "no such file",
        tmp_path / "notes.txt": "expected a .rrd file",
        tmp_path / "garbage.rrd": "not a valid rerun recording",
        tmp_path / "truncated.rrd": "not a valid rerun recording",
    }
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "garbage.rrd").write_bytes(np.random.default_rng(0).bytes(5000))
    (tmp_path / "truncated.rrd").write_bytes(rrd.read_bytes()[: rrd.stat().st_size // 2])
    for path, msg in cases.items():
        with pytest.raises(DataError, match=msg) as e:
            check_recording(path)
        assert "\n" not in str(e.value) and str(path) in str(e.value)


# ------------------------------------------------------------------------------ serving


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_serve_and_stop(rrd):
    handle = serve_recording(rrd, port=0)
    try:
        assert handle.url.startswith(f"http://127.0.0.1:{handle.web_port}/?url=rerun%2Bhttp")
        with urllib.request.urlopen(f"http://127.0.0.1:{handle.web_port}/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        assert _group_alive(handle.pid)
    finally:
        handle.stop()
    assert not _group_alive(handle.pid)
    handle.stop()  # idempotent
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", handle.web_port)) != 0


def test_serve_errors(rrd, tmp_path):
    with pytest.raises(DataError, match="no such file"):
        serve_recording(tmp_path / "missing.rrd")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(DataError, match="in use"):
            serve_recording(rrd, port=s.getsockname()[1])


@pytest.mark.slow
@pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian chromium")
def test_web_viewer_shows_the_recording(rrd, tmp_path):
    from tests.browser import is_blank, page_png, screenshot

    def crops_drawn(page) -> bool:
        png = page_png(page, 90)
        if png is None:
            return False
        h = 1000
        # the crops row of the default blueprint: images, masks and overlays
        return not is_blank(png, region=(0, int(0.6 * h), 1600, int(0.82 * h)), min_colors=300)

    handle = serve_recording(rrd, port=0)
    try:
        out = tmp_path / "rerun.png"
        t0 = time.monotonic()
        png = screenshot(handle.url, out, wait_for=crops_drawn, timeout=240, wait_s=3)
        print(f"viewer showed the recording after {time.monotonic() - t0:.0f} s")
        assert not is_blank(png)
        if os.environ.get("RERUN_SCREENSHOT_OUT"):
            shutil.copy(out, os.environ["RERUN_SCREENSHOT_OUT"])
    finally:
        handle.stop()
    assert not _group_alive(handle.pid)


# ------------------------------------------------------------------------------ CLI


@pytest.mark.slow
def test_cli_scene_saves_a_valid_recording(tmp_path):
    from episurf_viz.cli import main

    out = tmp_path / "out.rrd"
    assert main(["scene", "000001", "--no-serve", "--save", str(out)]) == 0
    check_recording(out)
    rows = _rows(out)
    assert rows[("/world/cams/v0/crop/u1", "draw")] == 8  # --draws default
    assert ("/world/refine", "refine_iter") in rows
    assert main(["scene", "000001", "--no-serve", "--save", str(out)]) == 2  # exists


def test_cli_scene_reads_the_split_it_is_given(tmp_path, capsys):
    """`scene --split NAME` reads that split folder."""
    from episurf_viz.cli import main
    from episurf_viz.run.paths import sample_scenes_path

    src = sample_scenes_path()
    ds = tmp_path / "ds"
    shutil.copytree(src / "models", ds / "models")
    for name in ("camera.json", "dataset_info.json"):
        shutil.copy(src / name, ds / name)
    shutil.copytree(src / "test" / "000001", ds / "val" / "000001")
    out = tmp_path / "out.rrd"
    args = ["scene", "000001", "--dataset", str(ds), "--model", "oracle", "--no-serve"]
    assert main([*args, "--save", str(out)]) == 2  # no default split folder
    assert "split" in capsys.readouterr().err
    fast = ["--preset", "fast", "--draws", "1"]
    assert main([*args, "--split", "val", *fast, "--save", str(out)]) == 0
    check_recording(out)


@pytest.mark.slow
def test_scene_command_records_a_surfemb_checkpoint_run(tmp_path, capsys):
    """`episurf-viz scene 000001 --model FILE.ckpt` with a SurfEmb Lightning checkpoint for
    the dataset's 7 objects (mapped to its ids in sorted order; untrained weights: the run
    must work end to end, not be accurate)."""
    import torch

    from core.models.surfemb import SurfEmbModel
    from episurf_viz.cli import main

    torch.manual_seed(2)
    net = SurfEmbModel(n_objs=7, emb_dim=12, mlp_hidden_features=32, mlp_hidden_layers=1)
    ckpt = tmp_path / "surfemb-tless.ckpt"
    torch.save(net.lightning_dict(), ckpt)
    out = tmp_path / "run.rrd"
    argv = ["scene", "000001", "--no-serve", "--save", str(out), "--model", str(ckpt)]
    assert main([*argv, "--draws", "1"]) == 0
    assert f"model: surfemb ({ckpt})" in capsys.readouterr().out
    rows = _rows(out)
    assert rows[("/world/draw/x", "draw")] == 1
    assert rows[("/plots/hypothesis/score/total", "hypothesis")] > 0
