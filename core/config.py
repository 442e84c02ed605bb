"""All estimator parameters in one typed config; defaults compute what the reference computes."""

from __future__ import annotations

from dataclasses import dataclass

from core.plain_config import PlainConfig
from core.surface import DEFAULT_N_SURFACE


@dataclass
class EstimatorConfig(PlainConfig):
    """EpiSurfEmb parameters. Defaults compute what the paper and the authors' public code
    (episurfemb ``pose_est.py``, ``pose_est_multiview.py``, ``pose_refine.py``,
    ``scripts/infer_multiview.py``) compute; every field that departs from it says so, and
    :func:`fast_config` collects the speed trade-offs.

    Sampling (stages 1-3):
        n_mask_samples: u1 draws across all views (5,000).
        n_c_per_u1: object points c drawn from p(c | u1) per u1 (5).
        n_u2_per_c: u2 drawn along the epipolar lines per (u1, c) (5).
        lse_keys: random keys for the softmax denominator at u2 (2,048, as the reference).
        mask_floor: pixels whose mask probability is below this are never drawn as u2
            (their probability is below 1 % of a certain mask pixel's; the reference draws
            them with their tiny probability).
    Triplets and Kabsch (stage 4):
        n_triplets: triplets drawn uniformly (125,000).
        n_hypotheses: best triplets by signal-to-noise ratio solved with Kabsch (1,000).
    Scoring (stage 5, :mod:`core.scoring`):
        score_downsample: render and score at 1/3 of the crop resolution (floor).
        score_lse_keys: 0 = the log-softmax normaliser over all keys, as the reference.
            > 0: estimated from that many random keys (faster, noisier; not the reference).
        score_cull_backfaces: drop back-facing samples before rendering. The reference renders
            every sample (a back-facing one wins a pixel where no front-facing sample lands,
            at silhouettes); culling is faster and changes those pixels.
        score_chunk: hypotheses rendered at once (bounds memory; no effect on results).
    Refinement (stage 6, :mod:`core.refine`):
        refine: run multi-view refinement (the reference always does).
        refine_max_iter: BFGS iteration limit; 0 = scipy's default (200 per parameter), i.e.
            to convergence, as the reference.
        refine_denominator_keys: random keys for each view's normaliser image (4,096).
        refine_mask_term: add log sigmoid(mask) at every point (EpiSurfEmb's script passes the
            masks for every set, one view included; SurfEmb's own single-view script does not).
        refine_keep_if_better: keep the refined pose only if its stage-5 score does not drop.
            The reference always keeps it (False).
        refine_max_points: 0 = the surface point of every pixel the object covers at the start
            pose (the reference); > 0: a random subset of at most this many per view (faster).
        refine_float64: evaluate the objective in float64. The reference uses float32, whose
            rounding noise often ends scipy's BFGS line search at the first step ("precision
            loss": no refinement at all) with sharp distributions.
        refine_outside_penalty: points projecting off the crop or behind the camera score
            ``OUTSIDE_LOG_P`` instead of the border value. The reference samples with border
            padding (False).
    Single-view fallback (one crop, :mod:`core.single_view`; the reference's
    ``pose_est.estimate_pose`` as EpiSurfEmb's script calls it):
        sv_n_hypotheses: draws of 4 correspondences, each solved by P3P (20,000).
        sv_n_scored: first pruned survivors scored (5,000).
        sv_alpha: exponent of the joint (pixel, sample) distribution (1.0 in EpiSurfEmb's
            script; SurfEmb's own default is 1.5).
        sv_downsample: resolution divisor of the fallback (3).
        sv_dist_2d_min: the first three pixels must span this fraction of the low-res side.
        sv_depth_near, sv_depth_far: depth window ``f d / (r sv_depth_near) < z <
            f d / (r sv_depth_far)`` (20 and 0.5).
        sv_prune: apply the three pruning tests (the reference does).
        sv_root_choice: ``random``: one P3P root uniformly at random (the reference);
            ``fourth_point``: the root that best reprojects the 4th correspondence.
    Multi-view refinement of a given pose (eval's rows "single-view + multi-view refinement",
    :mod:`core.multiview_refine`):
        given_refine_mask_term: False as the reference (``infer_refine_multiview.py`` passes
            no mask logits); True adds stage 6's mask term (not the reference).
    Other:
        n_surface: evenly spaced surface samples (the paper's |S| ~ 70,000; the authors'
            script asks Poisson-disk sampling for at least 50,000 per object).
        batch_u1: u1 draws processed at once in stages 2-3 (bounds memory).
        seed: seed of every random draw of an estimate.
    """

    KIND = "estimator parameter"
    n_mask_samples: int = 5000
    n_c_per_u1: int = 5
    n_u2_per_c: int = 5
    lse_keys: int = 2048
    mask_floor: float = 0.01
    n_triplets: int = 125_000
    n_hypotheses: int = 1000
    score_downsample: int = 3
    score_lse_keys: int = 0
    score_cull_backfaces: bool = False
    score_chunk: int = 100
    refine: bool = True
    refine_max_iter: int = 0
    refine_denominator_keys: int = 4096
    refine_mask_term: bool = True
    refine_keep_if_better: bool = False
    refine_float64: bool = True
    refine_max_points: int = 0
    refine_outside_penalty: bool = False
    sv_n_hypotheses: int = 20_000
    sv_n_scored: int = 5000
    sv_alpha: float = 1.0
    sv_downsample: int = 3
    sv_dist_2d_min: float = 0.1
    sv_depth_near: float = 20.0
    sv_depth_far: float = 0.5
    sv_prune: bool = True
    sv_root_choice: str = "random"
    given_refine_mask_term: bool = False
    n_surface: int = DEFAULT_N_SURFACE
    batch_u1: int = 500
    seed: int = 0


#: The speed trade-offs of :func:`fast_config` (``--preset fast``): each is a named deviation.
FAST_OVERRIDES: dict[str, object] = {
    "n_surface": 20_000,
    "score_lse_keys": 4096,
    "score_cull_backfaces": True,
    "refine_max_iter": 40,
    "refine_max_points": 2000,
}


def fast_config(**overrides) -> EstimatorConfig:
    """The paper's defaults with the speed trade-offs of :data:`FAST_OVERRIDES` (then
    ``overrides``): fewer surface samples, an estimated score normaliser, back-face culling,
    at most 40 BFGS iterations on at most 2,000 points per view."""
    return EstimatorConfig(**{**FAST_OVERRIDES, **overrides})


#: ``--preset`` choices: ``paper`` (the reference's computation) and ``fast``.
PRESETS = {"paper": EstimatorConfig, "fast": fast_config}


def preset_config(name: str, **overrides) -> EstimatorConfig:
    """The config of a preset (``paper`` or ``fast``) with ``overrides`` (e.g. ``seed``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[name](**overrides)
