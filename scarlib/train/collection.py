"""How a training run collects: in its own process, in worker processes, or in Ray actors.

``trainer.collector_workers`` sets how many collectors step the run's ``num_envs`` environments (each steps
``num_envs / workers`` of them, seeded ``seed * 1000 + w``) and ``trainer.collector_backend`` where they run:

- one worker: TorchRL's :class:`~torchrl.collectors.Collector` in the trainer's process (the backend is not used);
- ``multiprocessing``: TorchRL's :class:`~torchrl.collectors.MultiSyncCollector`, one process per worker;
- ``ray``: TorchRL's :class:`~torchrl.collectors.distributed.RayCollector`, one Ray actor per worker, on the
  cluster at ``trainer.ray_address`` (null: a Ray started for the run, or the one ``RAY_ADDRESS`` names).

Every backend yields the same batch, the workers' ``[num_envs / W, T]`` batches concatenated along the
environment dimension in worker order, and with the same seeds a Ray run repeats a ``multiprocessing`` run with
as many workers exactly (tested).
"""

from __future__ import annotations

import functools
import os
import random
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase, ExplorationType

from scarlib.algorithms.base import memory_size
from scarlib.config.build import build_env
from scarlib.train.loopback_ray import LOOPBACK_DIR_ENV, LoopbackRayCluster


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def worker_env(task_cfg: Any, observation_cfg: Any, num_envs: int, seed: int, device: str, memory: int = 0) -> EnvBase:
    """A collector worker's environments, built in the worker process, whose random generators (the policy's
    exploration draws from them) are seeded here: collection is reproducible run to run."""
    seed_everything(seed)
    return build_env(task_cfg, observation_cfg, num_envs, seed=seed, device=device, memory=memory)


class RayCollection:
    """TorchRL's ``RayCollector`` (synchronous: every actor collects its share each iteration) whose batches are
    laid out as the other backends': ``[W, B/W, T]`` concatenated to ``[B, T]``.

    With no address, ``scarlib-train`` has prepared a private single-node cluster on 127.0.0.1 (token auth on):
    it is started here and stopped at :meth:`shutdown`. Elsewhere (the Python API, a sweep) Ray starts its own
    runtime, whose services listen on every interface; a cluster the user names stays up.

    Example::

        collection = RayCollection(makers, policy, address=None, frames_per_batch=800, total_frames=8000)
        for batch in collection: ...          # [num_envs, T]
        collection.shutdown()
    """

    def __init__(self, makers: list, policy: TensorDictModuleBase, address: str | None, **collector: Any) -> None:
        from torchrl.collectors.distributed import RayCollector  # validate_config names the extra if Ray is missing

        self.cluster: LoopbackRayCluster | None = None
        if address is None and os.environ.get(LOOPBACK_DIR_ENV) and not os.environ.get("RAY_ADDRESS"):
            # scarlib-train prepared a private cluster on 127.0.0.1 (prepare_loopback_ray): start it, join it
            self.cluster = LoopbackRayCluster(Path(os.environ[LOOPBACK_DIR_ENV]), num_cpus=len(makers))
            self.cluster.start()
            address = self.cluster.address

        self.collector = RayCollector(
            makers,
            policy,
            num_collectors=len(makers),
            sync=True,
            # one CPU each and no GPU: on a CPU-only cluster TorchRL's default GPU share leaves actors unplaced
            remote_configs={"num_cpus": 1, "num_gpus": 0},
            ray_init_config={
                "address": address,
                "include_dashboard": False,
                "log_to_driver": False,  # the actors' start-up prints stay in Ray's logs
            },
            collector_kwargs={"auto_register_policy_transforms": False},
            **collector,
        )

    def __iter__(self) -> Iterator[TensorDictBase]:
        for stacked in self.collector:
            yield torch.cat(list(stacked.unbind(0)), 0)  # [W, B/W, T] -> [B, T], worker 0's envs first

    def update_policy_weights_(self) -> None:
        self.collector.update_policy_weights_()

    def shutdown(self) -> None:
        try:
            self.collector.shutdown()
        finally:
            if self.cluster is not None:
                self.cluster.stop()
                shutil.rmtree(self.cluster.tmp, ignore_errors=True)  # its session files and token
                self.cluster = None


def collects_in_process(trainer_cfg: Any) -> bool:
    """Whether the run collects in its own process (one worker, not through Ray): then nothing but the process
    itself holds the collection, and a signal may end it without unwinding."""
    return int(trainer_cfg.collector_workers) == 1 and trainer_cfg.collector_backend != "ray"


def build_collector(
    cfg: Any, env: EnvBase, policy: TensorDictModuleBase, remaining_iterations: int
) -> Collector | MultiSyncCollector | RayCollection:
    """The run's collector (see the module docstring), for ``remaining_iterations`` iterations of
    ``trainer.frames_per_batch`` frames; ``env`` is the trainer's own (used with one worker)."""
    t = cfg.trainer
    common: dict[str, Any] = dict(
        frames_per_batch=t.frames_per_batch,
        total_frames=t.frames_per_batch * remaining_iterations,
        device=cfg.device,
        exploration_type=ExplorationType.RANDOM,
        trust_policy=True,
    )
    workers = int(t.collector_workers)
    if collects_in_process(t):
        # feed-forward policies need no InitTracker
        return Collector(env, policy, auto_register_policy_transforms=False, **common)
    makers = [
        functools.partial(
            worker_env,
            cfg.task,
            cfg.observation,
            t.num_envs // workers,
            int(cfg.seed) * 1000 + w,
            cfg.device,
            memory_size(cfg.model),
        )
        for w in range(workers)
    ]
    if t.collector_backend == "ray":
        return RayCollection(makers, policy, t.ray_address, **common)
    return MultiSyncCollector(
        makers, policy, cat_results=0, num_threads=1, auto_register_policy_transforms=False, **common
    )
