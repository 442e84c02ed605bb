"""Stage 4: uniform triplets of 3D-3D correspondences ranked by signal-to-noise, then Kabsch."""

from __future__ import annotations

import torch

from core.geometry import kabsch


def _sides(p: torch.Tensor) -> torch.Tensor:
    """Side lengths (..., 3) of triangles p (..., 3, 3)."""
    return (p - p.roll(-1, dims=-2)).norm(dim=-1)


def _min_height(p: torch.Tensor, sides: torch.Tensor) -> torch.Tensor:
    """Smallest height (...,) of triangles p (..., 3, 3): 2 * area / longest side."""
    twice_area = torch.linalg.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]).norm(
        dim=-1
    )
    return twice_area / sides.amax(dim=-1).clamp_min(1e-12)


def triplet_snr(x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Signal-to-noise ratio of triplets.

    Noise = L2 norm of the differences of the side lengths of the scene triangle ``x`` and
    the object triangle ``c``; signal = the smallest triangle height over both triangles.

    Args:
        x: (T, 3, 3) world points, mm; c: (T, 3, 3) object points, mm.

    Returns:
        (T,) ratios (0 for degenerate triangles).
    """
    sx, sc = _sides(x), _sides(c)
    noise = (sx - sc).norm(dim=-1)
    signal = torch.minimum(_min_height(x, sx), _min_height(c, sc))
    return signal / noise.clamp_min(1e-6)


def best_triplets(
    x: torch.Tensor,
    c: torch.Tensor,
    n_triplets: int,
    n_best: int,
    generator: torch.Generator,
    chunk: int = 65536,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Draw ``n_triplets`` uniform triplets, keep the ``n_best`` by SNR and solve their poses.

    Args:
        x: (M, 3) world points; c: (M, 3) object points (valid correspondences only).

    Returns:
        idx (T, 3) int64 into the M correspondences, snr (T,), world_T_obj (T, 4, 4) float64,
        best first.
    """
    M = x.shape[0]
    idx = torch.randint(M, (n_triplets, 3), generator=generator).to(x.device)
    snr = torch.cat(
        [triplet_snr(x[i], c[i]) for i in idx.split(chunk)]  # bounded memory
    )
    k = min(n_best, n_triplets)
    snr_top, order = torch.topk(snr, k)
    top = idx[order]
    poses = kabsch(c[top].to(torch.float64), x[top].to(torch.float64))
    return top, snr_top, poses
