"""The view model against core: validity, p(u2) normalisation, rankings, the error scale.

Both viewers render the view model (their own tests check that they show its values); these
tests check that the view model says what core computed."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from core.trace import Correspondences, Hypotheses, MaskSamples, Refinement, Triplets
from episurf_viz.view import build_view, style
from episurf_viz.view.draws import normalised_u2


@pytest.fixture(scope="module")
def vm(scene_run_fast):
    return build_view(scene_run_fast)


def test_draw_validity_is_cores(vm, scene_run_fast):
    """A draw's valid (u2, x) are the estimator's: the same as its rows of the
    correspondences core triangulated in the run (DrawBatch.valid), not re-derived."""
    cfg = scene_run_fast.config
    C, K = cfg.n_c_per_u1, cfg.n_u2_per_c
    corr = scene_run_fast.trace.one(Correspondences)
    valid = corr.valid.reshape(-1, C, K)
    x = corr.x.reshape(-1, C, K, 3)
    for k in (*range(4), 17, cfg.n_mask_samples - 1):  # traced and recomputed draws
        dv = vm.draw(k)
        assert dv.index == k
        np.testing.assert_array_equal(dv.valid, valid[k])
        np.testing.assert_array_equal(dv.draw.valid, valid[k])
        np.testing.assert_allclose(dv.x[dv.valid], x[k][valid[k]], atol=1e-3)


def test_p_u2_sums_to_one_over_the_lines(vm):
    """p(u2|u1,c) is normalised over all lines of the draw for each c; so is the mean."""
    for dv in vm.traced_views():
        p = np.concatenate([ln.p_u2 for ln in dv.lines], axis=1)
        logp = np.concatenate([ln.log_p_u2 for ln in dv.draw.lines], axis=1)
        finite = np.isfinite(logp).any(axis=1)
        assert finite.any()
        np.testing.assert_allclose(p[finite].sum(axis=1), 1.0, atol=1e-9)
        assert (p[~finite] == 0).all()
        mix = np.concatenate([ln.p_u2_mix for ln in dv.lines])
        np.testing.assert_allclose(mix.sum(), finite.mean(), atol=1e-9)
        # the softmax by its definition: ratios of probabilities are ratios of exp(log p)
        row = int(np.flatnonzero(finite)[0])
        a, b = np.argsort(logp[row])[-2:]
        np.testing.assert_allclose(p[row, a] / p[row, b], np.exp(logp[row, a] - logp[row, b]))


def test_normalised_u2_edge_cases():
    out = normalised_u2(np.array([[0.0, np.log(3.0)], [-np.inf, -np.inf]]))
    np.testing.assert_allclose(out, [[0.25, 0.75], [0.0, 0.0]])


def test_rankings_are_cores(vm, scene_run_fast):
    tr = scene_run_fast.trace
    hyp = tr.one(Hypotheses)
    hv = vm.hypotheses
    assert hv.order[0] == hyp.best and hv.best == hyp.best
    np.testing.assert_array_equal(np.sort(hv.order), np.arange(len(hyp.total)))
    np.testing.assert_allclose(hv.total, hyp.total[hv.order])
    assert (np.diff(hv.total) <= 0).all()
    np.testing.assert_allclose(hv.per_view_mask, hyp.per_view_mask[hv.order])
    np.testing.assert_allclose(hv.poses[0], hyp.poses[hyp.best])
    # triplets stay in core's order (best SNR first), each with its own correspondences
    tp, corr = tr.one(Triplets), tr.one(Correspondences)
    tv = vm.triplets
    assert tv.n == len(tp.snr)
    np.testing.assert_allclose(tv.snr, tp.snr)
    t = tv.at(3)
    np.testing.assert_allclose(t.x, corr.x[tp.idx[3]], atol=1e-4)
    np.testing.assert_allclose(
        t.c_pose, corr.c[tp.idx[3]] @ tp.poses[3][:3, :3].T + tp.poses[3][:3, 3]
    )
    ref = tr.one(Refinement)
    np.testing.assert_allclose(vm.refinement.objective, ref.objective)
    assert vm.refinement.n == len(ref.poses)


def test_scene_counts_are_cores(vm, scene_run_fast):
    tr = scene_run_fast.trace
    ms = tr.one(MaskSamples)
    assert vm.scene.n_u1 == len(ms.view)
    assert [len(c.u1_pix) for c in vm.scene.cameras] == list(np.bincount(ms.view, minlength=4))
    corr = tr.one(Correspondences)
    assert len(vm.scene.cloud) == int(corr.valid.sum())
    assert f"{len(ms.view)} u1s" in vm.scene.masks_text()


def test_one_error_scale():
    """Green at 0, yellow at 5 % of the diameter, red from 10 %; grey without GT."""
    d = 120.0
    cols = style.err_colors(np.array([0.0, 0.05 * d, 0.10 * d, 0.5 * d, np.nan]), d)
    assert [tuple(c) for c in cols] == [
        (0, 200, 60),
        (255, 220, 0),
        (230, 20, 20),
        (230, 20, 20),
        style.UNKNOWN_COLOR,
    ]
    assert style.err_colors(None, d, 2).tolist() == [list(style.UNKNOWN_COLOR)] * 2


def test_heat_levels():
    t = style.heat_levels(np.array([1.0, 0.1, 1e-3, 1e-5, 0.0]))
    np.testing.assert_allclose(t, [1.0, 2 / 3, 0.0, 0.0, 0.0])
    assert tuple(style.heat_colors(np.array([1.0]))[0]) == (255, 230, 40)
    assert tuple(style.heat_colors(np.array([0.0]))[0]) == (30, 20, 70)


def test_view_model_imports_no_viewer():
    """The view model is numpy only: no module of it imports rerun or viser."""
    for path in (Path(__file__).parents[2] / "episurf_viz" / "view").glob("*.py"):
        tree = ast.parse(path.read_text())
        names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        names += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
        assert not [m for m in names if m.split(".")[0] in ("rerun", "viser")], path
        assert not [m for m in names if m.startswith(("episurf_viz.rerun", "episurf_viz.viser"))]
