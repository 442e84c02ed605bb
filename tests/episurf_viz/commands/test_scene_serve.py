"""`episurf-viz scene` in serving mode: both pages up before the estimate, the recording streamed
to the rerun viewer as it is written (a client gets what the saved file holds, which is what
``--no-serve --save`` writes), and a clean stop on Ctrl+C / SIGTERM."""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import warnings

import pytest

from episurf_viz.rerun import check_recording, rerun_binary
from tests.episurf_viz.rerun.test_rerun import _canonical

#: what differs between two runs of one command: the wall-clock timings (a property and
#: the summary's lines and table rows)
_TIMINGS = re.compile(r"^(- )?timings: .*$|^\| [a-z_0-9]+ \| [0-9.]+ \|$|^\| \*\*total.*$", re.M)


def _without_timings(rows: list[tuple]) -> list[tuple]:
    return [r for r in rows if r[0] not in ("/__properties/timings", "/info/summary")]


def _summary(path) -> str:
    from tests.episurf_viz.rerun.test_rerun import _static

    return _TIMINGS.sub("", _static(path, "/info/summary", "TextDocument:text")[0])


def _streamed(viewer_url: str, dest) -> list[tuple]:
    """What a client of the rerun viewer's gRPC proxy receives (``rerun download``, cut
    after 6 s: a live stream has no end), decoded as :func:`_canonical`."""
    grpc = urllib.parse.parse_qs(urllib.parse.urlparse(viewer_url).query)["url"][0]
    dest.mkdir()
    cmd = ["timeout", "6", str(rerun_binary()), "download", grpc, "-o", str(dest)]
    subprocess.run(cmd, capture_output=True, env={**os.environ, "RUST_LOG": "off"})
    (got,) = list(dest.glob("*.rrd"))
    with warnings.catch_warnings():  # a cut stream has no footer: read whole, as rerun says
        warnings.simplefilter("ignore")
        return _canonical(got)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _status(url: str) -> int | None:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return None


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_scene_serves_both_viewers_and_stops_cleanly(tmp_path, sig):
    rrd = tmp_path / "scene.rrd"
    port, rerun_port = _free_port(), _free_port()
    cmd = [
        sys.executable,
        "-m",
        "episurf_viz",
        "scene",
        "000001",
        "--draws",
        "2",
        "--port",
        str(port),
        "--rerun-port",
        str(rerun_port),
        "--save",
        str(rrd),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    urls, out, early = {}, [], None
    deadline = time.time() + 600
    try:
        while "press Ctrl+C" not in "".join(out):
            assert time.time() < deadline and proc.poll() is None, "".join(out)
            try:
                line = lines.get(timeout=1)
            except queue.Empty:
                continue
            out.append(line)
            for name in ("viser debugger:", "rerun web viewer:"):
                if line.startswith(name):
                    urls[name] = line.split(name, 1)[1].strip()
            if line.startswith("rerun web viewer:") and "recording:" not in "".join(out):
                # served before the estimate: both pages answer while the stages run
                early = (
                    _status(urls["viser debugger:"]),
                    _status(f"http://127.0.0.1:{rerun_port}/"),
                    "recording:" in "".join(out),
                )
        assert early == (200, 200, False), "".join(out)
        assert urls["viser debugger:"] == f"http://127.0.0.1:{port}"
        assert _status(urls["viser debugger:"]) == 200
        assert _status(f"http://127.0.0.1:{rerun_port}/") == 200
        if sig == signal.SIGINT:  # once: what a late client of the live stream gets
            streamed = _streamed(urls["rerun web viewer:"], tmp_path / "client")
        proc.send_signal(sig)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    # every server is gone, the recording is complete
    assert _status(f"http://127.0.0.1:{rerun_port}/") is None
    assert _status(f"http://127.0.0.1:{port}/") is None
    leftover = subprocess.run(["pgrep", "-f", str(rrd)], capture_output=True, text=True)
    assert leftover.stdout.strip() == "", "a viewer process outlived the command"
    check_recording(rrd)
    if sig != signal.SIGINT:
        return
    saved = _canonical(rrd)
    assert streamed == saved
    # the same command without serving writes the same recording (but its wall times)
    plain = tmp_path / "plain.rrd"
    i = cmd.index("--port")
    no_serve = [*cmd[:i], "--no-serve", "--save", str(plain)]
    subprocess.run(no_serve, check=True, capture_output=True, timeout=600)
    assert _without_timings(_canonical(plain)) == _without_timings(saved)
    assert _summary(plain) == _summary(rrd)


@pytest.mark.slow
def test_bench_times_the_pages_of_a_serving_scene():
    """``bench``'s ``first_page_s`` (both pages, served before the estimate) comes before
    each stage's ``stage_ready_s``, which come in the order of the stages, of a real
    command."""
    from episurf_viz.commands.bench_scene import page_latency
    from episurf_viz.viser import PANELS

    got = page_latency(None, "fast", 2)
    ready = got["stage_ready_s"]
    assert set(ready) == set(PANELS), got
    times = [ready[k] for k in ("Masks", "Draw", "Triplet", "Hypothesis", "Result")]
    assert 0 < got["first_page_s"] < times[0] and times == sorted(times) and times[-1] < 600, got
