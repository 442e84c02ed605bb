"""Where ``episurf-viz scene 000001 --no-serve --save FILE`` spends its wall time.

``bench`` runs the real command in a fresh process with ``--profile`` and reports
``scene_wall_s`` (the process's start to the recording written) and ``scene_parts_s``, the
command's own split of that time: start-up and imports, input checks, the run's set-up
(dataset, instance, crops, model load), each estimator stage (the last one with the result and
its diagnostics against GT), the printed summary, and the recording (view model, rerun log,
file). With the viewers (``scene 000001`` serving, ``--profile``), ``first_page_s`` is the
command's start to both pages answering (served before the estimate) and ``stage_ready_s``,
per Stage button of the viser page, the process's start to the button showing (the stage's
panel and 3D nodes on the page; the command's ``profile`` line says when).
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from core.errors import DataError


def scene_split(dataset: Path | None, preset: str, threads: int) -> dict[str, Any]:
    """``scene_wall_s`` and ``scene_parts_s`` (seconds, see the module docstring)."""
    with tempfile.TemporaryDirectory(prefix="episurf-viz-bench-") as tmp:
        cmd = [sys.executable, "-m", "episurf_viz", "scene", "000001", "--no-serve", "--profile"]
        cmd += ["--save", str(Path(tmp) / "scene.rrd"), "--preset", preset]
        cmd += ["--threads", str(threads)]
        if dataset is not None:
            cmd += ["--dataset", str(dataset)]
        out = subprocess.run(cmd, capture_output=True, text=True)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("profile: ")]
    if out.returncode != 0 or not lines:
        tail = (out.stderr or out.stdout).strip().splitlines()[-1:] or ["no output"]
        raise DataError(f"bench: 'scene 000001' failed (exit {out.returncode}): {tail[0]}")
    parts = json.loads(lines[-1].removeprefix("profile: "))
    return {"scene_wall_s": parts.pop("wall"), "scene_parts_s": parts}


def _answers(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
            return r.status == 200
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return False


def page_latency(dataset: Path | None, preset: str, threads: int) -> dict[str, Any]:
    """``first_page_s`` and ``stage_ready_s`` (module doc) of one serving ``scene 000001``,
    stopped with SIGINT once the run is shown (or after 600 s)."""
    from episurf_viz.rerun import free_port

    port, rerun_port = free_port(), free_port()
    cmd = [sys.executable, "-m", "episurf_viz", "scene", "000001", "--preset", preset]
    cmd += ["--threads", str(threads), "--port", str(port), "--rerun-port", str(rerun_port)]
    cmd += ["--profile"]
    if dataset is not None:
        cmd += ["--dataset", str(dataset)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    out: dict[str, Any] = {}
    try:
        while "stage_ready_s" not in out and time.perf_counter() - t0 < 600:
            if proc.poll() is not None and lines.empty():
                raise DataError(f"bench: serving 'scene 000001' exited ({proc.returncode})")
            if "first_page_s" not in out and _answers(port) and _answers(rerun_port):
                out["first_page_s"] = time.perf_counter() - t0
            while not lines.empty():
                line = lines.get()
                if line.startswith("profile: "):
                    out["stage_ready_s"] = json.loads(line.removeprefix("profile: "))["shown"]
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
    return out


def format_split(report: dict[str, Any]) -> str:
    """One line: the wall time and its parts (and the pages' latency, when measured)."""
    parts = ", ".join(f"{k} {v:.2f}" for k, v in report["scene_parts_s"].items())
    line = f"scene 000001 end to end {report['scene_wall_s']:.2f} s: {parts}"
    if "first_page_s" in report:
        ready = ", ".join(f"{k} {v:.2f}" for k, v in report.get("stage_ready_s", {}).items())
        line += f"\nserving: both pages after {report['first_page_s']:.2f} s; shown: {ready}"
    return line
