"""The debugger's Re-run: it reuses the run's dataset, model, model outputs and keys, and gives
what a fresh command gives for the same options, bit for bit."""

from __future__ import annotations

import importlib.util
from dataclasses import replace
from pathlib import Path

import pytest

from episurf_viz.run.actions import RerunRequest, scene_actions
from episurf_viz.run.request import SceneRequest
from episurf_viz.run.scene_run import RunCache, run_scene
from tests.conftest import FAST_TEST_CONFIG

_GOLDEN = Path(__file__).parents[2] / "data" / "make_golden.py"


def _digests(sr) -> dict:
    """Every trace array's digest (every other field's exact value), the pose and its score."""
    spec = importlib.util.spec_from_file_location("make_golden", _GOLDEN)
    golden = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(golden)
    out: dict = {}
    for i, artifact in enumerate(sr.trace.artifacts):
        golden.artifact_digests(f"{i:02d}:{type(artifact).__name__}", artifact, out)
    out["world_T_obj"] = golden.exact(sr.run.result.world_T_obj)
    out["score"] = golden.exact(sr.run.result.score)
    return out


@pytest.mark.slow
def test_rerun_reuses_the_model_outputs_and_equals_a_fresh_run():
    cache = RunCache()
    config = replace(FAST_TEST_CONFIG, n_mask_samples=300)
    first = run_scene(SceneRequest(1, config=config, draws=2), cache=cache)
    model = first.model
    calls = []
    infer = model.infer
    model.infer = lambda views, obj_id: calls.append(obj_id) or infer(views, obj_id)
    try:
        actions = scene_actions(first, cache)
        req = RerunRequest(1, first.group.group_id, None, seed=3, n_mask_samples=400)
        again = actions.rerun(req, lambda _stage: None)
    finally:
        del model.infer
    # the same model object, no new forward pass: the crops' outputs came from the cache
    assert again.model is model and calls == []
    assert again.config.seed == 3 and again.config.n_mask_samples == 400
    fresh = run_scene(again.request)  # a new process's view: nothing reused
    assert fresh.model is not model
    assert _digests(again) == _digests(fresh)
    assert _digests(again) != _digests(first)  # another seed: other draws
    # watched stage by stage (the debugger's progressive Re-run): the same run again
    views = []
    watched = actions.rerun(req, lambda _stage: None, views.append)
    assert views and not any(v.done for v in views)
    assert _digests(watched) == _digests(fresh)
