"""The viser page of a run being estimated: the crops and the progress line at once, each
stage's panel when that stage ends, the whole debugger when the run is done, the stages done
after an error; in Python and in a real browser."""

from __future__ import annotations

import random
import threading
import time

import pytest

from core.trace import MemoryTrace
from episurf_viz.run.live import STAGE_ENDS, LiveFeed, LiveTrace
from episurf_viz.run.request import SceneRequest
from episurf_viz.run.scene_run import SceneRun, estimate_scene, prepare_scene
from episurf_viz.view import build_view
from episurf_viz.view.summary import result_markdown
from episurf_viz.viser import PANELS
from episurf_viz.viser.app import WAITING_TEXT, ready_panels
from episurf_viz.viser.live import LivePage
from episurf_viz.viser.progress import ProgressPage
from tests import browser
from tests.conftest import FAST_TEST_CONFIG
from tests.helpers import live_views


def _port() -> int:
    return random.randint(20_000, 60_000)


def test_the_page_fills_stage_by_stage_and_keeps_the_chosen_stage(scene_run_fast):
    sr = scene_run_fast
    start = ProgressPage(port=_port())
    try:
        assert start.text.startswith("preparing the run")
        start.show_inputs(sr.inputs)
        assert start.text.startswith("estimating: starting")
        page = LivePage(start)
        # before any stage ends: the cameras with their crops and the GT, no Stage button
        page.show_run(SceneRun.live(sr.inputs, MemoryTrace(), sr.command))
        d = page.debugger
        assert d.controls.stage is None and d.controls.info.content == WAITING_TEXT
        assert len(d.nodes.frustums) == len(sr.crops.views)
        assert d.nodes.gt_mesh is not None and d.nodes.est_mesh is None
        start.stage("sample correspondences")
        assert "sample correspondences" in start.text
        shown = []
        for view in live_views(sr):
            page.show_run(view)
            d = page.debugger
            shown.append(tuple(d.controls.stage.options))
            assert shown[-1] == tuple(ready_panels(build_view(view)))
            assert d.controls.progress.content == start.text  # the line stays on top
            assert d.rerun_panel is None and d.probe_panel is None
        assert shown[:4] == [
            ("Masks",),
            ("Masks", "Draw"),
            ("Masks", "Draw", "Triplet"),
            ("Masks", "Draw", "Triplet", "Hypothesis"),
        ]
        d = page.debugger
        # the newest stage is shown until the user picks one; the pick is kept after
        assert d.panel == "Hypothesis"
        d.select("Draw")
        page.show_run(live_views(sr)[-1])
        assert page.debugger.panel == "Draw" and page.debugger.stage == "draws"
        # the live Hypothesis panel shows what the finished run's shows
        live_text = page.debugger.hypothesis_panel.handles.info.content
        d = page.finish(sr)
        assert tuple(d.controls.stage.options) == tuple(PANELS)
        assert d.panel == "Draw"
        assert d.hypothesis_panel.handles.info.content == live_text
        assert d.result_panel.handles.errors.content == result_markdown(sr)
        assert d.controls.progress.content.startswith("done in")
    finally:
        start.stop()


def test_an_error_keeps_the_stages_done_and_says_where_it_stopped(scene_run_fast):
    start = ProgressPage(port=_port())
    page = LivePage(start)
    try:
        start.show_inputs(scene_run_fast.inputs)
        for view in live_views(scene_run_fast)[:3]:
            page.show_run(view)
        start.stage("score hypotheses")
        start.fail("CUDA out of memory")
        d = page.debugger
        assert tuple(d.controls.stage.options) == ("Masks", "Draw", "Triplet")
        assert "the estimate stopped in score hypotheses: CUDA out of memory" in (
            d.controls.progress.content
        )
        time.sleep(0.7)  # the ticker has stopped: the line stays
        assert "stopped" in d.controls.progress.content
    finally:
        page.stop()


# --------------------------------------------------------------------------- real browser


class _SlowTrace(LiveTrace):
    """A live trace that holds the estimate for a while at its start and, after each stage,
    until the page shows it and a while more (the estimate slowed on purpose, so that a
    browser sees each state of the page); ``shown`` is set by the feed's last sink."""

    pause_s = 3.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.shown = threading.Event()

    def emit(self, artifact) -> None:
        super().emit(artifact)
        if isinstance(artifact, STAGE_ENDS):
            assert self.shown.wait(120), "the page did not show a stage in 120 s"
            self.shown.clear()
        if isinstance(artifact, STAGE_ENDS) or len(self.artifacts) == 1:
            time.sleep(self.pause_s)


@pytest.mark.slow
@pytest.mark.skipif(not browser.have_chromium(), reason="needs /usr/bin/chromium and playwright")
def test_a_browser_sees_the_crops_while_the_estimate_runs_then_each_stage():
    inputs = prepare_scene(SceneRequest(1, model="oracle", config=FAST_TEST_CONFIG, draws=2))
    start = ProgressPage(port=_port())
    start.show_inputs(inputs)
    page = LivePage(start)
    trace = _SlowTrace(draws_wanted=2)
    sinks = [page.show_run, lambda _sr: trace.shown.set()]
    go, done = threading.Event(), threading.Event()

    def estimate() -> None:
        go.wait()
        feed = LiveFeed(inputs, trace, "episurf-viz scene 000001 --model oracle", sinks)
        sr = estimate_scene(inputs, progress=start.stage, trace=trace, command=feed.command)
        feed.close()
        page.finish(sr)
        done.set()

    worker = threading.Thread(target=estimate, daemon=True)
    worker.start()
    states: list[tuple[str, ...]] = []
    try:
        with browser.open_page(page.url, wait_for="img", timeout=120) as tab:
            crops = len(tab.query_selector_all("img"))
            first_text = tab.inner_text("body")
            go.set()
            end = time.monotonic() + 300
            while time.monotonic() < end:
                text = tab.inner_text("body")
                seen = tuple(label for label in PANELS if f"\n{label}\n" in f"\n{text}\n")
                if not states or states[-1] != seen:
                    states.append(seen)
                if done.is_set() and seen == tuple(PANELS):
                    break
                tab.wait_for_timeout(250)
            png = browser.page_png(tab, timeout=60)
    finally:
        go.set()
        worker.join(timeout=300)
        page.stop()
    assert crops >= 4 and "estimating" in first_text, first_text
    assert not any(label in first_text.split() for label in ("Draw", "Triplet", "Hypothesis"))
    # the Stage buttons came one stage at a time, then all of them
    stages = ("Masks", "Draw", "Triplet", "Hypothesis")
    for k in range(1, len(stages) + 1):
        assert stages[:k] in states, states
    assert states[-1] == tuple(PANELS), states
    assert png is not None and not browser.is_blank(png, region=(0, 0, 800, 800))
