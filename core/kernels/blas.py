"""Matrix products that round the same on any CPU thread count.

MKL's ``sgemm`` (torch's CPU matrix product) splits the output among its threads and computes
the edges of each thread's share with other micro-kernels, so one product of float32 matrices
can round differently on 1, 2 and 4 threads: of 2,688 products of the estimator's shapes
(queries x keys, E = 12 or 128), 84 differed between 1 and 2-4 threads, e.g. every ``(5..11,
E) @ (E, N)``; MKL's reproducibility modes (``MKL_CBWR``, ``STRICT`` included) made it worse
here (738). An estimate built on them then differed by up to 2e-3 in its final pose between 1
and 2 threads. Every other torch op the estimator runs gives the same bits on any thread count
(elementwise ops; reductions with more than one output; scatter-min of integer keys), and
reductions to one number over >= 32,768 elements, which do not (torch splits them by thread),
are not used on its paths.

So the estimator's float matrix products run on one BLAS thread: :func:`serial_blas` calls a
function with torch's thread count at 1 (the ops around the call keep every thread) and
restores it. The cost, measured on 2 cores (scene 000001, paper settings): ~5-10
% of an estimate on 2 threads, which was 1.15-1.25x faster than on 1 thread. On other devices
the products are left as they are.

The thread count is a process setting, so concurrent callers are serialised by a lock; any
other torch op that runs in another Python thread meanwhile runs on one thread too, which
changes its speed, never its result.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, TypeVar

import torch

_LOCK = threading.RLock()
T = TypeVar("T")


def swap_thread_count(n: int) -> int:
    """Set torch's thread count to ``n`` (>= 1) between products: under :func:`serial_blas`'s
    lock, so never while another Python thread's product runs on its one thread. Returns the
    count before (:func:`core.kernels.parallel.map_blocks` sets 1 for its blocks, then this)."""
    with _LOCK:
        before = torch.get_num_threads()
        torch.set_num_threads(n)
        return before


def serial_blas(device: torch.device | str | None, fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` with its matrix products of ``device`` (the CPU; None = the CPU) on one
    thread: torch's thread count is 1 for the call, under the lock, and restored after.

    A call, not a context manager, so that the lock is taken by a ``with`` statement of this
    frame: a generator context manager interrupted by a signal (KeyboardInterrupt) just as its
    ``__enter__`` returns keeps the lock for as long as the exception lives, and a product on
    another thread then waits for it (CPython's ``with`` is not signal-safe there).
    """
    if device is not None and torch.device(device).type != "cpu":
        return fn(*args)
    with _LOCK:
        n = torch.get_num_threads()
        if n == 1:
            return fn(*args)
        try:
            torch.set_num_threads(1)
            return fn(*args)
        finally:
            torch.set_num_threads(n)


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` (any shapes :func:`torch.matmul` takes), the same bits on any thread count."""
    return serial_blas(a.device, torch.matmul, a, b)


def einsum(equation: str, *operands: torch.Tensor) -> torch.Tensor:
    """:func:`torch.einsum`, the same bits on any thread count."""
    return serial_blas(operands[0].device, torch.einsum, equation, *operands)
