"""Evenly spaced surface samples with normals, deterministic and cached on disk.

The paper used about 70,000 samples for T-LESS objects; the default here is
``DEFAULT_N_SURFACE`` (the parameter ``n`` changes it). Samples are drawn by
Poisson-disk-like rejection (``trimesh.sample.sample_surface_even``), topped
up with area-weighted samples when rejection returns fewer than asked, and
cached under ``$EPISURF_CACHE`` (default ``~/.cache/episurf-viz``) keyed by the
mesh's content, ``n`` and the seed.

The cache heals itself: an entry that cannot be read or holds the wrong arrays (a truncated
write, a damaged disk) is rebuilt, and a cache folder that cannot be written is skipped (the
samples are then computed every time); each says so once through the ``core.data.surface``
logger (the CLI shows it as a one-line notice). Entries are written to a temporary file and
renamed, so a reader never sees half of one.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh

DEFAULT_N_SURFACE = 70_000

_log = logging.getLogger(__name__)
_unwritable_noticed: set[Path] = set()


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
        cached = _read_cached(path, n)
        if cached is not None:
            return cached
    import trimesh.sample  # here, not at import: the config (its default n) is read without it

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
        _write_cached(path, out)
    return out


def _read_cached(path: Path, n: int) -> SurfaceSamples | None:
    """A cache entry, or None (with a notice) if it is unreadable or holds the wrong arrays."""
    try:
        with np.load(path) as f:
            points, normals = np.asarray(f["points"]), np.asarray(f["normals"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        _log.warning(f"surface-sample cache {path} is unreadable ({type(e).__name__}); rebuilt")
        return None
    ok = (
        points.shape == (n, 3)
        and normals.shape == (n, 3)
        and points.dtype == np.float32
        and normals.dtype == np.float32
        and np.isfinite(points).all()
        and np.isfinite(normals).all()
    )
    if not ok:
        _log.warning(f"surface-sample cache {path} holds the wrong arrays; rebuilt")
        return None
    return SurfaceSamples(points=points, normals=normals)


def _write_cached(path: Path, samples: SurfaceSamples) -> None:
    """Write a cache entry atomically (temporary file, then rename); an unwritable cache
    folder is skipped with one notice per folder."""
    tmp: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent)
        tmp = Path(name)
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o644)  # as a plain write would leave it (mkstemp: 0600)
            np.savez(f, points=samples.points, normals=samples.normals)
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        if path.parent not in _unwritable_noticed:
            _unwritable_noticed.add(path.parent)
            _log.warning(
                f"cannot write the surface-sample cache in {path.parent} ({e.strerror or e}); "
                "running without it (set EPISURF_CACHE to a writable folder)"
            )
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
