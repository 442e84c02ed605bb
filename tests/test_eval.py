"""`episurf-viz eval` end to end on a sample scene with the oracle model: the table's rows,
resume, the process pool and Ray backends, and a failing set."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from core.results_csv import read_results
from episurf_viz.cli import main
from episurf_viz.evaluate import VARIANTS, variant_paths
from episurf_viz.paths import sample_scenes_path

BASIC = "single-view,multi-view,multi-view-refined"


class KillOnce(threading.Thread):
    """Kills (SIGKILL) the first process whose command line matches, ``after_s`` seconds after
    it is first seen; ``killed`` is its pid (None if none appeared). Reads ``/proc``."""

    def __init__(self, match: Callable[[int, str], bool], after_s: float = 0.5):
        super().__init__(daemon=True)
        self.match, self.after_s = match, after_s
        self.killed: int | None = None
        self.stop = threading.Event()

    @staticmethod
    def processes() -> dict[int, str]:
        out = {}
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                except OSError:
                    pass  # ended meanwhile
        return out

    def run(self) -> None:
        while not self.stop.is_set():
            for pid, cmd in self.processes().items():
                try:
                    matched = self.match(pid, cmd)
                except OSError:
                    continue  # it ended while being looked at
                if matched:
                    time.sleep(self.after_s)
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        continue  # it ended meanwhile: wait for the next one
                    self.killed = pid
                    return
            time.sleep(0.05)


def _parent(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def _rows(partial: Path) -> dict[str, dict]:
    """The finished sets of a partial-results file, by set id."""
    out = {}
    for line in partial.read_text().splitlines():
        r = json.loads(line)["result"]
        out[r["set"]] = r
    return out


@pytest.fixture(scope="module")
def resumed_eval(tmp_path_factory):
    """One set serially, then two with 2 workers (the first resumed): the summary, the
    partial file and the printed text."""
    tmp = tmp_path_factory.mktemp("eval")
    out, summary = tmp / "res.csv", tmp / "summary.json"
    args = ["eval", "--scenes", "1", "--model", "oracle", "--preset", "fast"]
    args += ["--variants", BASIC, "--out", str(out), "--json", str(summary)]
    assert main([*args, "--limit", "1"]) == 0
    partial = out.with_name(out.name + ".partial.jsonl")
    assert len(partial.read_text().splitlines()) == 1
    # a second run with more sets reuses the finished one (resumes) and adds one
    assert main([*args, "--limit", "2", "--workers", "2"]) == 0
    return out, json.loads(summary.read_text()), partial


@pytest.mark.slow
def test_eval_reports_high_ar_and_resumes(resumed_eval, capsys):
    out, s, partial = resumed_eval
    assert len(partial.read_text().splitlines()) == 2
    refined = s["variants"]["multi_view_refined"]
    # measured: AR 1.000 for both multi-view variants, 0.94 single-view on these sets
    assert refined["AR"] > 0.9 and s["variants"]["multi_view"]["AR"] > 0.9
    assert s["variants"]["single_view"]["AR"] > 0.6
    assert list(s["variants"]) == ["single_view", "multi_view", "multi_view_refined"]
    assert refined["n"] == sum(len(r) for r in [read_results(out)])
    assert set(s["per_object"]) and s["worst"][0]["command"].startswith("episurf-viz scene")
    assert s["worst"][0]["command"].endswith("--preset fast")
    assert s["diagnostics_mean"]["c_good"] > 0.5
    # both sets are 4-view ones; the oracle puts every estimate well within 10 %
    assert s["within_10pct_mssd"]["multi_view_refined"] == {"4": [1.0, 2], "all": [1.0, 2]}
    assert s["within_10pct_mssd"]["single_view"]["all"][1] == 8
    assert s["failed"] == []
    # the rows not asked for are neither computed nor written
    assert not variant_paths(out)["single_view_depth"].exists()
    assert "single_view_depth" not in _rows(partial)["000001-0-0"]


@pytest.mark.slow
def test_eval_on_local_ray_equals_the_serial_run(resumed_eval, tmp_path):
    """The same sets as Ray tasks on a local instance with 2 CPUs: the same rows, although
    the worker running the first task is killed (Ray runs the task again)."""
    _, serial, partial = resumed_eval
    out, summary = tmp_path / "res.csv", tmp_path / "summary.json"
    args = ["eval", "--scenes", "1", "--model", "oracle", "--preset", "fast", "--limit", "2"]
    args += ["--variants", "multi-view,multi-view-refined", "--out", str(out)]
    # a Ray worker's process title is ray::<function> while it runs a task
    killer = KillOnce(lambda pid, cmd: cmd.startswith("ray::_ray_work"), after_s=1.0)
    killer.start()
    args += ["--json", str(summary), "--ray", "--workers", "2", "--threads", "1"]
    try:
        assert main(args) == 0
    finally:
        killer.stop.set()
    assert killer.killed is not None
    ray_sets, serial_sets = _rows(out.with_name(out.name + ".partial.jsonl")), _rows(partial)
    assert set(ray_sets) == set(serial_sets) == {"000001-0-0", "000001-0-1"}
    for sid, r in ray_sets.items():
        for v in ("multi_view", "multi_view_refined"):
            a = np.array([row["cam_T_obj"] for row in r[v]])
            b = np.array([row["cam_T_obj"] for row in serial_sets[sid][v]])
            np.testing.assert_allclose(a, b, atol=1e-6)
            for key in ("mssd", "mspd", "vsd"):
                np.testing.assert_allclose(
                    np.array([row[key] for row in r[v]]),
                    np.array([row[key] for row in serial_sets[sid][v]]),
                    atol=1e-6,
                )
    s = json.loads(summary.read_text())
    for v, row in s["variants"].items():
        assert row["AR"] == pytest.approx(serial["variants"][v]["AR"], abs=1e-6)


@pytest.mark.slow
def test_eval_all_rows_of_the_table(tmp_path, capsys):
    """Every row of the paper's Table 1 that this data allows, on one 4-view set."""
    out, summary = tmp_path / "res.csv", tmp_path / "summary.json"
    args = ["eval", "--scenes", "1", "--model", "oracle", "--preset", "fast", "--limit", "1"]
    assert main([*args, "--out", str(out), "--json", str(summary), "--profile"]) == 0
    text = capsys.readouterr().out
    s = json.loads(summary.read_text())
    assert list(s["variants"]) == list(VARIANTS)
    for v, path in variant_paths(out).items():
        assert len(read_results(path)) == 4, v  # one row per view
        assert s["variants"][v]["n"] == 4 and s["variants"][v]["AR"] > 0.8, v
    assert s["variants"]["single_view_depth"]["views"] == 1
    assert s["variants"]["single_view_mv_refined"]["views"] == 4
    r = _rows(out.with_name(out.name + ".partial.jsonl"))["000001-0-0"]
    poses = {v: np.array([row["cam_T_obj"] for row in r[v]]) for v in VARIANTS}
    # depth refinement moves only the translation; the refinements move the poses
    np.testing.assert_allclose(
        poses["single_view_depth"][:, :3, :3], poses["single_view"][:, :3, :3], atol=1e-9
    )
    for a, b in [
        ("single_view", "single_view_depth"),
        ("single_view", "single_view_mv_refined"),
        ("single_view_depth", "single_view_depth_mv_refined"),
    ]:
        assert np.abs(poses[a] - poses[b]).max() > 1e-3, (a, b)
    # multi-view refinement of the single-view estimates: no worse than where it started
    mssd = {
        v: np.mean([row["mssd"][row["is_target"].index(True)] for row in r[v]])
        for v in r
        if v in VARIANTS
    }
    assert mssd["single_view_mv_refined"] <= mssd["single_view"] + 0.005
    assert "+ depth refinement" in text and "err. red." in text
    # the profile: seconds per part, adding up to the set's time
    prof = s["profile_mean_s"]
    assert {"crops", "metrics", "depth refinement", "diagnostics"} <= set(prof)
    assert any(k.startswith("multi_view estimate/") for k in prof)
    assert sum(prof.values()) == pytest.approx(s["mean_time_per_set_s"])
    assert "seconds per set, by part" in text


@pytest.mark.slow
def test_a_failing_set_is_recorded_and_the_run_goes_on(tmp_path, capsys):
    """One instance's mask file is corrupt: its set fails (reason, reproduce command), the
    other sets are evaluated, the exit code says so, and a resume tries it again. A worker
    process killed meanwhile loses nothing (its sets run again, each in a pool of its own)."""
    src = sample_scenes_path()
    ds = tmp_path / "ds"
    ds.mkdir()
    for name in ("camera.json", "dataset_info.json", "test_targets_bop19.json"):
        shutil.copy2(src / name, ds / name)
    shutil.copytree(src / "models", ds / "models")
    shutil.copytree(src / "test" / "000001", ds / "test" / "000001")
    bad = ds / "test/000001/mask_visib/000006_000001.png"  # group 0's first image, GT 1
    assert bad.exists()
    bad.write_bytes(b"not a png")
    out, summary = tmp_path / "res.csv", tmp_path / "summary.json"
    args = ["eval", "--dataset", str(ds), "--model", "oracle", "--preset", "fast"]
    args += ["--limit", "3", "--variants", "multi-view", "--no-diagnostics", "--workers", "2"]
    args += ["--out", str(out), "--json", str(summary)]
    me = os.getpid()
    killer = KillOnce(lambda pid, cmd: "spawn_main" in cmd and _parent(pid) == me, after_s=3.0)
    killer.start()
    try:
        assert main(args) == 1
    finally:
        killer.stop.set()
    assert killer.killed is not None
    text = capsys.readouterr().out
    s = json.loads(summary.read_text())
    assert [f["set"] for f in s["failed"]] == ["000001-0-1"]
    failure = s["failed"][0]
    assert bad.name in failure["reason"]
    assert failure["command"].startswith("episurf-viz scene 000001 --dataset")
    assert "--group 0 --instance 1" in failure["command"]
    assert s["sets"] == 2 and s["variants"]["multi_view"]["n"] == 8
    assert "FAILED sets (1" in text and "exit code 1" in text
    partial = out.with_name(out.name + ".partial.jsonl")
    assert set(_rows(partial)) == {"000001-0-0", "000001-0-2"}
    # repaired, a resume evaluates only the failed set
    shutil.copy2(src / "test/000001/mask_visib" / bad.name, bad)
    Image.open(bad).verify()
    assert main(args) == 0
    assert set(_rows(partial)) == {"000001-0-0", "000001-0-1", "000001-0-2"}
    assert json.loads(summary.read_text())["failed"] == []
