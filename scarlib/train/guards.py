"""What can stop a training run, said in one line: non-finite numbers, a dead collector worker, a full disk."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torchrl.collectors import MultiSyncCollector
from torchrl.envs import ExplorationType

from scarlib.algorithms.base import NumericError
from scarlib.runs.checkpoint import StorageError
from scarlib.train.collection import RayCollection
from scarlib.train.collector_state import CollectorStateError, pending_observation

if TYPE_CHECKING:
    from scarlib.train.trainer import Trainer


class CollectorError(RuntimeError):
    """A collector worker (a process or a Ray actor) died or failed: the run stops, its last checkpoint kept."""


class RunFinished(RuntimeError):
    """Resuming a run that already reached ``trainer.iterations``: nothing to do (the message says how to extend)."""


def check_finite(row: dict[str, Any], iteration: int, kept: str) -> None:
    """A :class:`NumericError` naming the first non-finite value of the iteration's row."""
    for key, value in row.items():
        if isinstance(value, float) and not np.isfinite(value):
            raise NumericError(
                f"{key}={value} at iteration {iteration}: a non-finite value reached a loss or metric; "
                f"the run stopped and {kept}"
            )


def batches(trainer: Trainer, collector: Any) -> Iterator[tuple[Any, float]]:
    """The collector's batches; a collection that fails because the policy's outputs went non-finite (a
    huge ``lr`` gives finite but enormous weights) is reported as a :class:`NumericError`."""
    batches = iter(collector)
    while True:
        tick = time.perf_counter()
        try:
            batch = next(batches)
        except StopIteration:
            return
        except (RuntimeError, ValueError) as err:
            if trainer.iteration > 0:
                raise_if_non_finite(trainer, collector, err, "collection")
            raise_if_worker_died(trainer, collector, err)
            raise
        except Exception as err:  # Ray's ActorDiedError and kin
            raise_if_worker_died(trainer, collector, err)
            raise
        yield batch, time.perf_counter() - tick


def raise_if_worker_died(trainer: Trainer, collector: Any, err: Exception) -> None:
    """A collection in workers that fails: a worker process or Ray actor died or raised (one line, the run's
    checkpoint kept)."""
    if isinstance(collector, (MultiSyncCollector, RayCollection)):
        first = (str(err).strip().splitlines() or [""])[0][:200]
        raise CollectorError(
            f"a collector worker stopped during iteration {trainer.iteration + 1} ({type(err).__name__}: {first}); "
            f"the run stopped and {trainer.kept()}"
        ) from err


def raise_if_non_finite(trainer: Trainer, collector: Any, err: Exception, stage: str) -> None:
    """Turn a failure inside torch into a :class:`NumericError` when the policy's outputs are non-finite."""
    from torchrl.envs.utils import set_exploration_type

    try:
        td = pending_observation(collector)
    except CollectorStateError:  # the failure left the collector without a pending step: not a numeric one
        return
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = trainer.algorithm.collection_policy(td)
    leaves = out.values(include_nested=True, leaves_only=True)
    if all(bool(torch.isfinite(v).all()) for v in leaves if v.is_floating_point()):
        return
    raise NumericError(
        f"the policy's outputs are non-finite at iteration {trainer.iteration} ({stage} failed: "
        f"{str(err).splitlines()[0]}); the run stopped and {trainer.kept()}"
    ) from None


def check_space(run_dir: Path, last_checkpoint: Path | None) -> None:
    """Before a resume rewrites anything: room for the next checkpoint, which is larger than the last one while
    the replay buffer fills (1.5 times the last, plus 1 MiB for the metrics and logs)."""
    need = int(1.5 * last_checkpoint.stat().st_size) + 2**20 if last_checkpoint is not None else 0
    free = shutil.disk_usage(run_dir).free
    if free < need:
        raise StorageError(
            errno.ENOSPC,
            f"{os.strerror(errno.ENOSPC)}: {free} bytes free, a checkpoint needs {need}; nothing was changed",
            str(run_dir),
        )


@contextlib.contextmanager
def workers_watched(trainer: Trainer, collector: Any) -> Iterator[None]:
    """Around a call that waits on the collector's worker processes (the weight update waits for each worker's
    acknowledgement, with no time limit): a worker that is dead, or dies meanwhile, ends the wait with a
    :class:`CollectorError` instead of a hang (a watcher thread signals the main thread with SIGUSR1)."""
    procs = list(getattr(collector, "procs", None) or [])
    if not procs or threading.current_thread() is not threading.main_thread():
        yield
        return

    def stopped() -> CollectorError:
        codes = [p.exitcode for p in procs]
        return CollectorError(
            f"a collector worker stopped during iteration {trainer.iteration} (exit codes {codes}); "
            f"the run stopped and {trainer.kept()}"
        )

    if any(p.exitcode is not None for p in procs):
        raise stopped()

    def on_signal(signum: int, frame: Any) -> None:
        raise stopped()

    done = threading.Event()

    def watch() -> None:
        while not done.wait(0.25):
            if any(p.exitcode is not None for p in procs):
                os.kill(os.getpid(), signal.SIGUSR1)
                return

    previous = signal.signal(signal.SIGUSR1, on_signal)
    watcher = threading.Thread(target=watch, name="scarlib-worker-watch", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        done.set()
        watcher.join()
        signal.signal(signal.SIGUSR1, previous)
