"""Process-wide settings, applied only by the command-line entry points (never by library code): torch threads,
the C allocator's reuse policy (:func:`configure_cpu`) and the signal policy (:func:`terminate_as_interrupt`)."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import threading
import warnings

from scarlib.stopping import request_stop

__all__ = ["configure_cpu", "terminate_as_interrupt"]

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
    import torch  # here, not at the top: --help and a refused option need no torch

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


def terminate_as_interrupt() -> None:
    """Make SIGTERM (a scheduler's preemption, ``kill``) and Ctrl-C end training and evaluation at the next
    :func:`stop_point` (inside :func:`stops_deferred`; at once elsewhere) with an exception in the main thread,
    so ``finally`` blocks, context managers and the atexit
    hooks run (a training run keeps its last checkpoint and reports how to resume; an evaluation leaves the previous
    one as it was; open recordings end as incomplete with their footer) instead of the process dying at once, or an
    exception landing in the middle of a library call (Python's own Ctrl-C), which can leave torch or tensordict
    objects half-updated. A second Ctrl-C interrupts at once. A signal that is ignored stays ignored.

    Example::

        terminate_as_interrupt()   # in a console entry point, before the command runs
    """
    if threading.current_thread() is not threading.main_thread():
        return  # handlers can be installed only from the main thread
    for signum in (signal.SIGTERM, signal.SIGINT):
        if signal.getsignal(signum) in (signal.SIG_DFL, signal.default_int_handler):
            signal.signal(signum, request_stop)
