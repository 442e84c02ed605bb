"""viser: the play thread (it steps the panels whose play toggle is on) and the latency
measurement ``bench`` uses."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from episurf_viz.view.scene import CameraView
from episurf_viz.viser.context import Guard


class Player:
    """A daemon thread that calls ``tick()`` under the lock every ``interval`` seconds until
    :meth:`stop`. ``interval`` may be changed while it runs."""

    def __init__(self, guard: Guard, tick: Callable[[], None], interval: float):
        self.guard, self.tick, self.interval = guard, tick, float(interval)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="viser-play", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                with self.guard.block():
                    if self._stop.is_set():
                        return
                    self.tick()
            except Exception:  # a rebuild may swap the panels under us; try again next tick
                continue

    def stop(self) -> None:
        """End the thread (joined unless called from it)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)


def time_step(
    step: Callable[[], None] | None,
    probe: Callable[[int, tuple[int, int]], Any],
    cameras: list[CameraView],
    n: int = 10,
) -> dict[str, float]:
    """Mean latency (ms) of ``step()`` (one draw on, None: no draws to step) and of
    ``probe(view, pix)`` at a random pixel of a random view's mask, ``n`` of each.

    Returns ``{"step_ms", "probe_ms", "step_max_ms", "probe_max_ms", "n"}`` (step values
    are NaN without ``step``).
    """
    rng = np.random.default_rng(0)
    steps, probes = [], []
    for _ in range(n):
        if step is not None:
            t0 = time.perf_counter()
            step()
            steps.append(time.perf_counter() - t0)
        v = int(rng.integers(len(cameras)))
        prob = cameras[v].mask_prob
        ys, xs = np.nonzero(prob > 0.5) if prob is not None else (np.zeros(0), np.zeros(0))
        if len(xs):
            j = int(rng.integers(len(xs)))
            pix = (int(xs[j]), int(ys[j]))
        else:
            pix = (cameras[v].res // 2, cameras[v].res // 2)
        t0 = time.perf_counter()
        probe(v, pix)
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
