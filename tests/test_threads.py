"""Thread choice on a busy machine, and the benchmark's loaded run."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from episurf_viz.threads import busy_cores, choose_threads, cpu_cores


def test_explicit_counts_are_kept():
    assert choose_threads(3)[0] == 3
    assert "as asked" in choose_threads(1)[1]


def test_auto_leaves_the_busy_cores_alone():
    cores = cpu_cores()
    quiet, _ = choose_threads("auto")
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cores)]
    try:
        time.sleep(0.5)
        assert busy_cores() >= cores
        loaded, line = choose_threads("auto")
    finally:
        for b in busy:
            b.kill()
            b.wait()
    assert loaded == 1 <= quiet and f"{cores} busy" in line
    for workers in range(1, cores + 1):  # eval: workers x threads within the cores
        n, _ = choose_threads("auto", workers)
        assert n * workers <= cores or n == 1


@pytest.mark.slow
def test_bench_reports_the_loaded_ratio(tmp_path):
    from episurf_viz.cli import main

    out = tmp_path / "bench.json"
    args = ["bench", "--preset", "fast", "--repeats", "1", "--no-scaling", "--no-viewer"]
    assert main([*args, "--load", "2", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["load"]["processes"] == 2 and "busy" in report["load"]["threads"]
    ratio = report["loaded_total_s"] / report["total_s"]
    assert report["load_ratio"] == pytest.approx(ratio) and ratio > 0.5
