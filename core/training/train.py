"""Training a correspondence model on on-the-fly synthetic renders (SurfEmb loss).

Data (:class:`TrainingRenderer`): every sample is one SurfEmb-style crop of one
object, rendered directly at the network resolution ``res`` (colour rendered at
``supersample x res`` and area-downsampled, as real crops are resampled images):

- a small scene like :mod:`core.synth.scenes` makes: 4-6 of the dataset's
  objects resting on a procedural table in a plain room (wood / laminate /
  felt textures), a key spot light from above (optionally casting shadows), a
  fill light and ambient light, all varied per sample; in a share
  ``p_free`` of the samples the target object floats at a uniformly random
  orientation above the table instead of resting;
- a camera on a hemisphere around the target (elevation ``elevation_deg``,
  distance ``distance_mm``, random roll, Primesense-like intrinsics) and the
  crop square of :func:`core.data.crops.crop_box` (``pad`` 1.2, jittered in size and
  centre), rendered with the crop's intrinsics ``K_crop``;
- random occluders (a primitive shape of random colour between the camera and
  the target, probability ``p_occluder``) besides the neighbouring objects;
- targets like EpiSurfEmb's amodal model: the mask target is the object's
  *full* mask and the coordinate target at each pixel is the object's own
  first surface point, both from rendering the object alone (its exact
  single-sample depth, back-projected through the pixel centre into the object
  frame);
- appearance augmentation: mild blur, sensor noise, brightness / contrast /
  colour-balance jitter.

Every random draw of sample ``i`` of a stream comes from
``numpy.random.default_rng([seed, stream, i])``: training uses stream 0 (sample
``step * batch_size + j``), validation stream 1 with its own seed, so held-out
renders never coincide with training renders.

Loss (:func:`surfemb_loss`), as SurfEmb: for up to ``n_pixels`` mask pixels per
crop, InfoNCE of the query against the key of the pixel's true surface point
versus ``n_negatives`` keys of random surface samples of the same object
(shared by the crops of one object in a batch; with ``ring_negatives``, not SurfEmb,
also the pixel's own surface point turned about a nearly symmetric part's axis: negatives
that differ from the positive by the rotation about the axis alone), plus the binary
cross-entropy of the mask logits against the amodal mask; keys get Gaussian noise (``key_noise``)
while training. Models with auxiliary output channels (the compact model's
``aux_coords``) also regress each mask pixel's symmetry-canonical object
coordinates (:class:`core.models.oracle.SymmetryCanonicalizer`, normalised by
the bounding sphere; smooth L1, weight ``aux_weight``): a dense geometric signal
that gets InfoNCE off its initial plateau several times sooner on a CPU budget.
The query network and the key models have their own learning rates (``lr``,
``lr_keys``).

Loop (:func:`train`): Adam with a short warm-up and cosine decay, resumable
checkpoints every ``save_every`` steps (model, optimiser, step, history; all
tensors and plain types, loadable with ``weights_only=True``), and a validation
figure (mean log-likelihood of the true correspondence over held-out renders)
every ``val_every`` steps, stored in the checkpoint. Progress goes to an
optional callback; nothing is printed here.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from core.data.bop import BopDataset
from core.errors import DataError
from core.geometry import axis_angle_to_matrix
from core.training.config import TrainConfig

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

# --------------------------------------------------------------------------- data


@dataclass
class Sample:
    """One training crop.

    Attributes:
        rgb: (r, r, 3) uint8.
        mask: (r, r) bool amodal mask of the target.
        coords: (r, r, 3) float32 target's own surface point per pixel, object frame, mm
            (0 outside ``mask``).
        obj_index: index of the target in the dataset's sorted object ids.
    """

    rgb: np.ndarray
    mask: np.ndarray
    coords: np.ndarray
    obj_index: int


@dataclass
class Batch:
    """A batch of B crops as tensors: rgb (B, 3, r, r) float in [0, 1], mask (B, r, r) bool,
    coords (B, r, r, 3) float32 mm, obj_index (B,) int64."""

    rgb: torch.Tensor
    mask: torch.Tensor
    coords: torch.Tensor
    obj_index: torch.Tensor

    @staticmethod
    def collate(samples: list[Sample]) -> Batch:
        rgb = torch.from_numpy(np.stack([s.rgb for s in samples])).permute(0, 3, 1, 2)
        return Batch(
            rgb=rgb.float() / 255.0,
            mask=torch.from_numpy(np.stack([s.mask for s in samples])),
            coords=torch.from_numpy(np.stack([s.coords for s in samples])),
            obj_index=torch.tensor([s.obj_index for s in samples], dtype=torch.int64),
        )


def target_probabilities(
    obj_ids: list[int], weights: tuple[tuple[int, float], ...]
) -> np.ndarray | None:
    """(n,) chances of each object (index order of ``obj_ids``) being a training render's
    target under ``TrainConfig.object_weights`` (unlisted objects weigh 1); None when no
    weights are given (the target is then drawn by ``rng.integers(n)``; ``rng.choice`` with
    equal chances would draw other targets)."""
    if not weights:
        return None
    w = np.ones(len(obj_ids))
    for entry in weights:
        if len(entry) != 2:
            raise DataError(f"object_weights: expected (obj_id, weight) pairs, got {entry!r}")
        o, v = entry
        if o not in obj_ids:
            raise DataError(f"object_weights: object {o} is not in the dataset ({obj_ids})")
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise DataError(f"object_weights: the weight of object {o} must be > 0, got {v!r}")
        w[obj_ids.index(o)] = float(v)
    return w / w.sum()


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random (3, 3) rotation (from a random unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _object_coords(depth: np.ndarray, K: np.ndarray, cam_T_obj: np.ndarray) -> np.ndarray:
    """(r, r, 3) float32: each pixel with depth > 0 back-projected through its centre to the
    object's surface point, object frame, mm (0 elsewhere); ``depth`` (r, r) mm, K (3, 3)."""
    ys, xs = np.nonzero(depth > 0)
    d = depth[ys, xs].astype(np.float64)
    pix = np.stack([xs, ys, np.ones_like(xs)], axis=1).astype(np.float64)
    x_cam = (pix @ np.linalg.inv(K).T) * d[:, None]
    obj_T_cam = np.linalg.inv(cam_T_obj)
    x_obj = x_cam @ obj_T_cam[:3, :3].T + obj_T_cam[:3, 3]
    coords = np.zeros((*depth.shape, 3), np.float32)
    coords[ys, xs] = x_obj
    return coords


def _primitives():
    """A few occluder shapes (trimesh, mm, unit-ish size ~1)."""
    import trimesh

    return [
        trimesh.creation.box((1.0, 1.0, 1.0)),
        trimesh.creation.box((1.6, 0.5, 0.8)),
        trimesh.creation.cylinder(radius=0.5, height=1.2, sections=24),
        trimesh.creation.icosphere(subdivisions=2, radius=0.6),
        trimesh.creation.capsule(height=1.0, radius=0.3, count=(12, 12)),
    ]


@contextmanager
def _shadow_map_size(size: int):
    """Temporarily set pyrender's shadow-map size (its 2048 default costs more than the
    small crops rendered here need)."""
    import pyrender.light
    import pyrender.renderer

    old = pyrender.light.SHADOW_TEX_SZ, pyrender.renderer.SHADOW_TEX_SZ
    pyrender.light.SHADOW_TEX_SZ = pyrender.renderer.SHADOW_TEX_SZ = int(size)
    try:
        yield
    finally:
        pyrender.light.SHADOW_TEX_SZ, pyrender.renderer.SHADOW_TEX_SZ = old


class TrainingRenderer:
    """Renders training crops of a dataset's objects (see the module docstring).

    Args:
        dataset: the dataset (objects and meshes, mm).
        config: training parameters (``res`` and the data fields).
        n_environments: procedural table/room environments built once and reused.
        n_materials: grey plastic material variants per object.
        seed: seed of the environments and materials (not of the samples).
        shadow_map: shadow-map size (pixels) of the key light.
    """

    def __init__(
        self,
        dataset: BopDataset,
        config: TrainConfig,
        n_environments: int = 6,
        n_materials: int = 4,
        seed: int = 0,
        shadow_map: int = 1024,
    ):
        from core.data.surface import sample_surface
        from core.synth.parts import Part
        from core.synth.render_gl import GLRenderer, default_material, to_pyrender_mesh
        from core.synth.scenes import environment, part_infos

        self.cfg = config
        self.shadow_map = shadow_map
        self.obj_ids = list(dataset.obj_ids)
        if not self.obj_ids:
            raise DataError(f"{dataset.models_path}: the dataset has no objects")
        self.meshes = [dataset.mesh(o) for o in self.obj_ids]
        self.diameters = [dataset.object(o).diameter for o in self.obj_ids]
        self.target_p = target_probabilities(self.obj_ids, config.object_weights)
        self.surface = [
            torch.from_numpy(sample_surface(m, config.n_surface).points) for m in self.meshes
        ]
        parts = [Part(o, f"obj_{o}", m) for o, m in zip(self.obj_ids, self.meshes, strict=True)]
        self.infos = part_infos(parts)
        self.hulls = [np.asarray(m.convex_hull.vertices) for m in self.meshes]
        rng = np.random.default_rng([seed, 99])
        self.materials = []  # per object: list of pyrender meshes
        for m in self.meshes:
            variants = []
            for k in range(n_materials):
                grey = 0.42 + 0.34 * (k + rng.uniform(0.0, 1.0)) / n_materials
                tint = rng.normal(0.0, 0.02, size=3)
                mat = default_material(np.clip(grey + tint, 0, 1), rng.uniform(0.35, 0.75))
                variants.append(to_pyrender_mesh(m, mat))
            self.materials.append(variants)
        self.environments = [environment(rng)[:2] for _ in range(n_environments)]
        self.occluders = []
        for shape in _primitives():
            for _ in range(3):
                col = rng.uniform(0.05, 0.95, size=3)
                mat = default_material(col, rng.uniform(0.3, 0.9))
                self.occluders.append((shape, to_pyrender_mesh(shape, mat, crease_deg=40.0)))
        r = config.res
        self.big = GLRenderer(r * config.supersample, r * config.supersample, znear=10.0)
        self.small = GLRenderer(r, r, znear=10.0)
        # the target alone, for its depth: plain meshes (material irrelevant)
        self.plain = [to_pyrender_mesh(m) for m in self.meshes]

    def close(self) -> None:
        self.big.close()
        self.small.close()

    # ---------------------------------------------------------------- one sample

    def sample(self, seed: int, stream: int, index: int) -> Sample:
        """The deterministic sample ``index`` of ``stream`` under ``seed``."""
        rng = np.random.default_rng([int(seed), int(stream), int(index)])
        p = self.target_p if stream == 0 else None  # validation (stream 1): uniform
        for _ in range(20):
            s = self._try_sample(rng, p)
            if s is not None:
                return s
        raise RuntimeError("could not render a training sample with the target in view")

    def _try_sample(self, rng: np.random.Generator, p: np.ndarray | None) -> Sample | None:
        """One attempt at a sample drawn from ``rng`` (target probabilities ``p``, None:
        uniform); None when the target left the layout, comes within 50 mm of the camera or
        covers under 20 pixels (the caller tries again with the same ``rng``)."""
        from core.data.crops import crop_affine

        placed = self._place_target(rng, p)
        if placed is None:
            return None
        t, ti, obj_ids, world_T_objs = placed
        centre = world_T_objs[ti][:3, 3]
        cam_T_world, K = self._camera(rng, centre)
        cam_T_objs = [cam_T_world @ T for T in world_T_objs]
        T_t = cam_T_objs[ti]
        box = self._crop_box(rng, t, T_t, K)
        if box is None:
            return None
        r, ss = self.cfg.res, self.cfg.supersample
        K_big = crop_affine(box, r * ss) @ K
        K_small = crop_affine(box, r) @ K
        meshes, poses = self._scene_meshes(rng, t, ti, obj_ids, cam_T_objs)
        table, room = self.environments[int(rng.integers(len(self.environments)))]
        meshes += [table, room]
        poses += [cam_T_world, cam_T_world]
        rgb = self._render_rgb(rng, meshes, poses, K_big, cam_T_world, centre)
        depth = self.small.depth_only([self.plain[t]], [T_t], K_small)
        mask = depth > 0
        if mask.sum() < 20:
            return None
        rgb = self._augment(rng, rgb)
        coords = _object_coords(depth, K_small, T_t)
        return Sample(rgb=rgb, mask=mask, coords=coords, obj_index=t)

    def _place_target(
        self, rng: np.random.Generator, p: np.ndarray | None
    ) -> tuple[int, int, list[int], list[np.ndarray]] | None:
        """The target's object index ``t``, a layout that contains it (its GT index ``ti``,
        the object ids, ``world_T_obj`` (4, 4) mm each), the target floating at a random
        orientation in a share ``p_free``; None when a duplicate replaced the target."""
        from core.synth.scenes import sample_layout

        n = len(self.obj_ids)
        t = int(rng.integers(n)) if p is None else int(rng.choice(n, p=p))
        layout = sample_layout(rng, self.infos, include=(t,))
        if self.obj_ids[t] not in layout.obj_ids:  # (a duplicate may have replaced it)
            return None
        ti = layout.obj_ids.index(self.obj_ids[t])
        world_T_objs = [T.copy() for T in layout.world_T_objs]
        if rng.uniform() < self.cfg.p_free:
            R = _random_rotation(rng)
            v = np.asarray(self.meshes[t].vertices) @ R.T
            world_T_objs[ti][:3, :3] = R
            world_T_objs[ti][2, 3] = -v[:, 2].min() + rng.uniform(0.0, 40.0)
        return t, ti, layout.obj_ids, world_T_objs

    def _camera(
        self, rng: np.random.Generator, centre: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``cam_T_world`` (4, 4) on the hemisphere around ``centre`` (3,) mm, looking near
        it, and Primesense-like intrinsics K (3, 3) with jittered focal lengths and centre."""
        from core.synth.scenes import look_at, primesense_K

        cfg = self.cfg
        el = np.deg2rad(rng.uniform(*cfg.elevation_deg))
        az = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(*cfg.distance_mm)
        eye = centre + dist * np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
        )
        look = centre + rng.normal(0.0, [40.0, 40.0, 15.0])
        cam_T_world = look_at(eye, look, np.deg2rad(rng.normal(0.0, cfg.roll_deg)))
        fx_gain, dcx = 1 + rng.normal(0, 0.01), rng.uniform(-5, 5)
        fy_gain, dcy = 1 + rng.normal(0, 0.01), rng.uniform(-5, 5)
        return cam_T_world, primesense_K(fx_gain=fx_gain, fy_gain=fy_gain, dcx=dcx, dcy=dcy)

    def _crop_box(
        self, rng: np.random.Generator, t: int, cam_T_obj: np.ndarray, K: np.ndarray
    ) -> tuple[float, float, float] | None:
        """The crop square ``(x0, y0, side)`` px of the target's convex hull (``pad`` jittered
        in size, the corner by 2.5 % of the side); None when the hull comes within 50 mm of
        the camera."""
        from core.data.crops import crop_box
        from core.data.projection import project_points

        uv, depth = project_points(self.hulls[t], cam_T_obj, K)
        if np.any(depth <= 50.0):
            return None
        x0, y0, side = crop_box(uv, self.cfg.pad * rng.uniform(0.95, 1.12))
        x0 += rng.normal(0.0, 0.025) * side
        y0 += rng.normal(0.0, 0.025) * side
        return x0, y0, side

    def _scene_meshes(
        self,
        rng: np.random.Generator,
        t: int,
        ti: int,
        obj_ids: list[int],
        cam_T_objs: list[np.ndarray],
    ) -> tuple[list, list[np.ndarray]]:
        """The layout's objects in a random material variant each, without neighbours whose
        bounding sphere holds the camera, plus an occluder in a share ``p_occluder``: pyrender
        meshes and their ``cam_T_obj`` (4, 4) mm."""
        meshes, poses = [], []
        for i, (oid, T) in enumerate(zip(obj_ids, cam_T_objs, strict=True)):
            k = self.obj_ids.index(oid)
            if i != ti and np.linalg.norm(T[:3, 3]) < self.diameters[k]:
                continue
            meshes.append(self.materials[k][int(rng.integers(len(self.materials[k])))])
            poses.append(T)
        if rng.uniform() < self.cfg.p_occluder:
            shape, pm = self.occluders[int(rng.integers(len(self.occluders)))]
            # apparent size 0.25-0.7 of the target's, somewhere over its silhouette
            frac = rng.uniform(0.35, 0.85)
            size = self.diameters[t] * frac * rng.uniform(0.25, 0.7)
            p = cam_T_objs[ti][:3, 3] * frac
            p[:2] += rng.normal(0.0, 0.3 * self.diameters[t] * frac, size=2)
            Tocc = np.eye(4)
            Tocc[:3, :3] = _random_rotation(rng) * size
            Tocc[:3, 3] = p
            meshes.append(pm)
            poses.append(Tocc)
        return meshes, poses

    def _render_rgb(
        self,
        rng: np.random.Generator,
        meshes: list,
        poses: list[np.ndarray],
        K_big: np.ndarray,
        cam_T_world: np.ndarray,
        centre: np.ndarray,
    ) -> np.ndarray:
        """The supersampled colour render (uint8) under a key light above ``centre`` (3,) mm,
        a fill light and ambient light, with shadows in a share ``p_shadows``."""
        from core.synth.scenes import key_and_fill_lights

        key_pos = centre + np.array(
            [rng.uniform(-600, 600), rng.uniform(-600, 600), rng.uniform(900, 1700)]
        )
        key_int = rng.uniform(1.4, 3.0) * float((key_pos - centre) @ (key_pos - centre))
        fill_noise = rng.normal(0.0, 0.3, size=3)
        lights = key_and_fill_lights(
            cam_T_world, key_pos, centre, key_int, fill_noise, rng.uniform(0.4, 1.4)
        )
        with _shadow_map_size(self.shadow_map):
            rgb, _ = self.big.render(
                meshes,
                poses,
                K_big,
                lights=lights,
                ambient=rng.uniform(0.1, 0.3),
                shadows=bool(rng.uniform() < self.cfg.p_shadows),
            )
        return rgb

    def _augment(self, rng: np.random.Generator, rgb_big: np.ndarray) -> np.ndarray:
        r = self.cfg.res
        img = cv2.resize(rgb_big, (r, r), interpolation=cv2.INTER_AREA).astype(np.float32)
        blur = rng.uniform(0.0, 0.9)
        if blur > 0.2:
            img = cv2.GaussianBlur(img, (0, 0), blur)
        gain = rng.uniform(0.75, 1.25) * (1 + rng.normal(0.0, 0.04, size=3))
        mean = img.mean()
        img = (img - mean) * rng.uniform(0.8, 1.2) + mean
        img = img * gain + rng.uniform(-12, 12)
        img += rng.normal(0.0, rng.uniform(0.0, 4.0), size=img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def batch(self, seed: int, stream: int, start: int, size: int) -> Batch:
        """Samples ``start .. start + size - 1`` of a stream, collated."""
        return Batch.collate([self.sample(seed, stream, start + j) for j in range(size)])


# --------------------------------------------------------------------------- loss


def _pick_pixels(mask: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """Flat indices of up to ``n`` random pixels of a (r, r) bool mask."""
    idx = mask.reshape(-1).nonzero()[:, 0]
    if len(idx) > n:
        idx = idx[torch.randperm(len(idx), generator=gen)[:n]]
    return idx


def inertia_axis(mesh) -> tuple[np.ndarray, np.ndarray]:
    """The axis of a nearly rotationally symmetric mesh: through its centre of mass, along the
    principal axis of inertia whose moment differs most from the other two.

    Returns:
        a point (3,) and a unit direction (3,), float64, object frame (mm).
    """
    m = np.asarray(mesh.principal_inertia_components, dtype=np.float64)
    vecs = np.asarray(mesh.principal_inertia_vectors, dtype=np.float64)
    gap = [min(abs(m[i] - m[j]) for j in range(3) if j != i) for i in range(3)]
    axis = vecs[int(np.argmax(gap))]
    return np.asarray(mesh.center_mass, dtype=np.float64), axis / np.linalg.norm(axis)


@dataclass
class Ring:
    """Ring negatives of one object (``TrainConfig.ring_negatives``): ``n`` per pixel, about
    the axis through ``centre`` (3,) along ``axis`` (3,) (float32, mm), turned by at least
    ``min_rad``."""

    centre: torch.Tensor
    axis: torch.Tensor
    n: int
    min_rad: float

    def negatives(self, pts: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """(P, 3) surface points -> (P, n, 3): each turned about the axis by n random angles,
        uniform in ``[min_rad, 2 pi - min_rad]``."""
        u = torch.rand(pts.shape[0], self.n, generator=gen)
        theta = self.min_rad + u * (2 * math.pi - 2 * self.min_rad)
        R = axis_angle_to_matrix(theta[..., None] * self.axis)  # (P, n, 3, 3)
        v = (pts - self.centre)[:, None, :, None]  # (P, 1, 3, 1)
        return self.centre + (R @ v)[..., 0]


def ring_specs(dataset: BopDataset, obj_ids: list[int], cfg: TrainConfig) -> list[Ring | None]:
    """Per object index, its :class:`Ring` (``cfg.ring_negatives``) or None; DataError for
    an object the dataset does not have or a negative count."""
    for entry in cfg.ring_negatives:
        if len(entry) != 2:
            raise DataError(f"ring_negatives: expected (obj_id, count) pairs, got {entry!r}")
        o, n = entry
        if o not in obj_ids:
            raise DataError(f"ring_negatives: object {o} is not in the dataset ({obj_ids})")
        if not (isinstance(n, int) and n >= 0):
            raise DataError(f"ring_negatives: the count of object {o} must be >= 0, got {n!r}")
    wanted = dict(cfg.ring_negatives)
    out: list[Ring | None] = []
    for o in obj_ids:
        n = int(wanted.get(o, 0))
        if n <= 0:
            out.append(None)
            continue
        centre, axis = inertia_axis(dataset.mesh(o))
        out.append(
            Ring(
                torch.tensor(centre, dtype=torch.float32),
                torch.tensor(axis, dtype=torch.float32),
                n,
                math.radians(cfg.ring_min_deg),
            )
        )
    return out


def surfemb_loss(
    model,
    out: torch.Tensor,
    batch: Batch,
    surface: list[torch.Tensor],
    cfg: TrainConfig,
    gen: torch.Generator,
    canon: list[Callable[[torch.Tensor], torch.Tensor]] | None = None,
    rings: list[Ring | None] | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """SurfEmb's loss: InfoNCE on mask pixels + mask BCE (+ auxiliary coordinates).

    Args:
        model: has ``keys_index(i, points (N, 3) mm) -> (N, E)``.
        out: (B, 1 + E, r, r) network output (channel 0 mask logits).
        batch: the batch (targets at resolution r).
        surface: per object index, (S, 3) surface samples, mm (negatives).
        cfg: ``n_pixels``, ``n_negatives``, ``key_noise``, ``mask_weight``.
        gen: draws pixels, negatives and key noise.
        canon: per object index, maps (N, 3) mm points to normalised symmetry-canonical
            coordinates: targets of the output channels after the queries, if any
            (smooth L1 on mask pixels, weight ``aux_weight``).
        rings: per object index, its ring negatives (:func:`ring_specs`) or None: each
            pixel's InfoNCE also competes with its own ``n`` turned surface points.

    Returns:
        the loss and its parts (``nce``, ``bce``, ``aux``) as floats.
    """
    B = out.shape[0]
    E = model.emb_dim
    logits_mask = out[:, 0]
    queries = out[:, 1 : 1 + E].flatten(2).transpose(1, 2)  # (B, r*r, E)
    aux_maps = out[:, 1 + E : 4 + E].flatten(2).transpose(1, 2) if out.shape[1] > 1 + E else None
    aux_terms = []
    bce = F.binary_cross_entropy_with_logits(logits_mask, batch.mask.float())
    coords = batch.coords.reshape(B, -1, 3)
    nce_terms = []
    for o in torch.unique(batch.obj_index).tolist():
        crops = (batch.obj_index == o).nonzero()[:, 0].tolist()
        picks = [_pick_pixels(batch.mask[b], cfg.n_pixels, gen) for b in crops]
        pos_pts = torch.cat([coords[b, p] for b, p in zip(crops, picks, strict=True)])
        if len(pos_pts) == 0:
            continue
        S = surface[o]
        neg_pts = S[torch.randint(len(S), (cfg.n_negatives,), generator=gen)]
        ring = rings[o] if rings is not None else None
        ring_pts = ring.negatives(pos_pts, gen).reshape(-1, 3) if ring is not None else S[:0]
        k = model.keys_index(o, torch.cat([pos_pts, neg_pts, ring_pts]))
        if cfg.key_noise > 0:
            k = k + cfg.key_noise * torch.randn(k.shape, generator=gen)
        n_pos, n_neg = len(pos_pts), cfg.n_negatives
        k_pos, k_neg = k[:n_pos], k[n_pos : n_pos + n_neg]
        k_ring = k[n_pos + n_neg :].reshape(n_pos, -1, E)  # (P, n or 0, E)
        start = 0
        for b, p in zip(crops, picks, strict=True):
            if len(p) == 0:
                continue
            q = queries[b, p]  # (P, E)
            kp = k_pos[start : start + len(p)]
            kr = k_ring[start : start + len(p)]
            start += len(p)
            lg = torch.cat(
                [(q * kp).sum(-1, keepdim=True), q @ k_neg.T, (q[:, None] * kr).sum(-1)], dim=1
            )
            nce_terms.append(-torch.log_softmax(lg, dim=1)[:, 0].mean())
            if aux_maps is not None and canon is not None and cfg.aux_weight > 0:
                target = canon[o](coords[b, p])
                aux_terms.append(F.smooth_l1_loss(aux_maps[b, p], target, beta=0.1))
    zero = out.sum() * 0.0
    nce = torch.stack(nce_terms).mean() if nce_terms else zero
    aux = torch.stack(aux_terms).mean() if aux_terms else zero
    loss = nce + cfg.mask_weight * bce + cfg.aux_weight * aux
    parts = {"loss": loss, "nce": nce, "bce": bce, "aux": aux}
    return loss, {k: float(v.detach()) for k, v in parts.items()}


def canonical_targets(dataset: BopDataset, model) -> list[Callable[[torch.Tensor], torch.Tensor]]:
    """Per object index: points (N, 3) mm -> symmetry-canonical points normalised by the
    model's bounding sphere (see :class:`core.models.oracle.SymmetryCanonicalizer`)."""
    from core.models.oracle import SymmetryCanonicalizer

    out = []
    for i, o in enumerate(model.objects.obj_ids):
        c = SymmetryCanonicalizer(dataset.object(o))

        def f(p: torch.Tensor, c=c, i=i) -> torch.Tensor:
            return model.objects.normalise(i, c(p.double()).float())

        out.append(f)
    return out


# --------------------------------------------------------------------------- validation


@torch.no_grad()
def validate(
    model,
    batch: Batch,
    surface: list[torch.Tensor],
    syms: list[torch.Tensor],
    diameters: list[float],
    max_pixels: int = 512,
) -> dict[str, float]:
    """Validation figures on fixed held-out crops.

    ``ll``: mean (over crops) of the mean log-likelihood of the true correspondence,
    ``log p(c* | u)`` with p the softmax over the object's surface samples and
    ``c*`` the sample nearest the pixel's true surface point (uniform: ``-log S``);
    ``mode_err``: median over pixels of the symmetry-aware distance of the mode of
    ``p(c | u)`` to the true point, as a fraction of the diameter; ``mode_within_10pct``:
    the share of pixels where it is below 10 %, and ``mode_within_10pct/<i>`` the same for
    the crops of object index ``i`` alone (the average hides weak objects: the symmetric
    ones are easy for this symmetry-aware measure); ``mask_iou``: mean IoU of ``logit > 0``
    with the amodal mask; ``bce``: mask BCE.
    """
    was_training = model.training
    model.eval()
    from core.metrics.symmetry import symmetric_point_distance

    lls, errs, ious, bces = [], [], [], []
    by_obj: dict[int, list[torch.Tensor]] = {}
    keys_cache: dict[int, torch.Tensor] = {}
    gen = torch.Generator().manual_seed(0)
    for s in range(0, len(batch.obj_index), 8):
        sl = slice(s, s + 8)
        out = model.forward_images(batch.rgb[sl], batch.obj_index[sl])
        for j in range(out.shape[0]):
            b = s + j
            o = int(batch.obj_index[b])
            m = batch.mask[b]
            lg = out[j, 0]
            bces.append(float(F.binary_cross_entropy_with_logits(lg, m.float())))
            pred = lg > 0
            ious.append(float((pred & m).sum()) / max(1.0, float((pred | m).sum())))
            if o not in keys_cache:
                keys_cache[o] = model.keys_index(o, surface[o])
            K = keys_cache[o]
            p = _pick_pixels(m, max_pixels, gen)
            if len(p) == 0:
                continue
            q = out[j, 1 : 1 + model.emb_dim].flatten(1).T[p]  # (P, E)
            true = batch.coords[b].reshape(-1, 3)[p]
            logits = q @ K.T
            lse = torch.logsumexp(logits, dim=1)
            nearest = torch.cdist(true, surface[o]).argmin(dim=1)
            lls.append(float((logits.gather(1, nearest[:, None])[:, 0] - lse).mean()))
            mode = surface[o][logits.argmax(dim=1)]
            d = symmetric_point_distance(mode.double(), true.double(), syms[o])
            errs.append(d / diameters[o])
            by_obj.setdefault(o, []).append(d / diameters[o])
    model.train(was_training)
    err = torch.cat(errs) if errs else torch.zeros(1)
    per_obj = {
        f"mode_within_10pct/{o}": float((torch.cat(e) < 0.1).double().mean())
        for o, e in sorted(by_obj.items())
    }
    return {
        "ll": float(np.mean(lls)) if lls else float("nan"),
        "mode_err": float(err.median()),
        "mode_within_10pct": float((err < 0.1).double().mean()),
        "mask_iou": float(np.mean(ious)),
        "bce": float(np.mean(bces)),
        **per_obj,
    }


@torch.no_grad()
def calibrate_query_scale(
    model,
    batch: Batch,
    surface: list[torch.Tensor],
    scales: tuple[float, ...] = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0),
    max_pixels: int = 512,
) -> tuple[float, dict[float, float]]:
    """Temperature scaling: the query scale maximising the held-out log-likelihood.

    The log-likelihood is :func:`validate`'s (``log p(c* | u)`` over the surface samples).
    Contrastive training makes ``p(c | u)`` over-confident where its mode is off; a
    scale < 1 widens every distribution without moving its mode.

    Returns:
        the best scale and the mean log-likelihood at each scale.
    """
    was_training = model.training
    model.eval()
    gen = torch.Generator().manual_seed(0)
    logits_nearest: list[tuple[torch.Tensor, torch.Tensor]] = []
    keys: dict[int, torch.Tensor] = {}
    for s in range(0, len(batch.obj_index), 8):
        out = model.forward_images(batch.rgb[s : s + 8], batch.obj_index[s : s + 8])
        for j in range(out.shape[0]):
            b, o = s + j, int(batch.obj_index[s + j])
            p = _pick_pixels(batch.mask[b], max_pixels, gen)
            if len(p) == 0:
                continue
            if o not in keys:
                keys[o] = model.keys_index(o, surface[o])
            q = out[j, 1 : 1 + model.emb_dim].flatten(1).T[p]
            true = batch.coords[b].reshape(-1, 3)[p]
            logits_nearest.append((q @ keys[o].T, torch.cdist(true, surface[o]).argmin(dim=1)))
    model.train(was_training)
    table = {}
    for sc in scales:
        lls = [
            float((sc * lg.gather(1, n[:, None])[:, 0] - torch.logsumexp(sc * lg, 1)).mean())
            for lg, n in logits_nearest
        ]
        table[float(sc)] = float(np.mean(lls))
    best = max(table, key=table.get)
    return best, table


# --------------------------------------------------------------------------- loop


@dataclass
class TrainEvent:
    """What :func:`train` reports: ``kind`` is ``"step"`` (``stats``: loss, nce, bce, lr,
    s/step), ``"val"`` (``stats``: the :func:`validate` figures), ``"save"`` or ``"info"``
    (``message``)."""

    kind: str
    step: int
    total: int
    stats: dict[str, float] = field(default_factory=dict)
    message: str = ""


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 5 % at ``steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t)))


def _check_checkpoint(state: Any, path: Path) -> None:
    """DataError (one line) unless ``state`` has every entry of a training checkpoint."""
    if not isinstance(state, dict) or state.get("format") != "episurf-viz-train":
        raise DataError(f"{path}: not a training checkpoint")
    kinds = {"config": dict, "model": dict, "optimizer": dict, "step": int}
    for key, kind in kinds.items():
        if key not in state:
            raise DataError(f"{path}: a training checkpoint without its '{key}' entry")
        if not isinstance(state[key], kind) or isinstance(state[key], bool):
            raise DataError(
                f"{path}: training checkpoint entry '{key}' has the wrong type "
                f"({type(state[key]).__name__})"
            )
    if state["step"] < 0:
        raise DataError(f"{path}: training checkpoint entry 'step' is negative")
    for key in ("history", "val"):
        if not isinstance(state.get(key, []), list):
            raise DataError(f"{path}: training checkpoint entry '{key}' must be a list")


def checkpoint_path(weights_path: str | Path) -> Path:
    """The training checkpoint next to a weights file: ``<weights>.ckpt``."""
    p = Path(weights_path)
    return p.with_name(p.name + ".ckpt")


class _Pool:
    """Replay pool of rendered samples: sample ``n`` lives in slot ``n % size``.

    Pool of size 0: every step renders a fresh batch.
    """

    def __init__(self, renderer: TrainingRenderer, cfg: TrainConfig):
        self.renderer, self.cfg = renderer, cfg
        self.size = cfg.pool_size
        self.slots: list[Sample | None] = [None] * self.size

    def _render(self, n: int) -> Sample:
        return self.renderer.sample(self.cfg.seed, 0, n)

    def fill(self, step: int, progress: Callable[[int, int], None] | None = None) -> None:
        """Render the pool's contents as of the start of ``step``."""
        if self.size == 0:
            return
        end = self.size + step * self.cfg.render_per_step  # samples 0 .. end-1 were rendered
        for k, n in enumerate(range(end - self.size, end)):
            self.slots[n % self.size] = self._render(n)
            if progress is not None:
                progress(k + 1, self.size)

    def batch(self, step: int) -> Batch:
        cfg = self.cfg
        if self.size == 0:
            base = step * cfg.batch_size
            return Batch.collate([self._render(base + j) for j in range(cfg.batch_size)])
        start = self.size + step * cfg.render_per_step
        for n in range(start, start + cfg.render_per_step):
            self.slots[n % self.size] = self._render(n)
        rng = np.random.default_rng([cfg.seed, 2, step])
        pick = rng.choice(self.size, size=cfg.batch_size, replace=False)
        return Batch.collate([self.slots[int(i)] for i in pick])


@dataclass
class _Run:
    """A training run's state, what its checkpoint holds: the config, the model, the
    optimiser, the steps done and the logs (per 25 steps, per validation, the calibration's
    ``[scale, log-likelihood]`` rows)."""

    cfg: TrainConfig
    model: Any
    opt: torch.optim.Optimizer
    step: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    val_log: list[dict[str, float]] = field(default_factory=list)
    calibration: list[list[float]] = field(default_factory=list)

    def snapshot(self) -> dict[str, Any]:
        """The checkpoint dict (tensors and plain types)."""
        return {
            "format": "episurf-viz-train",
            "config": self.cfg.to_dict(),
            "model": self.model.to_dict(),
            "optimizer": self.opt.state_dict(),
            "step": self.step,
            "history": self.history,
            "val": self.val_log,
            "calibration": self.calibration,
        }


def _resumed_model(
    state: dict[str, Any], cfg: TrainConfig, dataset: BopDataset, ckpt_file: Path
) -> tuple[TrainConfig, Any]:
    """The checkpoint's config (``steps`` raised to ``cfg.steps`` if that is more) and model;
    DataError (naming ``ckpt_file``) for a bad one or one trained on other objects."""
    from core.models.compact import compact_from_dict

    try:
        resumed = TrainConfig.from_dict(dict(state["config"]))
    except DataError as e:
        raise DataError(f"{ckpt_file}: {e}") from None
    resumed.steps = max(cfg.steps, resumed.steps)
    try:
        model = compact_from_dict(state["model"])
    except DataError as e:
        raise DataError(f"{ckpt_file}: {e}") from None
    if model.objects.obj_ids != list(dataset.obj_ids):
        raise DataError(
            f"{ckpt_file}: trained on objects {model.objects.obj_ids}, the dataset has "
            f"{list(dataset.obj_ids)}"
        )
    return resumed, model


def _start_run(
    dataset: BopDataset,
    ckpt_file: Path,
    cfg: TrainConfig,
    model_cfg,
    resume: bool,
    say: Callable[[TrainEvent], None],
) -> _Run:
    """A new run (the compact model built from ``model_cfg``, seeded by ``cfg.seed``), or
    with ``resume`` and an existing ``ckpt_file`` the checkpoint's run."""
    from core.models.checkpoint import read_file
    from core.models.compact import CompactConfig, build_compact

    state = None
    if resume and ckpt_file.is_file():
        state = read_file(ckpt_file)
        _check_checkpoint(state, ckpt_file)
        cfg, model = _resumed_model(state, cfg, dataset, ckpt_file)
        say(TrainEvent("info", int(state["step"]), cfg.steps, message=f"resumed {ckpt_file}"))
    else:
        mc = model_cfg or CompactConfig(n_objs=len(dataset.obj_ids), res=cfg.res)
        if mc.res != cfg.res:
            raise DataError(f"model res {mc.res} differs from the training res {cfg.res}")
        model = build_compact(dataset, mc, seed=cfg.seed)
    model.train()
    opt = torch.optim.AdamW(
        [
            {"params": list(model.cnn.parameters()), "lr": cfg.lr, "name": "cnn"},
            {"params": list(model.mlps.parameters()), "lr": cfg.lr_keys, "name": "keys"},
        ],
        lr=cfg.lr,
        weight_decay=cfg.weight_decay,
    )
    run = _Run(cfg, model, opt)
    if state is not None:
        try:
            opt.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, TypeError, RuntimeError) as e:
            raise DataError(
                f"{ckpt_file}: its 'optimizer' entry does not fit the model ({type(e).__name__})"
            ) from None
        run.step = int(state["step"])
        run.history = list(state.get("history", []))
        run.val_log = list(state.get("val", []))
    return run


@dataclass
class _Inputs:
    """What the steps read besides the run: the replay pool, the held-out crops, and per
    object index its surface samples (S, 3) mm, symmetry transforms (K, 4, 4), diameter
    (mm), canonical-coordinate target and ring negatives."""

    pool: _Pool
    val: Batch
    surface: list[torch.Tensor]
    syms: list[torch.Tensor]
    diameters: list[float]
    canon: list[Callable[[torch.Tensor], torch.Tensor]]
    rings: list[Ring | None]


def _optimise(run: _Run, batch: Batch, inputs: _Inputs) -> dict[str, float]:
    """One AdamW step on ``batch`` at the schedule's learning rate for ``run.step`` (the
    loss's draws seeded by the seed and step); the loss parts and the learning rate."""
    cfg, model, opt = run.cfg, run.model, run.opt
    gen = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + run.step)
    for g in opt.param_groups:
        g["lr"] = lr_at(run.step, cfg) * (cfg.lr_keys / cfg.lr if g["name"] == "keys" else 1)
    out = model.forward_images(batch.rgb, batch.obj_index)
    loss, stats = surfemb_loss(
        model, out, batch, inputs.surface, cfg, gen, inputs.canon, inputs.rings
    )
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()
    run.step += 1
    stats["lr"] = opt.param_groups[0]["lr"]
    return stats


def _loop(
    run: _Run,
    inputs: _Inputs,
    say: Callable[[TrainEvent], None],
    save: Callable[[], None],
    limit_reached: Callable[[float], bool],
) -> None:
    """Steps until ``cfg.steps`` or ``limit_reached(now)``: the mean stats every 25 steps
    into ``run.history``, a validation every ``val_every`` steps, a save every
    ``save_every`` steps, at the end and when stopping early."""
    cfg = run.cfg
    acc: dict[str, list[float]] = {}
    t_last = time.time()
    while run.step < cfg.steps:
        stats = _optimise(run, inputs.pool.batch(run.step), inputs)
        step, now = run.step, time.time()
        stats["s_per_step"] = now - t_last
        t_last = now
        for k, v in stats.items():
            acc.setdefault(k, []).append(v)
        say(TrainEvent("step", step, cfg.steps, stats=stats))
        if step % 25 == 0 or step == cfg.steps:
            run.history.append({"step": step, **{k: float(np.mean(v)) for k, v in acc.items()}})
            acc = {}
        if step % cfg.val_every == 0 or step == cfg.steps:
            v = validate(run.model, inputs.val, inputs.surface, inputs.syms, inputs.diameters)
            run.val_log.append({"step": step, **v})
            say(TrainEvent("val", step, cfg.steps, stats=v))
        stop = limit_reached(now)
        if step % cfg.save_every == 0 or step == cfg.steps or stop:
            save()
        if stop:
            say(TrainEvent("info", step, cfg.steps, message="stopped early (limit reached)"))
            break


def _calibrate(run: _Run, inputs: _Inputs, say: Callable[[TrainEvent], None]) -> None:
    """Set the model's query scale to :func:`calibrate_query_scale`'s on the held-out crops
    and keep its table in ``run.calibration``."""
    scale, table = calibrate_query_scale(run.model, inputs.val, inputs.surface)
    run.model.cfg.query_scale = scale
    run.calibration[:] = [[k, v] for k, v in table.items()]
    message = (
        f"query scale {scale:g}: held-out log-likelihood {table[1.0]:.3f} -> {table[scale]:.3f}"
    )
    say(TrainEvent("info", run.step, run.cfg.steps, message=message))


def train(
    dataset: BopDataset,
    weights_path: str | Path,
    cfg: TrainConfig | None = None,
    model_cfg=None,
    resume: bool = False,
    progress: Callable[[TrainEvent], None] | None = None,
    max_minutes: float | None = None,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Train the compact model on synthetic renders of ``dataset``'s objects.

    Args:
        dataset: objects (meshes, mm) to train on.
        weights_path: the compact-model file written at every checkpoint and at the end.
        cfg: training parameters; with ``resume`` the checkpoint's are used instead
            (except ``steps``, which may be raised to continue longer).
        model_cfg: :class:`core.models.compact.CompactConfig` (default: its defaults).
        resume: continue from :func:`checkpoint_path` (``weights_path``) if it exists.
        progress: receives :class:`TrainEvent` s.
        max_minutes: stop (after saving) once this much wall time has passed.
        stop_after: stop (after saving) after this many steps of this call; the learning
            rate schedule still follows ``cfg.steps`` (for interrupted runs and tests).

    Returns:
        the final checkpoint dict (``step``, ``history``, ``val``, ...).
    """
    from core.metrics.symmetry import symmetry_transforms
    from core.models.checkpoint import save_file

    t_start = time.time()
    say = progress or (lambda _e: None)
    ckpt_file = checkpoint_path(weights_path)
    run = _start_run(dataset, ckpt_file, cfg or TrainConfig(), model_cfg, resume, say)
    cfg, first_step = run.cfg, run.step
    canon = canonical_targets(dataset, run.model)
    rings = ring_specs(dataset, list(dataset.obj_ids), cfg)
    renderer = TrainingRenderer(dataset, cfg, n_environments=cfg.n_environments, seed=cfg.seed)
    try:
        syms = [torch.from_numpy(symmetry_transforms(dataset.object(o))) for o in renderer.obj_ids]
        val = renderer.batch(cfg.val_seed, 1, 0, cfg.val_size)
        pool = _Pool(renderer, cfg)
        say(
            TrainEvent("info", run.step, cfg.steps, message=f"rendering the pool ({cfg.pool_size})")
        )
        pool.fill(run.step)
        inputs = _Inputs(pool, val, renderer.surface, syms, renderer.diameters, canon, rings)

        def save() -> None:
            snap = run.snapshot()
            save_file(snap["model"], weights_path)
            save_file(snap, ckpt_file)
            say(TrainEvent("save", run.step, cfg.steps, message=str(ckpt_file)))

        def limit_reached(now: float) -> bool:
            late = max_minutes is not None and (now - t_start) > 60.0 * max_minutes
            return late or (stop_after is not None and run.step - first_step >= stop_after)

        _loop(run, inputs, say, save, limit_reached)
        if cfg.calibrate:
            _calibrate(run, inputs, say)
            save()
        return run.snapshot()
    finally:
        renderer.close()
