"""Chromium screenshots of the viser debugger, one per stage (a manual regression check).

Run from the repository root (not collected by pytest)::

    python tests/test_viz/viewer_screenshots.py OUT_DIR

It builds the fast test run of sample scene 000001 (oracle), opens the debugger in headless
Chromium (``tests/test_viz/browser.py``), selects each stage in turn and writes
``OUT_DIR/<stage>.png``.
Compare two folders by looking at the pictures side by side.
"""

from __future__ import annotations

import random
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import browser  # noqa: E402
from conftest import FAST_TEST_CONFIG  # noqa: E402

STAGES = ("masks", "draws", "triplets", "hypotheses", "refinement", "result")


def _debugger(sr, port: int):
    try:
        from episurf_viz.viser import ViserDebugger
    except ImportError:  # before the view-model split
        from episurf_viz.viser_app import ViserDebugger
    return ViserDebugger(sr, port=port)


def _select(dbg, stage: str) -> None:
    """Show ``stage``, however the debugger names its stage control."""
    if hasattr(dbg, "select_stage"):
        dbg.select_stage(stage)
    else:
        dbg.gui["stage"].value = stage
    if stage == "hypotheses":
        dbg.gui["hyp_slider"].value = 1
    if stage == "triplets":
        dbg.gui["triplet_slider"].value = 2


def main(out: Path) -> None:
    from episurf_viz.scene_run import run_scene

    out.mkdir(parents=True, exist_ok=True)
    sr = run_scene(1, model="oracle", config=FAST_TEST_CONFIG, draws=4, command="screenshots")
    dbg = _debugger(sr, random.randint(20_000, 60_000))
    try:

        def loaded(page) -> bool:
            if not page.query_selector("canvas"):
                return False
            png = browser.page_png(page, timeout=30)
            return png is not None and not browser.is_blank(png, region=(0, 0, 1200, 1000))

        with browser.open_page(dbg.url, wait_for=loaded, timeout=180, wait_s=3) as page:
            dbg.look("planes")
            for stage in STAGES:
                _select(dbg, stage)
                page.wait_for_timeout(2500)
                (out / f"{stage}.png").write_bytes(page.screenshot(timeout=60_000))
                print(f"wrote {out / stage}.png")
    finally:
        dbg.stop()


if __name__ == "__main__":
    main(Path(sys.argv[1]))
