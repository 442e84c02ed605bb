"""The prepared inputs of one estimate: model outputs, cameras and keys as device tensors."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from core.config import EstimatorConfig
from core.data.crops import CropSet
from core.data.surface import SurfaceSamples
from core.geometry import fundamental_from_cameras, invert_pose
from core.kernels.blas import matmul
from core.kernels.numerics import EXP_FLOOR, logsumexp_
from core.kernels.parallel import map_blocks
from core.models.base import ModelOutput


class Normalisers:
    """Full-key normalisers ``lse_u = logsumexp_j(q_u · k_j)`` of query images, per pixel,
    computed where first needed and kept for whichever estimate reads the same image next.

    An eval set estimates each crop several times (in the multi-view estimate and alone,
    single-view): stage 5's score and the single-view sampling read this normaliser over all
    N (70,000) keys at the same low-resolution pixels, which costs as much as the rest of the
    score. An image is found by its content (the same queries bit for bit and the same keys
    values), so a store can be shared freely: a changed model, crop or surface sampling finds
    nothing and computes afresh. Values are those of :func:`logsumexp_subset` over all keys,
    whichever estimate computed them (up to float32 rounding: a pixel computed in another
    block of pixels).

    Args:
        max_images: images kept (the least recently used is dropped first).
    """

    def __init__(self, max_images: int = 16):
        self.max_images = max_images
        self._images: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def image(self, q: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """The normaliser image of queries ``q`` (S, E) against ``keys`` (N, E), found by
        their values or new: an (S,) float32 tensor owned by the store, NaN where not
        computed yet (fill it with :meth:`fill`)."""
        for i, (q_, keys_, lse) in enumerate(self._images):
            same_keys = keys_ is keys or (keys_.shape == keys.shape and torch.equal(keys_, keys))
            if q_.shape == q.shape and torch.equal(q_, q) and same_keys:
                self._images.append(self._images.pop(i))  # most recently used last
                return lse
        lse = torch.full(q.shape[:1], math.nan, device=q.device)
        self._images.append((q.clone(), keys, lse))
        del self._images[: -self.max_images]
        return lse

    def __len__(self) -> int:
        """Images kept."""
        return len(self._images)

    @staticmethod
    def fill(
        lse: torch.Tensor,
        q: torch.Tensor,
        keys: torch.Tensor,
        pixels: torch.Tensor,
        offset: float = 0.0,
    ) -> None:
        """Compute ``lse`` (S,) at ``pixels`` (flat indices) where it is still NaN, from the
        queries ``q`` (S, E) and ``keys``, plus ``offset`` (``log(N / n)`` for a subset of n of
        the N keys)."""
        todo = pixels[torch.isnan(lse[pixels])]
        if len(todo):
            lse[todo] = logsumexp_subset(q[todo], keys, 0, None) + offset


@dataclass
class Problem:
    """Everything the stages read, on one device.

    Attributes:
        obj_id: object id; ``V`` views; ``r`` crop size; ``N`` surface samples; ``E`` emb dim.
        K: (V, 3, 3) float64 crop intrinsics; ``cam_T_world``, ``world_T_cam``: (V, 4, 4) float64.
        F: (V, V, 3, 3) float64 fundamental matrices, ``F[a, b]`` maps pixels of view a to
            lines of view b (zero on the diagonal).
        mask_logits: (V, r, r) float32; ``log_mask``: (V, r*r) log sigmoid(logits).
        queries: (V, r*r, E) float32.
        keys: (N, E) float32; ``points``, ``normals``: (N, 3) float32 object frame, mm.
        lse: (V, r*r) float32 ``logsumexp_j(q·k_j)`` per pixel (estimated from
            ``config.lse_keys`` keys) where the mask probability is at least
            ``config.mask_floor`` (everywhere with no floor); elsewhere ``log N``, the value
            for a zero query.
        u2_base: (V, r*r) float32 ``log sigmoid(mask) - lse``, the c-independent part of
            log p(u2 | u1, c); -inf below the mask floor (never drawn as u2).
        diameter: object diameter, mm (for scale-aware steps).
        mesh: the object's mesh (mm), for refinement's per-pixel surface points.
        keys_at: the model's key function, points (n, 3) object frame mm -> keys (n, E)
            float32 on the device (refinement's keys at those points).
        normalisers: the full-key normalisers of low-resolution query images (stage 5's
            score, the single-view sampling), shared with other estimates of the same crops
            when the caller passes one store (:class:`Normalisers`).
        raster_extent: which epipolar raster samples stage 3 reads
            (``EstimatorConfig.raster_extent``, :func:`core.geometry.rasterize_lines`).
    """

    obj_id: int
    V: int
    r: int
    N: int
    E: int
    K: torch.Tensor
    cam_T_world: torch.Tensor
    world_T_cam: torch.Tensor
    F: torch.Tensor
    mask_logits: torch.Tensor
    log_mask: torch.Tensor
    queries: torch.Tensor
    keys: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    lse: torch.Tensor
    u2_base: torch.Tensor
    diameter: float
    mesh: trimesh.Trimesh | None = None
    keys_at: Callable[[torch.Tensor], torch.Tensor] | None = None
    normalisers: Normalisers = field(default_factory=Normalisers)
    raster_extent: str = "rounded"

    @property
    def device(self) -> torch.device:
        return self.keys.device


def logsumexp_subset(
    q: torch.Tensor,
    keys: torch.Tensor,
    n_keys: int,
    generator: torch.Generator | None,
    chunk_elements: int = 1 << 18,
) -> torch.Tensor:
    """Estimate ``logsumexp_j(q · k_j)`` over all N keys from a random subset of ``n_keys``.

    Args:
        q: (..., E) queries; keys: (N, E).
        n_keys: subset size (``0`` or >= N: exact over all keys).

    Returns:
        (...,) estimates; the subset sum is scaled by N / n_keys.

    Rows are processed in blocks of about ``chunk_elements`` products, in place (the
    default, 1 MB of float32, stays in cache: 2.1x faster than 16 MB blocks for 70,000 keys,
    the same numbers; each row's value does not depend on the block size, though it can,
    rarely, round by the other rows of the call: 11 of 82,323 pixels of a refinement's ``D``
    differed by up to 5.7e-6 when filled with other pixels). With more than
    ``2 * KEY_TILE`` keys, blocks of rows meet the keys one tile at a time
    (:func:`_logsumexp_tiled`): a block of 3 rows against all 70,000 keys re-read 3.4 MB of
    keys from L3 per block. Rows whose products are bounded by :data:`DIRECT_BOUND` are
    summed without the max shift (:func:`_sum_exp`).
    """
    N = keys.shape[0]
    offset = 0.0
    if n_keys and n_keys < N:
        idx = torch.randperm(N, generator=generator, device="cpu")[:n_keys].to(keys.device)
        keys, offset = keys[idx], math.log(N / n_keys)
    flat = q.reshape(-1, q.shape[-1])
    tiled = keys.shape[0] > 2 * KEY_TILE
    rows = max(1, chunk_elements // (KEY_TILE if tiled else keys.shape[0]))
    direct = bounded_rows(flat, keys)  # most rows (every row of the shipped model)
    if bool(direct.all()):
        out = _sum_exp(flat, keys, rows, tiled).log_()
    else:
        out = flat.new_empty(flat.shape[0])
        out[direct] = _sum_exp(flat[direct], keys, rows, tiled).log_()
        rest = flat[~direct]
        if tiled:
            out[~direct] = _logsumexp_tiled(rest, keys, rows)
        else:
            blocks = rest.split(rows)  # on the process's threads (on the CPU)
            cpu = rest.device.type == "cpu"
            done = map_blocks(lambda c: logsumexp_(matmul(c, keys.T), dim=-1), blocks, cpu=cpu)
            out[~direct] = torch.cat(done) if done else rest.new_empty(0)
    return out.reshape(q.shape[:-1]) + offset


DIRECT_BOUND = 60.0
"""Rows whose products with every key are bounded by ``|q| max_j |k_j| <= 60`` are summed as
``sum_j exp(q · k_j)`` without shifting by their max: ``exp`` of numbers in [-60, 60] neither
overflows float32 (nor does a sum over up to e^28 keys) nor reaches the slow path of results
that underflow (:mod:`core.kernels.numerics`), and its relative rounding does not depend on the
shift.
Two passes over the products instead of five (max, subtract, clamp, exp, sum): the same value
to float32 rounding, 2x faster for 4,096 keys and 1.6x for 70,000 (one CPU thread)."""


def max_norm(keys: torch.Tensor) -> torch.Tensor:
    """``max_j |k_j|`` of ``keys`` (N, E), a 0-d tensor (0 without keys)."""
    return keys.norm(dim=-1).max() if len(keys) else keys.new_zeros(())


def bounded_rows(
    q: torch.Tensor, keys: torch.Tensor, scale: float = 1.0, kmax: torch.Tensor | None = None
) -> torch.Tensor:
    """(n,) bool: the rows of ``q`` (n, E) whose logits ``scale * q · k_j`` are bounded by
    :data:`DIRECT_BOUND` for every key of ``keys`` (N, E), as ``|q| max_j |k_j|`` bounds them
    (``kmax``: :func:`max_norm` of the keys, when the caller has it: a pass over the keys
    fewer per block of rows)."""
    kmax = max_norm(keys) if kmax is None else kmax
    return abs(scale) * q.norm(dim=-1) * kmax <= DIRECT_BOUND


def _sum_exp(flat: torch.Tensor, keys: torch.Tensor, rows: int, tiled: bool) -> torch.Tensor:
    """``sum_j exp(q · k_j)`` (n,) float32 of each row of ``flat`` (n, E), in blocks of
    ``rows`` rows and (``tiled``) tiles of :data:`KEY_TILE` keys; the rows must be bounded by
    :data:`DIRECT_BOUND`."""

    def block(c: torch.Tensor) -> torch.Tensor:
        s = None
        for kt in keys.split(KEY_TILE) if tiled else (keys,):
            e = matmul(c, kt.T).exp_().sum(-1)
            s = e if s is None else s.add_(e)
        return s

    out = map_blocks(block, flat.split(rows), cpu=flat.device.type == "cpu")
    return torch.cat(out) if out else flat.new_empty(0)


KEY_TILE = 4096
"""Keys per tile of :func:`_logsumexp_tiled` (196 KB of float32 keys at E = 12: in L2)."""


def _logsumexp_tiled(flat: torch.Tensor, keys: torch.Tensor, rows: int) -> torch.Tensor:
    """``logsumexp_j(q · k_j)`` of each row of ``flat`` (n, E) over ``keys`` (N, E), as a
    running (max, sum) over tiles of :data:`KEY_TILE` keys: per block of ``rows`` rows the
    sum is rescaled by ``exp(old max - new max)`` whenever a tile raises the max. The same
    value as one pass over all keys up to float32 rounding (the sum runs in another order),
    ~1.6x faster for 70,000 keys on one CPU thread. Returns (n,) float32.
    """

    def block(c: torch.Tensor) -> torch.Tensor:
        m = s = None
        for kt in keys.split(KEY_TILE):
            x = matmul(c, kt.T)  # (r, tile)
            mt = x.amax(-1)
            m_new = mt if m is None else torch.maximum(m, mt)
            e = x.sub_(m_new[:, None]).clamp_min_(EXP_FLOOR).exp_().sum(-1)
            s = e if s is None else s * (m - m_new).exp_() + e
            m = m_new
        return m + s.log()

    # blocks on the process's threads (on the CPU)
    return torch.cat(map_blocks(block, flat.split(rows), cpu=flat.device.type == "cpu"))


def prepare_problem(
    crops: CropSet,
    out: ModelOutput,
    keys: torch.Tensor,
    surface: SurfaceSamples,
    diameter: float,
    config: EstimatorConfig,
    generator: torch.Generator,
    device: torch.device | str = "cpu",
    mesh: trimesh.Trimesh | None = None,
    keys_at: Callable[[torch.Tensor], torch.Tensor] | None = None,
    u2_tables: bool = True,
    normalisers: Normalisers | None = None,
) -> Problem:
    """Move model outputs and cameras to ``device`` and cache per-pixel terms.

    ``mesh`` and ``keys_at`` (see :class:`Problem`) are needed by refinement only;
    ``normalisers``: a store shared with other estimates (default: the problem's own).
    ``u2_tables=False`` skips stage 3's u2 normaliser (no pixel may be drawn as u2): for a
    problem that is only refined.
    """
    dev = torch.device(device)
    V, r = out.mask_logits.shape[0], out.mask_logits.shape[-1]
    f64 = dict(dtype=torch.float64, device=dev)
    K = torch.tensor(np.stack([v.K_crop for v in crops.views]), **f64)
    cam_T_world = torch.tensor(np.stack([v.cam_T_world for v in crops.views]), **f64)
    F = fundamental_from_cameras(K[:, None], cam_T_world[:, None], K[None], cam_T_world[None])
    same = torch.eye(V, dtype=torch.bool, device=dev)[..., None, None]
    F = torch.where(same, torch.zeros_like(F), F)
    logits = out.mask_logits.to(dev, torch.float32)
    queries = out.queries.to(dev, torch.float32).reshape(V, r * r, -1)
    keys = keys.to(dev, torch.float32)
    log_mask = torch.nn.functional.logsigmoid(logits).reshape(V, r * r)
    # pixels that may be drawn as u2 (stage 3); none without u2_tables (refinement only)
    floor = math.log(config.mask_floor) if config.mask_floor > 0 else -math.inf
    use = log_mask >= floor  # no floor (0, the reference): every pixel
    if not u2_tables:
        use = torch.zeros_like(use)
    lse = torch.full((V, r * r), math.log(keys.shape[0]), device=dev)
    lse[use] = logsumexp_subset(queries[use], keys, config.lse_keys, generator)
    u2_base = torch.where(use, log_mask - lse, -math.inf)
    return Problem(
        obj_id=crops.obj_id,
        V=V,
        r=r,
        N=keys.shape[0],
        E=keys.shape[1],
        K=K,
        cam_T_world=cam_T_world,
        world_T_cam=invert_pose(cam_T_world),
        F=F,
        mask_logits=logits,
        log_mask=log_mask,
        queries=queries,
        keys=keys,
        points=torch.as_tensor(surface.points, device=dev),
        normals=torch.as_tensor(surface.normals, device=dev),
        lse=lse,
        u2_base=u2_base,
        diameter=diameter,
        mesh=mesh,
        keys_at=keys_at,
        normalisers=Normalisers() if normalisers is None else normalisers,
        raster_extent=config.raster_extent,
    )
