"""Command-line options shared by several subcommands, and small helpers they share."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from episurf_viz import checks


def dataset_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="BOP dataset folder (default: the shipped sample scenes)",
    )
    p.add_argument("--split", default=None, help="split folder (default: test, test_primesense)")


def threads_arg(p: argparse.ArgumentParser, what: str = "") -> None:
    p.add_argument(
        "--threads",
        type=checks.threads,
        default="auto",
        help=f"torch CPU threads, 1 to {checks.THREADS_MAX}, or auto (default): the cores idle "
        "at the start" + what,
    )


def _preset(value: str) -> str:
    """``--preset``'s value, old names mapped to the shown one (``paper`` -> ``reference``)."""
    from core.config import PRESET_ALIASES

    return PRESET_ALIASES.get(value, value)


def preset_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--preset",
        type=_preset,
        choices=("reference", "best", "fast"),
        default="reference",
        help="estimator parameters: reference (default: what the authors' public code "
        "computes; 'paper' is its old name), best (the reference with the deviations that "
        "measurably help: a 1%% mask floor for u2, float64 refinement, bilinear crops) or "
        "fast (best with 20,000 surface samples, an estimated score normaliser, back-face "
        "culling, at most 40 BFGS iterations on 2,000 points per view); see README",
    )


def model_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        default=None,
        help="correspondence model: 'oracle' (from the GT), a checkpoint file (SurfEmb .ckpt or "
        "'episurf-viz train' output), or by default the dataset's correspondence_model.pt "
        "(the sample scenes ship a learned one), else 'oracle'",
    )


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
