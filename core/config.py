"""All estimator parameters in one typed config; defaults are the paper's."""

from __future__ import annotations

from dataclasses import dataclass

from core.plain_config import PlainConfig
from core.surface import DEFAULT_N_SURFACE


@dataclass
class EstimatorConfig(PlainConfig):
    """EpiSurfEmb parameters (defaults from the paper and its reference code).

    Sampling (stages 1-3):
        n_mask_samples: u1 draws across all views (5,000).
        n_c_per_u1: object points c drawn from p(c | u1) per u1 (5).
        n_u2_per_c: u2 drawn along the epipolar lines per (u1, c) (5).
        lse_keys: random keys for the softmax denominator at u2 (2,048).
        mask_floor: pixels whose mask probability is below this are never drawn as u2.
    Triplets and Kabsch (stage 4):
        n_triplets: triplets drawn uniformly (125,000).
        n_hypotheses: best triplets by signal-to-noise ratio solved with Kabsch (1,000).
    Scoring (stage 5):
        score_downsample: render and score at 1/3 of the crop resolution.
        score_lse_keys: random keys for the softmax denominator when scoring (0 = all).
        score_chunk: hypotheses rendered at once (bounds memory).
    Refinement (stage 6):
        refine: run multi-view refinement; refine_max_iter: BFGS iterations;
        refine_points: visible surface samples used per view.
    Single-view fallback (one crop):
        sv_n_hypotheses: PnP hypotheses drawn (20,000); sv_n_scored: scored (5,000).
    Other:
        n_surface: surface samples (the paper used ~70,000 for T-LESS).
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
    score_lse_keys: int = 4096
    score_chunk: int = 100
    refine: bool = True
    refine_max_iter: int = 40
    refine_points: int = 1000
    sv_n_hypotheses: int = 20_000
    sv_n_scored: int = 5000
    n_surface: int = DEFAULT_N_SURFACE
    batch_u1: int = 500
    seed: int = 0
