"""Process-wide malloc settings for big, short-lived CPU tensors (glibc only).

glibc serves every block above a threshold (dynamic, at most 32 MiB) with its own ``mmap`` and
returns it to the system on free, so each new tensor of that size is backed by fresh pages, and
the first write to every 4 KiB page is a page fault that also zeroes it. The estimator's
batched stages allocate and drop many such tensors (a batch of 500 correspondence
distributions over 20,000 surface samples is 40 MB), and on a 2-core CPU those faults were
a third of stages 2-3 (sampling 0.78 s -> 0.50 s with the settings below).

:func:`keep_freed_memory` makes malloc take big blocks from the heap and keep freed memory for
reuse (what tcmalloc/jemalloc, which PyTorch recommends on CPU, do by design). The price is that
the process keeps its high-water mark of memory until it exits. It is a process setting, so the
library never applies it by itself: the command line does, once, at start (and each evaluation
worker process).
"""

from __future__ import annotations

import ctypes
import os

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_MAX = -4
_INT_MAX = 2**31 - 1
_TOP_PAD = 512 << 20

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Serve big blocks from the heap and never trim it (glibc ``mallopt``); idempotent.

    Returns:
        True when all three settings took effect; False off glibc (macOS, Windows, musl), where
        nothing changes.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc"):
            return False
        mallopt = ctypes.CDLL(None).mallopt  # the process's own C library
    except (ValueError, OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    _applied = all(
        mallopt(param, value)
        for param, value in (
            (_M_MMAP_MAX, 0),  # no block gets its own mapping
            (_M_TRIM_THRESHOLD, _INT_MAX),  # freed memory stays for reuse
            (_M_TOP_PAD, _TOP_PAD),  # the heap grows in big steps
        )
    )
    return _applied
