"""Numerics that avoid a CPU slow path.

On x86 CPUs ``exp`` of arguments below about -87.3 (results that underflow
float32) runs ~25x slower than for ordinary arguments. Sharp correspondence
distributions produce such arguments for almost every key, so exponentials of
max-shifted log-probabilities are clamped at ``EXP_FLOOR`` first: an entry
then contributes ``exp(-80) ~ 2e-35`` instead of 0, far below float32
resolution of any sum it enters.
"""

from __future__ import annotations

import torch

EXP_FLOOR = -80.0


def _max(x: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The max along ``dim`` (keepdim), and the same with non-finite maxima replaced by 0 (a
    safe shift)."""
    m = x.amax(dim=dim, keepdim=True)
    return m, torch.where(torch.isfinite(m), m, torch.zeros_like(m))


def exp_shifted(
    x: torch.Tensor, dim: int = -1, exact_zeros: bool = True, unshifted: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``exp(x - max(x))`` along ``dim`` (clamped below), and the max (keepdim).

    With ``exact_zeros``, entries that are -inf (excluded) give exactly 0; rows whose max
    is -inf give zeros and a max of -inf. ``unshifted``: a bool per row (``x``'s shape
    without ``dim``), rows exponentiated as ``exp(x)`` (the caller bounds them: no overflow,
    no slow path), the same values as alone.
    """
    m, safe_m = _max(x, dim)
    if unshifted is not None:
        safe_m = torch.where(unshifted.unsqueeze(dim), 0.0, safe_m)
    e = (x - safe_m).clamp_min_(EXP_FLOOR).exp_()
    return (e.masked_fill_(x == float("-inf"), 0.0) if exact_zeros else e), m


def logsumexp(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """``log sum exp(x)`` along ``dim`` (as ``torch.logsumexp``, without the slow path)."""
    e, m = exp_shifted(x, dim, exact_zeros=False)
    return (m + e.sum(dim=dim, keepdim=True).log()).squeeze(dim)


def logsumexp_(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """:func:`logsumexp`, overwriting ``x`` with its shifted exponentials (no temporaries;
    the same numbers)."""
    m, safe_m = _max(x, dim)
    e = x.sub_(safe_m).clamp_min_(EXP_FLOOR).exp_()
    return (m + e.sum(dim=dim, keepdim=True).log()).squeeze(dim)
