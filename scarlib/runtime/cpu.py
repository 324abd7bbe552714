"""Process-wide CPU settings for training and benchmarks: torch threads and the C allocator's reuse policy."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import warnings

import torch

# glibc mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Blocks below this come from the reusable heap instead of fresh mmap pages (glibc's maximum on 64-bit).
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Free heap memory kept for reuse instead of being handed back to the kernel.
TRIM_THRESHOLD = 1024 * 1024 * 1024


def configure_cpu(threads: int = 0) -> int:
    """Set torch's intra-op threads (0: one per core) and make freed activation memory reusable; return threads.

    Why the allocator: a minibatch of 20,000 agent samples allocates ~20 MB activations several times per
    optimizer step. glibc returns such blocks to the kernel on free (mmap, heap trimming), so every step
    page-faults and zero-fills them again; keeping them on the heap lets the next step reuse warm pages (a DQN
    step at BenchMARL's settings on 2 cores: 273 -> 248 ms). A no-op where glibc is not the C library.

    Example::

        configure_cpu(threads=1)   # one torch thread per process when several runs share the cores
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if threads > cores:
        warnings.warn(
            f"threads={threads} is more than the {cores} cores available; torch will oversubscribe them", stacklevel=2
        )
    n = threads or cores
    torch.set_num_threads(n)
    _keep_freed_memory()
    return n


def _keep_freed_memory() -> None:
    path = ctypes.util.find_library("c")
    if path is None:
        return
    try:
        mallopt = ctypes.CDLL(path).mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS, Windows): nothing to tune
        return
    mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
