"""Inverse-CDF sampling against a float64 reference, and the allocator setting's effect."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from core.sampling import sample_inverse_cdf


def reference_inverse_cdf(logits: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The smallest i with cumsum(p)[i] > u * sum(p), in float64 (p = exp(logits - max))."""
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    c = np.cumsum(p, axis=1)
    return np.stack([np.searchsorted(c[b], u[b] * c[b, -1], side="right") for b in range(len(p))])


@pytest.mark.parametrize("n", [7, 128, 1000, 1024, 20_000])
def test_inverse_cdf_matches_reference(n: int) -> None:
    g = torch.Generator().manual_seed(n)
    logits = torch.randn(64, n, generator=g, dtype=torch.float64) * 3
    u = torch.rand(64, 9, generator=g, dtype=torch.float64)
    idx, valid = sample_inverse_cdf(logits, u, finite=True)
    assert valid.all()
    ref = reference_inverse_cdf(logits.numpy(), u.numpy())
    # two-level sums round differently from one long cumsum: a draw may move to a neighbour
    # only where u lands within rounding of a CDF step
    assert (idx.numpy() == ref).mean() > 0.99
    assert np.abs(idx.numpy() - ref).max() <= 1
    assert idx.min() >= 0 and idx.max() < n


def test_many_draws_per_row_search_one_cdf_with_the_same_draws() -> None:
    """With at least as many draws as entries (the single-view pixels) a row's CDF is
    searched whole: the draws of the two-level path (the same uniforms in small batches)
    and of the float64 reference."""
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 5476, generator=g, dtype=torch.float64) * 3
    logits[:, :100] = float("-inf")
    u = torch.rand(2, 20_000, generator=g, dtype=torch.float64)
    whole, valid = sample_inverse_cdf(logits, u)
    assert valid.all()
    batches = torch.cat([sample_inverse_cdf(logits, c)[0] for c in u.split(5000, dim=1)], 1)
    assert torch.equal(whole, batches)
    assert np.array_equal(whole.numpy(), reference_inverse_cdf(logits.numpy(), u.numpy()))
    assert whole.min() >= 100


def test_excluded_entries_are_never_drawn_and_empty_rows_are_flagged() -> None:
    n = 1000  # 7 full blocks of 128 and a tail of 104
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, n, generator=g)
    logits[0, ::2] = float("-inf")
    logits[1, :-5] = float("-inf")  # only the last 5 entries (in the tail block) remain
    logits[2] = float("-inf")
    u = torch.rand(3, 2000, generator=g)
    idx, valid = sample_inverse_cdf(logits, u)
    assert valid.tolist() == [True, True, False]
    assert (idx[0] % 2 == 1).all()
    assert (idx[1] >= n - 5).all() and len(idx[1].unique()) == 5


def test_draw_frequencies_follow_the_probabilities() -> None:
    n = 300  # two full blocks and a tail
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(1, n, generator=g)
    u = torch.rand(1, 200_000, generator=g)
    idx, _ = sample_inverse_cdf(logits, u, finite=True)
    freq = torch.bincount(idx[0], minlength=n).double() / u.shape[1]
    p = torch.softmax(logits[0].double(), 0)
    assert torch.allclose(freq, p, atol=5 * float(p.max() / u.shape[1]) ** 0.5)


FAULTS = """
import resource, sys, torch
if sys.argv[1] == "on":
    from core.allocator import keep_freed_memory
    assert keep_freed_memory() and keep_freed_memory()
x = torch.randn(500, 20_000)  # 40 MB, like a batch of correspondence distributions
y = x * 2; del y
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    y = x * 2; del y
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 20)
"""


@pytest.mark.skipif(sys.platform != "linux", reason="glibc malloc settings")
def test_keep_freed_memory_reuses_big_blocks() -> None:
    """Big temporaries come from reused heap memory: far fewer page faults per allocation."""

    def faults(mode: str) -> float:
        out = subprocess.run(
            [sys.executable, "-c", FAULTS, mode], capture_output=True, text=True, check=True
        )
        return float(out.stdout.split()[-1])

    off, on = faults("off"), faults("on")
    assert off > 5000  # a fresh mapping per 40 MB tensor: ~9,800 pages touched
    assert on < off / 2
