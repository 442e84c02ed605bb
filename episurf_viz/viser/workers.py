"""viser: the debugger's worker threads (the play toggles, the re-run of the estimator)
and the latency measurement ``bench`` uses.

Browser callbacks run in viser's thread pool; every one takes the debugger's lock, so the
play thread and a re-run's rebuild never interleave with them.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from core.data.groups import linked_instances, scene_groups
from episurf_viz.scene_run import run_scene
from episurf_viz.threads import reapply

if TYPE_CHECKING:
    from episurf_viz.viser.app import ViserDebugger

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


def play_loop(dbg: ViserDebugger) -> None:
    """The play thread: steps the draw / refinement sliders while their toggles are on."""
    while not dbg._stop_event.wait(dbg.play_interval):
        try:
            with dbg._lock:
                if dbg._stopped:
                    return
                for play, slider in (
                    ("draw_play", "draw_slider"),
                    ("refine_play", "refine_slider"),
                ):
                    if play in dbg.gui and dbg.gui[play].value:
                        with dbg.server.atomic():
                            dbg.step_slider(slider, 1)
        except Exception:  # a rebuild may swap handles under us; try again next tick
            continue


def build_rerun_gui(dbg: ViserDebugger) -> None:
    """The Re-run folder: scene, group, instance, seed, mask samples; the button."""
    gui, g, sr = dbg.server.gui, dbg.gui, dbg.sr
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
        g["rerun_button"].on_click(lambda _e: start_rerun(dbg))
        g["rerun_progress"] = gui.add_progress_bar(0.0, visible=False)
        g["rerun_status"] = gui.add_markdown("")


def start_rerun(
    dbg: ViserDebugger, wait: bool = False, **overrides: Any
) -> threading.Thread | None:
    """Re-run the estimator in a worker thread with the Re-run folder's settings
    (``overrides`` of ``run_scene`` arguments win), then rebuild the scene.

    Returns the worker thread (joined first if ``wait``), or None if one is running.
    """
    with dbg._lock:
        if dbg._rerun_thread is not None and dbg._rerun_thread.is_alive():
            return None
        g = dbg.gui
        inst_label = g["rerun_instance"].value
        kwargs: dict[str, Any] = dict(
            scene_id=int(g["rerun_scene"].value),
            group=int(g["rerun_group"].value),
            instance=int(inst_label.split()[1]) if inst_label.startswith("GT ") else None,
            seed=int(g["rerun_seed"].value),
            n_mask_samples=int(g["rerun_masks"].value),
        )
        kwargs.update(overrides)
        dbg._rerun_thread = threading.Thread(
            target=_rerun_worker, args=(dbg, kwargs), name="viser-rerun", daemon=True
        )
        dbg._rerun_thread.start()
        thread = dbg._rerun_thread
    if wait:
        thread.join()
    return thread


def _rerun_worker(dbg: ViserDebugger, kw: dict[str, Any]) -> None:
    g = dbg.gui
    status, bar, button = g["rerun_status"], g["rerun_progress"], g["rerun_button"]
    sr = dbg.sr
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
    with dbg._lock:
        if dbg._stopped:
            return
        dbg.sr = new
        dbg.current = None
        dbg.server.gui.reset()
        dbg.server.scene.reset()
        dbg._build()
        dbg.gui["rerun_status"].content = (
            f"re-ran in {time.perf_counter() - t0:.1f} s (seed {cfg.seed}, "
            f"{cfg.n_mask_samples} mask samples)"
        )


def time_step(dbg: ViserDebugger, n: int = 10) -> dict[str, float]:
    """Mean latency (ms) of stepping the draw slider and of a live probe, ``n`` of each.

    Returns ``{"step_ms", "probe_ms", "step_max_ms", "probe_max_ms", "n"}`` (step values
    are NaN when the run has fewer than 2 draws).
    """
    rng = np.random.default_rng(0)
    steps, probes = [], []
    for _ in range(n):
        if dbg.n_draws >= 2:
            t0 = time.perf_counter()
            dbg.locked(lambda: dbg.step_slider("draw_slider", 1))()
            steps.append(time.perf_counter() - t0)
        v = int(rng.integers(len(dbg.views)))
        prob = dbg.vm.scene.cameras[v].mask_prob
        if prob is not None:
            ys, xs = np.nonzero(prob > 0.5)
        else:
            ys = xs = np.array([], dtype=np.int64)
        if len(xs):
            j = int(rng.integers(len(xs)))
            pix = (int(xs[j]), int(ys[j]))
        else:
            pix = (dbg.res // 2, dbg.res // 2)
        t0 = time.perf_counter()
        dbg.probe(v, pix)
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
