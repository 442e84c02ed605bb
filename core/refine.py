"""Stage 6: multi-view pose refinement (BFGS on axis-angle + translation, autograd gradients).

Maximises, averaged over views, the correspondence score of the surface samples
visible at the initial pose (queries and mask logits sampled bilinearly at
their projections) plus, with more than one view, the part of the mask score
inside the rendered mask:

    J = mean_v [ mean_i log p(c_i | u_i) / log N + mean_i log sigmoid(mask(u_i)) / log 2 ]

With a single view the mask term is left out (SurfEmb's single-view refinement):
alone, it rewards shrinking the projection into the mask's interior, i.e. moving
the object away from the camera, which depth from one view cannot resist (measured:
translation errors of 15-40 mm along the ray with the learned model, against 2-20 mm
before refinement). Several views pin the depth, and there the term helps.
Samples projecting outside the crop (or behind the camera) score
:data:`OUTSIDE_LOG_P`; the mask logits are extended by their border values.

with ``log p(c_i | u) = q(u) · k_i - lse(u)``. The softmax denominator ``lse`` is
the per-pixel image the problem already holds (estimated from 2,048 keys),
sampled bilinearly like the queries. (The reference code re-estimated it from
4,096 keys at every evaluation; sampling the cached image gives the same
objective up to interpolation at a small fraction of the cost on a CPU.)

The pose is ``world_T_obj(θ) = [exp(ω) R0 | t0 + τ d / 10]`` with ``θ = (ω, τ)``
and the diameter ``d`` (so both halves of θ are about unit scale); every
iterate is recorded.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.optimize
import torch
import torch.nn.functional as Fnn
from torch.nn.utils.rnn import pad_sequence

from core.geometry import axis_angle_to_matrix, project, transform_points
from core.problem import Problem
from core.splat import visible_sample_mask

OUTSIDE_LOG_P = -2.0
"""``log p(c | u) / log N`` of a sample projecting outside the crop or behind the camera: no
evidence, scored as twice as unlikely as a uniform guess (zero padding would score it 0, the
best possible value, and refinement would push the object out of view)."""


VISIBLE_DEPTH_TOL = 0.02
"""Depth tolerance of the visibility test, as a fraction of the object's diameter."""


def visible_samples(
    problem: Problem, world_T_obj: torch.Tensor, max_per_view: int, generator: torch.Generator
) -> list[torch.Tensor]:
    """Indices of surface samples visible at a pose, per view (at most ``max_per_view``).

    Visibility is a depth test against a gap-free z-buffer at crop resolution
    (:func:`core.splat.visible_sample_mask`, tolerance ``VISIBLE_DEPTH_TOL`` x diameter).
    """
    cam_T_obj = (problem.cam_T_world @ world_T_obj).float()  # (V, 4, 4)
    vis = visible_sample_mask(
        problem.points,
        problem.normals,
        cam_T_obj,
        problem.K,
        problem.r,
        problem.r,
        depth_tol=VISIBLE_DEPTH_TOL * problem.diameter,
    )  # (V, N)
    out = []
    for idx in (row.nonzero()[:, 0] for row in vis):
        if len(idx) > max_per_view:
            pick = torch.randperm(len(idx), generator=generator)[:max_per_view]
            idx = idx[pick.to(idx.device)]
        out.append(idx)
    return out


class RefineObjective:
    """The refinement objective J(θ) of a problem around an initial pose (see module doc)."""

    def __init__(
        self,
        problem: Problem,
        world_T_obj0: torch.Tensor,
        max_points_per_view: int,
        generator: torch.Generator,
        mask_term: bool | None = None,
    ):
        """``mask_term``: include the mask score (default: with more than one view)."""
        self.p = problem
        self.mask_term = problem.V > 1 if mask_term is None else mask_term
        self.T0 = world_T_obj0.to(torch.float64)
        self.visible = visible_samples(problem, self.T0, max_points_per_view, generator)
        V, r, E = problem.V, problem.r, problem.E
        # one image per view with channels: E queries, the lse, the mask logit
        self.img = (
            torch.cat(
                [
                    problem.queries.reshape(V, r, r, E),
                    problem.lse.reshape(V, r, r, 1),
                    problem.mask_logits.reshape(V, r, r, 1),
                ],
                dim=-1,
            )
            .permute(0, 3, 1, 2)
            .contiguous()
        )
        self.t_scale = problem.diameter / 10.0
        self.set_samples(self.visible)

    def set_samples(self, visible: list[torch.Tensor]) -> None:
        """Use these surface samples (indices, one tensor per view; any lengths).

        They are padded to one (V, n) batch; views without samples are left out of the mean.
        """
        self.visible = visible
        lengths = torch.tensor([len(i) for i in visible], device=self.p.device)  # (V,)
        idx = pad_sequence(visible, batch_first=True)  # (V, n), zero-padded
        self.real = torch.arange(idx.shape[1], device=idx.device) < lengths[:, None]  # (V, n)
        self.used = lengths > 0  # (V,)
        self.count = lengths.clamp_min(1)
        self.pts = self.p.points[idx].double()  # (V, n, 3) object frame, mm
        self.keys = self.p.keys[idx]  # (V, n, E)

    def pose(self, theta: torch.Tensor) -> torch.Tensor:
        """world_T_obj (4, 4) float64 for parameters θ (6,)."""
        T = torch.eye(4, dtype=torch.float64, device=theta.device)
        T = T.clone()
        R = axis_angle_to_matrix(theta[:3]) @ self.T0[:3, :3]
        t = self.T0[:3, 3] + theta[3:] * self.t_scale
        return torch.cat([torch.cat([R, t[:, None]], 1), T[3:]], 0)

    def value(self, theta: torch.Tensor) -> torch.Tensor:
        """J(θ), a differentiable scalar (higher is better); all views in one batch."""
        p = self.p
        if not bool(self.used.any()):
            return torch.zeros((), dtype=torch.float64, device=theta.device)
        x_cam = transform_points(p.cam_T_world @ self.pose(theta), self.pts)  # (V, n, 3)
        uv = project(p.K, x_cam)  # (V, n, 2)
        grid = (uv / (p.r - 1) * 2 - 1).float()[:, None]  # (V, 1, n, 2)
        s = Fnn.grid_sample(self.img, grid, align_corners=True, padding_mode="border")[:, :, 0]
        q, lse, lg = s[:, : p.E], s[:, p.E], s[:, p.E + 1]  # (V, E, n), (V, n), (V, n)
        log_p = (q.transpose(1, 2) * self.keys).sum(-1) - lse  # (V, n)
        seen = (x_cam[..., 2] > 0) & (uv >= 0).all(-1) & (uv <= p.r - 1).all(-1)
        log_p = torch.where(seen, log_p, log_p.new_tensor(OUTSIDE_LOG_P * math.log(p.N)))
        term = torch.where(self.real, log_p, 0.0).sum(-1) / self.count / math.log(p.N)
        if self.mask_term:
            mask = torch.where(self.real, Fnn.logsigmoid(lg), 0.0).sum(-1) / self.count
            term = term + mask / math.log(2)
        return term[self.used].mean().double()


def refine_pose(
    problem: Problem,
    world_T_obj0: torch.Tensor,
    max_iter: int = 40,
    max_points_per_view: int = 1000,
    generator: torch.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine one pose; returns the iterates' poses (I, 4, 4) and objectives (I,), start first."""
    gen = generator or torch.Generator().manual_seed(0)
    obj = RefineObjective(problem, world_T_obj0, max_points_per_view, gen)
    dev = problem.device

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        theta = torch.tensor(x, dtype=torch.float64, device=dev, requires_grad=True)
        J = obj.value(theta)
        (grad,) = torch.autograd.grad(J, theta)
        return -J.item(), -grad.cpu().numpy()

    x0 = np.zeros(6)
    thetas, values = [x0], [-fun(x0)[0]]

    def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        thetas.append(np.array(intermediate_result.x))
        values.append(-float(intermediate_result.fun))

    scipy.optimize.minimize(
        fun, x0, jac=True, method="BFGS", callback=callback, options={"maxiter": max_iter}
    )
    with torch.no_grad():
        poses = np.stack(
            [
                obj.pose(torch.tensor(t, dtype=torch.float64, device=dev)).cpu().numpy()
                for t in thetas
            ]
        )
    return poses, np.asarray(values)
