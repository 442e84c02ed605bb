"""Independent blocks of work on the process's torch threads, as Python threads.

- :func:`run_rows`: the kernels of :mod:`core.kernels` are single-threaded loops over
  independent rows (a hypothesis's z-buffer or correspondence sum, a u1's line draws) that
  release the GIL (``nogil=True``); it runs one over ``[0, n)`` in up to
  ``torch.get_num_threads()`` contiguous blocks at once.
- :func:`map_blocks`: a loop of torch ops over blocks (a normaliser's blocks of rows, stages
  2-3's batches of u1s) with each block on one Python thread and every op on one intra-op
  thread. The ops of such loops take ~0.1 ms each, where torch's intra-op threads spend much
  of their time meeting at the end of every op, and a descheduled one stalls the others
  (docs/performance.md, "Busy machines"); the float matrix products, on one thread anyway,
  take turns behind :func:`core.kernels.blas.serial_blas`'s lock (short: the exponentials
  and sums between them run side by side).

In both the calling thread takes the first share and a shared thread pool the others. Each
block is computed by the same code on the same inputs (the same shapes: the blocks are the
caller's) whichever thread runs it, and every op the estimator runs gives the same bits on any
intra-op thread count, so results are the same bit for bit on any thread count (the
estimator's thread-count independence, docs/performance.md).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

from core.kernels.blas import swap_thread_count

__all__ = ["map_blocks", "row_blocks", "run_rows"]

T = TypeVar("T")
R = TypeVar("R")

_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_pool_owner = (-1, 0)  # (pid, workers) of _pool: a forked child or a larger count makes anew


def row_blocks(n: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous ``(start, stop)`` blocks covering ``[0, n)``, sizes differing by at
    most one (the first ones larger); fewer blocks when ``n < parts`` (none for ``n = 0``)."""
    if n < 0 or parts < 1:
        raise ValueError(f"row_blocks needs n >= 0 and parts >= 1, got n={n}, parts={parts}")
    parts = min(parts, n)
    base, extra = divmod(n, parts) if parts else (0, 0)
    out, a = [], 0
    for p in range(parts):
        b = a + base + (p < extra)
        out.append((a, b))
        a = b
    return out


def _executor(workers: int) -> ThreadPoolExecutor:
    """The shared pool with at least ``workers`` threads (made anew after a fork: a forked
    child has none of its parent's threads)."""
    global _pool, _pool_owner
    with _lock:
        pid = os.getpid()
        if _pool is None or _pool_owner[0] != pid or _pool_owner[1] < workers:
            if _pool is not None and _pool_owner[0] == pid:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="episurf-kernel")
            _pool_owner = (pid, workers)
        return _pool


def run_rows(
    n: int, run: Callable[[int, int], None], threads: int | None = None, min_rows: int = 1
) -> None:
    """Call ``run(start, stop)`` on blocks of ``[0, n)`` concurrently, one per thread.

    Args:
        n: rows.
        run: computes rows ``start`` to ``stop - 1`` (writing its own outputs); it must not
            depend on the blocking, and should release the GIL (a ``nogil`` numba kernel).
        threads: blocks at most (default ``torch.get_num_threads()``, the process's setting).
        min_rows: rows per block at least (below that, fewer blocks: a thread's start costs
            ~50 us).

    The first exception of a block is raised once all blocks have ended; an interrupt of the
    calling thread is raised at once.
    """
    threads = torch.get_num_threads() if threads is None else threads
    parts = max(1, min(threads, n // max(min_rows, 1)))
    if parts == 1:
        if n:
            run(0, n)
        return
    blocks = row_blocks(n, parts)
    futures = [_executor(parts - 1).submit(run, a, b) for a, b in blocks[1:]]
    try:
        run(*blocks[0])
    except Exception:
        for f in futures:
            f.exception()
        raise
    # an interrupt (KeyboardInterrupt, SystemExit) leaves at once: the other blocks end on
    # their own, and one of them may wait for a lock that the interrupted frames hold until
    # the exception is gone (see core.kernels.blas.serial_blas)
    errors = [f.exception() for f in futures]
    for e in errors:
        if e is not None:
            raise e


def map_blocks(fn: Callable[[T], R], blocks: Sequence[T], cpu: bool = True) -> list[R]:
    """``[fn(b) for b in blocks]``, the blocks shared among ``torch.get_num_threads()`` Python
    threads (contiguous runs of blocks, one run per thread) while torch runs every op on one
    intra-op thread; the thread count is restored afterwards.

    ``fn`` must depend on its block only (torch ops release the GIL; its Python overhead
    runs one thread at a time). With one thread, one block, or ``cpu=False`` (blocks of
    another device's tensors: queued on the device anyway), it runs here as the plain loop.
    The first exception of a run is raised once all runs have ended.
    """
    threads = torch.get_num_threads()
    parts = min(threads, len(blocks)) if cpu else 1
    if parts <= 1:
        return [fn(b) for b in blocks]
    out: list = [None] * len(blocks)
    stop = threading.Event()  # set when the caller is interrupted: the other runs end early

    def run(a: int, b: int) -> None:
        for i in range(a, b):
            if stop.is_set():
                return
            out[i] = fn(blocks[i])

    before = swap_thread_count(1)
    try:
        run_rows(len(blocks), run, threads=parts)
    except BaseException:
        stop.set()
        raise
    finally:
        swap_thread_count(before)
    return out
