"""Point-splat z-buffer renderer for batches of pose hypotheses (torch, no OpenGL).

Each surface sample of the object is projected into the image of every pose hypothesis and
written to the pixel that contains it (pixel = round(projection) = floor(u + 0.5); the centre
of the top-left pixel is (0, 0)). Per pixel the nearest sample wins: the z-buffer is one
``scatter_reduce(..., reduce="amin")`` over packed int64 keys, the bit pattern of the float32
depth (widened to float64) with the sample's index in its low mantissa bits, so the minimum
key carries the index of the visible sample with it. For positive floats the bit pattern is
an integer monotonic in the depth: the order is exact up to float32 rounding (about 6e-5 mm at
1 m; ties go to the lower index). The exact depth of the winner is then
gathered. Off-image samples need no bounds checks: pixel positions are clamped into a padded
image whose border is cropped away.

Optional back-face culling by normals removes samples facing away from the camera (closed
surfaces would otherwise show their back through holes of the front), and an optional splat
radius writes each sample to its (2r+1)^2 pixel neighbourhood to close holes (silhouettes grow
by r pixels). For coarse scoring, render at reduced resolution with
:func:`core.geometry.scale_intrinsics` (SurfEmb scores at 1/3 resolution).

Used for pose scoring (stage 5: which surface sample each low-resolution pixel shows).
Performance (float32, CPU): about 15 passes over each chunk of (poses x samples); on one
thread, chunks of 2^17 elements keep them in cache (``max_chunk_elements``). Two threads on a
CPU shared with other work can be several times slower than one: every op ends at OpenMP's
barrier.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from core.errors import DataError
from core.kernels.blas import matmul

__all__ = ["SplatResult", "splat_visible"]

_SENTINEL = torch.iinfo(torch.int64).max


class SplatResult(NamedTuple):
    """Per pose and pixel, the visible surface sample.

    index: (B, H, W) int64 index into ``pts_obj`` of the visible sample, -1 where none.
    depth: (B, H, W) float camera-frame z of that sample (mm), 0 where none.
    mask: (B, H, W) bool, ``index >= 0``.
    """

    index: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor


def splat_visible(
    pts_obj: torch.Tensor,
    normals_obj: torch.Tensor | None,
    cam_T_obj: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    *,
    radius: int = 0,
    cull_backfaces: bool = True,
    near: float = 1e-3,
    chunk_size: int | None = None,
    max_chunk_elements: int | None = None,
) -> SplatResult:
    """Render which surface sample is visible at each pixel, for B poses.

    Args:
        pts_obj: (N, 3) surface samples in the object frame (mm).
        normals_obj: (N, 3) outward normals in the object frame (any length), or None.
        cam_T_obj: (B, 4, 4) pose hypotheses (object -> camera, OpenCV camera frame).
        K: (3, 3) or (B, 3, 3) intrinsics; the last row must be (0, 0, 1).
        width, height: image size W, H in pixels.
        radius: splat radius in pixels; each sample is also written to the pixels within
            ``radius`` (Chebyshev distance) of its own. 0 = one pixel per sample.
        cull_backfaces: with normals, drop samples whose normal points away from the camera
            (``n . (p - camera centre) > 0``). Ignored when ``normals_obj`` is None.
        near: samples with camera z <= near (mm) are ignored (behind or at the camera).
        chunk_size: poses rendered per chunk; default: as many as keep
            ``chunk * N * (2 radius + 1)^2 <= max_chunk_elements`` (at least 1). Peak memory is
            about 50 bytes per such element plus the outputs. Results do not depend on it.
        max_chunk_elements: see ``chunk_size``; default on CPU 2^17 x threads^2 (at most
            2^21: on one thread the passes over a chunk stay in cache, 1.3x faster than 2^19 at
            70,000 samples; two threads need 2^19 to share the work, 1.5x faster than 2^17),
            2^22 elsewhere.

    Returns:
        :class:`SplatResult` with (B, H, W) tensors on the inputs' device; ``depth`` in the
        dtype of ``pts_obj``.
    """
    K = _checked_intrinsics(pts_obj, normals_obj, cam_T_obj, K, width, height, radius)
    B, N = cam_T_obj.shape[0], pts_obj.shape[0]
    device, dtype = pts_obj.device, pts_obj.dtype
    index_out = torch.full((B, height, width), -1, dtype=torch.int64, device=device)
    depth_out = torch.zeros((B, height, width), dtype=dtype, device=device)
    if B == 0 or N == 0:
        return SplatResult(index_out, depth_out, index_out >= 0)
    cam_T_obj = cam_T_obj.to(dtype)
    normals = normals_obj.to(dtype) if normals_obj is not None and cull_backfaces else None
    sp = _Splat.of(pts_obj, normals, width, height, radius, near)
    if chunk_size is None:
        chunk_size = max(1, _max_chunk_elements(max_chunk_elements, device) // (N * sp.k))
    # pixel = floor(u + 0.5); padded pixel = floor(u + 0.5 + border): fold the shift into K.
    shift = torch.eye(3, dtype=dtype, device=device)
    shift[0, 2] = shift[1, 2] = sp.border + 0.5
    K_pad = shift @ K
    for s in range(0, B, chunk_size):
        T = cam_T_obj[s : s + chunk_size]
        b = T.shape[0]
        flat, z = sp.pixels(T, K_pad[s : s + b])
        index_out[s : s + b], depth_out[s : s + b] = sp.nearest(flat, sp.keys(z), z)
    return SplatResult(index_out, depth_out, index_out >= 0)


def _checked_intrinsics(
    pts_obj: torch.Tensor,
    normals_obj: torch.Tensor | None,
    cam_T_obj: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    radius: int,
) -> torch.Tensor:
    """:func:`splat_visible`'s inputs checked (DataError, one line); returns K as (B, 3, 3)
    in the dtype of ``pts_obj``."""
    if pts_obj.ndim != 2 or pts_obj.shape[-1] != 3:
        raise DataError(f"splat_visible: pts_obj must be (N, 3), got {tuple(pts_obj.shape)}")
    if cam_T_obj.ndim != 3 or cam_T_obj.shape[-2:] != (4, 4):
        raise DataError(f"splat_visible: cam_T_obj must be (B, 4, 4), got {tuple(cam_T_obj.shape)}")
    B = cam_T_obj.shape[0]
    if K.shape == (3, 3):
        K = K.expand(B, 3, 3)
    elif K.shape != (B, 3, 3):
        raise DataError(f"splat_visible: K must be (3, 3) or ({B}, 3, 3), got {tuple(K.shape)}")
    if normals_obj is not None and normals_obj.shape != pts_obj.shape:
        raise DataError(
            f"splat_visible: normals_obj must be {tuple(pts_obj.shape)}, "
            f"got {tuple(normals_obj.shape)}"
        )
    if width <= 0 or height <= 0 or radius < 0:
        raise DataError(f"splat_visible: bad size {width}x{height} or radius {radius}")
    K = K.to(pts_obj.dtype)
    e3 = torch.tensor([0.0, 0.0, 1.0], dtype=pts_obj.dtype, device=pts_obj.device)
    if not bool((K[:, 2, :] == e3).all()):
        raise DataError("splat_visible: the last row of K must be (0, 0, 1)")
    return K


def _max_chunk_elements(given: int | None, device: torch.device) -> int:
    """``given``, or the default: on the CPU small chunks stay in cache on one thread and
    more threads need bigger ones to share (measured, 1,000 poses x 70,000 samples: 2^17
    best on 1 thread, 2^19 on 2); 2^22 elsewhere."""
    if given is not None:
        return given
    if device.type != "cpu":
        return 1 << 22
    threads = torch.get_num_threads()
    return min(1 << 21, (1 << 17) * threads * threads)


@dataclass(frozen=True)
class _Splat:
    """What every chunk of one :func:`splat_visible` call shares.

    Pixels are computed in an image padded by ``border`` pixels on every side: positions are
    clamped into the padding instead of being bounds-checked, so off-image samples (and their
    splat neighbourhoods) land in the padding, which is cropped away at the end.

    Attributes:
        pts_h: (4, N) homogeneous samples, object frame, mm; ``point_ids``: (N,) int64.
        n_t: (3, N) normals for back-face culling and ``n_dot_p``: (N,) ``n . p``; or None.
        idx_bits: bits of a sample index in a z-buffer key.
        width, height, radius, near: as :func:`splat_visible`'s arguments.
        border: padding, pixels; ``Wp``, ``Hp``: padded size; ``k``: pixels a sample writes.
        off: (k,) flat offsets of a splat's pixels in the padded image (None for radius 0).
        parked: the padded pixel that invalid samples are written to (their splat stays in
            the padding).
    """

    pts_h: torch.Tensor
    point_ids: torch.Tensor
    n_t: torch.Tensor | None
    n_dot_p: torch.Tensor | None
    idx_bits: int
    width: int
    height: int
    radius: int
    near: float
    border: int
    Wp: int
    Hp: int
    k: int
    off: torch.Tensor | None
    parked: int

    @staticmethod
    def of(
        pts_obj: torch.Tensor,
        normals: torch.Tensor | None,
        width: int,
        height: int,
        radius: int,
        near: float,
    ) -> _Splat:
        """The constants for samples (N, 3) and, to cull back faces, their normals (N, 3)."""
        device, N = pts_obj.device, pts_obj.shape[0]
        border = 2 * radius + 1
        Wp = width + 2 * border
        off = None
        if radius > 0:
            r = torch.arange(-radius, radius + 1, device=device)
            off = (r[:, None] * Wp + r[None, :]).reshape(-1)
        return _Splat(
            pts_h=torch.cat([pts_obj, torch.ones_like(pts_obj[:, :1])], dim=1).transpose(0, 1),
            point_ids=torch.arange(N, dtype=torch.int64, device=device),
            n_t=None if normals is None else normals.transpose(0, 1),
            n_dot_p=None if normals is None else (normals * pts_obj).sum(-1),
            idx_bits=max(1, (N - 1).bit_length()),
            width=width,
            height=height,
            radius=radius,
            near=near,
            border=border,
            Wp=Wp,
            Hp=height + 2 * border,
            k=(2 * radius + 1) ** 2,
            off=off,
            parked=radius * Wp + radius,
        )

    def pixels(self, T: torch.Tensor, K_pad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat padded pixel (b, N) int64 of every sample under poses T (b, 4, 4) with the
        padded intrinsics (b, 3, 3) (:attr:`parked` for culled samples and those at or
        behind ``near``), and the samples' camera z (b, N)."""
        radius, Wp, Hp = self.radius, self.Wp, self.Hp
        uvw = matmul(K_pad @ T[:, :3, :], self.pts_h)  # (b, 3, N); [:, 2] = cam z
        z = uvw[:, 2]
        p = uvw[:, :2] / z.clamp_min(self.near)[:, None]  # finite everywhere; junk at z <= near
        # clamp, then truncate: trunc(clamp(u, lo, hi)) = clamp(floor(u), lo, hi) for integer
        # lo >= 0 and hi, so no separate floor pass
        p[:, 0].clamp_(radius, Wp - 1 - radius)
        p[:, 1].clamp_(radius, Hp - 1 - radius)
        # (b, 2, N) = floor; int32 (x86 has no vector float -> int64 conversion: 1.9x faster
        # for these two lines, the same indices), widened once for scatter's int64 index
        pi = p.to(torch.int32)
        flat = torch.add(pi[:, 0], pi[:, 1], alpha=Wp).to(torch.int64)  # (b, N)
        del pi
        valid = None
        if self.n_t is not None:
            # front-facing: n . (p - c) <= 0 with c the camera centre in the object frame
            c_obj = -(T[:, :3, :3].transpose(1, 2) @ T[:, :3, 3:])[..., 0]  # (b, 3)
            valid = (c_obj @ self.n_t) >= self.n_dot_p
            valid &= z > self.near
        elif not bool((z.amin() > self.near).item()):  # usually every sample is in front
            valid = z > self.near
        # Invalid samples go to the padded pixel (radius, radius), whose splat stays in the
        # padding; multiplying by the mask is much faster than masked_fill / where on CPU.
        if valid is not None:
            if radius > 0:
                flat = flat.sub_(self.parked).mul_(valid).add_(self.parked)
            else:
                flat = flat.mul_(valid)
        return flat, z

    def keys(self, z: torch.Tensor) -> torch.Tensor:
        """(b, N) int64 z-buffer keys of depths z (b, N): (depth, index) packed so that the
        int64 order is the lexicographic order.

        A positive float's bit pattern is monotonic in its value; float32 depth -> float64 is
        exact and leaves the low 29 mantissa bits zero, so the index fits there (one pass
        fewer than shifting the float32 bits). More than 2^29 samples: float32 bits <<
        ``idx_bits``.
        """
        zf = z.float() if z.dtype != torch.float32 else z
        if self.idx_bits <= 29:
            key = zf.to(torch.float64).view(torch.int64)
            key |= self.point_ids
        else:
            key = zf.contiguous().view(torch.int32).to(torch.int64)
            key <<= self.idx_bits
            key |= self.point_ids
        return key

    def nearest(
        self, flat: torch.Tensor, key: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The z-buffer of one chunk: per pixel (b, H, W) the index of the sample with the
        smallest key (-1 where none) and its depth (0 where none)."""
        b, N = flat.shape
        H, W, border = self.height, self.width, self.border
        if self.radius > 0:
            flat = (flat[..., None] + self.off).view(b, N * self.k)
            key = key[..., None].expand(b, N, self.k).reshape(b, N * self.k)
        buf = torch.full((b, self.Hp * self.Wp), _SENTINEL, dtype=torch.int64, device=key.device)
        buf.scatter_reduce_(1, flat, key, reduce="amin")
        buf = buf.view(b, self.Hp, self.Wp)[:, border : border + H, border : border + W]
        empty = buf == _SENTINEL
        idx = torch.where(empty, -1, buf & ((1 << self.idx_bits) - 1))
        d = torch.gather(z, 1, idx.clamp_min(0).reshape(b, H * W)).view(b, H, W)
        return idx, d.masked_fill_(empty, 0)
