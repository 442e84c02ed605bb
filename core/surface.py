"""Evenly spaced surface samples with normals, deterministic and cached on disk.

The paper used about 70,000 samples for T-LESS objects; the default here is
``DEFAULT_N_SURFACE`` (the parameter ``n`` changes it). Samples are drawn by
Poisson-disk-like rejection (``trimesh.sample.sample_surface_even``), topped
up with area-weighted samples when rejection returns fewer than asked, and
cached under ``$EPISURF_CACHE`` (default ``~/.cache/episurf-viz``) keyed by the
mesh's content, ``n`` and the seed.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

DEFAULT_N_SURFACE = 20_000


@dataclass(frozen=True)
class SurfaceSamples:
    """Surface samples of one object.

    Attributes:
        points: (N, 3) float32 object frame, mm.
        normals: (N, 3) float32 unit outward normals, object frame.
    """

    points: np.ndarray
    normals: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def cache_dir() -> Path:
    """The folder for cached derived data (never inside a user's dataset)."""
    return Path(os.environ.get("EPISURF_CACHE", Path.home() / ".cache" / "episurf-viz"))


def _mesh_key(mesh: trimesh.Trimesh) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:24]


def sample_surface(
    mesh: trimesh.Trimesh, n: int = DEFAULT_N_SURFACE, seed: int = 0, cache: bool = True
) -> SurfaceSamples:
    """``n`` evenly spaced surface samples with normals, deterministic for (mesh, n, seed).

    Args:
        mesh: object mesh, mm.
        n: number of samples.
        seed: seed of the sampler.
        cache: read and write the on-disk cache.
    """
    if n < 1:
        raise ValueError(f"the number of surface samples must be positive, got {n}")
    path = cache_dir() / "surface" / f"{_mesh_key(mesh)}_{n}_{seed}.npz"
    if cache and path.is_file():
        with np.load(path) as f:
            return SurfaceSamples(points=f["points"], normals=f["normals"])
    # Rejection sampling keeps points about `radius` apart; ask for more than n so that
    # spacing stays even, then take the first n (the order is random).
    radius = np.sqrt(mesh.area / (n * np.pi)) * 1.0
    pts, faces = trimesh.sample.sample_surface_even(mesh, int(n * 1.1), radius=radius, seed=seed)
    if len(pts) < n:
        extra, extra_faces = trimesh.sample.sample_surface(mesh, n - len(pts), seed=seed + 1)
        pts = np.concatenate([pts, extra])
        faces = np.concatenate([faces, extra_faces])
    pts, faces = pts[:n], faces[:n]
    normals = mesh.face_normals[faces]
    out = SurfaceSamples(points=pts.astype(np.float32), normals=normals.astype(np.float32))
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, points=out.points, normals=out.normals)
        tmp.replace(path)
    return out
