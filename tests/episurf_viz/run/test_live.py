"""A live run: the feed hands its sinks each stage in order, while the estimate runs, and
watching leaves the estimate as it is, bit for bit."""

from __future__ import annotations

import threading

import numpy as np

from episurf_viz.run.live import LiveFeed, LiveTrace
from episurf_viz.run.request import SceneRequest
from episurf_viz.run.scene_run import estimate_scene, prepare_scene
from episurf_viz.view import ready_stages
from tests.conftest import FAST_TEST_CONFIG


def test_the_feed_shows_each_stage_in_order_and_leaves_the_estimate_as_it_is(scene_run_fast):
    inputs = prepare_scene(SceneRequest(1, model="oracle", config=FAST_TEST_CONFIG, draws=4))
    trace = LiveTrace(draws_wanted=inputs.request.draws)
    seen: list[tuple[tuple[str, ...], int, bool]] = []
    estimating = threading.main_thread()

    def sink(sr) -> None:
        assert threading.current_thread() is not estimating  # never the estimate's thread
        seen.append((ready_stages(sr), len(sr.trace.artifacts), sr.done))

    feed = LiveFeed(inputs, trace, "cmd", [sink])
    sr = estimate_scene(inputs, trace=trace, command="cmd")
    feed.close()
    assert seen and not any(done for _, _, done in seen)
    stages = [s for s, _, _ in seen]
    # each view shows at least what the one before showed, the last one every stage but
    # the two that need the finished run
    assert all(a == b[: len(a)] for a, b in zip(stages, stages[1:], strict=False))
    assert stages[-1] == ("masks", "draws", "triplets", "hypotheses")
    assert sorted(n for _, n, _ in seen) == [n for _, n, _ in seen]
    # watched or not, the same estimate
    np.testing.assert_array_equal(sr.run.result.world_T_obj, scene_run_fast.run.result.world_T_obj)
    assert ready_stages(sr)[-1] == "result"


def test_a_sink_that_fails_is_dropped_and_the_others_go_on(capsys):
    inputs = prepare_scene(SceneRequest(1, model="oracle", config=FAST_TEST_CONFIG, draws=1))
    trace = LiveTrace(draws_wanted=1)
    good: list[int] = []

    def broken(_sr) -> None:
        raise RuntimeError("a viewer bug")

    feed = LiveFeed(inputs, trace, "cmd", [broken, lambda sr: good.append(len(sr.trace.artifacts))])
    sr = estimate_scene(inputs, trace=trace, command="cmd")
    feed.close()
    assert sr.done and len(good) >= 1
    err = capsys.readouterr().err
    assert err.count("a viewer bug") == 1 and "live view:" in err
