"""Helpers several test modules share: small estimator problems and random poses, a
chi-squared p-value, torch thread counts, the command line in a subprocess, a copy of a
dataset."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as Fnn
import trimesh
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from core.estimator.problem import Problem
from core.geometry import invert_pose
from episurf_viz.run.paths import sample_scenes_path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = sample_scenes_path()
SCENE = "test/000001"
F64 = torch.float64


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_T_world (4, 4) of an OpenCV camera at ``eye`` looking at ``target``."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    return T


def cli_env(tmp_path: Path, marker: str = "") -> dict[str, str]:
    """The environment of a command run by the tests: its own caches and temporary folder,
    unbuffered output, ``EPISURF_TEST_MARKER`` and this tree first on ``PYTHONPATH``."""
    env = dict(os.environ)
    env.update(
        EPISURF_CACHE=str(tmp_path / "cache"),
        TMPDIR=str(cli_tmpdir(tmp_path)),
        PYTHONUNBUFFERED="1",
        EPISURF_TEST_MARKER=marker,
        PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""),
    )
    return env


def cli_tmpdir(tmp_path: Path) -> Path:
    """The temporary folder (``TMPDIR``) of a command run by the tests."""
    d = tmp_path / "tmp"
    d.mkdir(exist_ok=True)
    return d


def random_poses(n: int, seed: int, deg: float = 40.0, mm: float = 15.0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n, 3)) * np.deg2rad(deg)).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3)) * mm
    return torch.tensor(T)


def small_problem(r: int = 24, N: int = 60, E: int = 4, V: int = 2, seed: int = 0) -> Problem:
    """A tiny random problem: a box of 40 x 30 x 20 mm seen by V cameras at 300 mm."""
    g = torch.Generator().manual_seed(seed)
    mesh = trimesh.creation.box((40.0, 30.0, 20.0))
    pts, faces = trimesh.sample.sample_surface(mesh, N, seed=seed)
    normals = mesh.face_normals[faces]
    K = torch.tensor([[120.0, 0, (r - 1) / 2], [0, 120.0, (r - 1) / 2], [0, 0, 1]], dtype=F64)
    eyes = [np.array([300.0 * math.cos(a), 300.0 * math.sin(a), 120.0]) for a in (0.3, 1.4, 2.2)]
    cam_T_world = torch.tensor(np.stack([look_at(e, np.zeros(3)) for e in eyes[:V]]))
    logits = torch.randn(V, r, r, generator=g) * 3
    queries = torch.randn(V, r * r, E, generator=g)
    keys = torch.randn(N, E, generator=g) * 1.5
    W = torch.randn(3, E, generator=g) * 0.05
    return Problem(
        obj_id=1,
        V=V,
        r=r,
        N=N,
        E=E,
        K=K.expand(V, 3, 3).clone(),
        cam_T_world=cam_T_world,
        world_T_cam=invert_pose(cam_T_world),
        F=torch.zeros(V, V, 3, 3, dtype=F64),
        mask_logits=logits,
        log_mask=Fnn.logsigmoid(logits).reshape(V, -1),
        queries=queries,
        keys=keys,
        points=torch.tensor(pts, dtype=torch.float32),
        normals=torch.tensor(normals, dtype=torch.float32),
        lse=torch.zeros(V, r * r),
        u2_base=torch.zeros(V, r * r),
        diameter=float(np.linalg.norm([40.0, 30.0, 20.0])),
        mesh=mesh,
        keys_at=lambda p: (p @ W.to(p.dtype)).float(),
    )


def chi2_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    """Pearson's chi-square p-value; cells with expected count < 5 are pooled."""
    n = counts.sum()
    exp = probs * n
    small = exp < 5
    obs = np.append(counts[~small], counts[small].sum())
    ex = np.append(exp[~small], exp[small].sum())
    keep = ex > 0
    stat = float(((obs[keep] - ex[keep]) ** 2 / ex[keep]).sum())
    return float(chi2.sf(stat, keep.sum() - 1))


@contextmanager
def threads(n: int) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def copy_dataset(dest: Path) -> Path:
    """The parts of the sample dataset that scene 000001 needs (without the shipped model:
    the copy's default model is then the oracle)."""
    dest.mkdir(parents=True)
    for name in ("camera.json", "dataset_info.json", "test_targets_bop19.json"):
        shutil.copy2(SAMPLE / name, dest / name)
    shutil.copytree(SAMPLE / "models", dest / "models")
    shutil.copytree(SAMPLE / SCENE, dest / SCENE)
    return dest


def run_cli(args: list[str], tmp_path: Path, cwd: Path, timeout: float = 180):
    """Run the CLI in a subprocess; (returncode, stdout, stderr)."""
    p = subprocess.run(
        [sys.executable, "-m", "episurf_viz", *args],
        cwd=cwd,
        env=cli_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return p.returncode, p.stdout, p.stderr


def live_views(sr) -> list:
    """The live views a :class:`episurf_viz.run.live.LiveFeed` hands its sinks after each
    stage of the run ``sr`` (none coalesced; not the first, of the inputs alone):
    ``SceneRun.live`` of each prefix of the finished run's trace that ends with a
    :data:`episurf_viz.run.live.STAGE_ENDS` artifact."""
    from core.trace import MemoryTrace
    from episurf_viz.run.live import STAGE_ENDS
    from episurf_viz.run.scene_run import SceneRun

    out = []
    for i, artifact in enumerate(sr.trace.artifacts):
        if isinstance(artifact, STAGE_ENDS):
            prefix = MemoryTrace(draws_wanted=list(sr.trace.draw_indices))
            prefix.artifacts = sr.trace.artifacts[: i + 1]
            out.append(SceneRun.live(sr.inputs, prefix, sr.command))
    return out
