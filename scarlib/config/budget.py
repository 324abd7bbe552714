"""Sizes checked before any allocation: a lower bound of the memory a configuration needs, against what the
machine has free. A typo such as ``task.n_agents=100000000`` is refused in one line instead of taking the machine."""

from __future__ import annotations

from pathlib import Path
from typing import Any

#: Bytes of one agent in one environment that every task holds at least: positions and velocities (4 floats),
#: and per neighbour an index (int64), a distance (float32) and a mask (bool).
AGENT_BYTES, NEIGHBOUR_BYTES = 16, 13


def available_memory() -> int:
    """Bytes this process may still allocate: the machine's available memory, capped by a cgroup limit."""
    import psutil

    free = int(psutil.virtual_memory().available)
    limit = Path("/sys/fs/cgroup/memory.max")
    try:
        text = limit.read_text().strip()
        used = int(Path("/sys/fs/cgroup/memory.current").read_text())
    except (OSError, ValueError):
        return free
    return min(free, int(text) - used) if text.isdigit() else free


def memory_needed(cfg: Any) -> int:
    """A lower bound, in bytes, of what training ``cfg`` allocates: the training and evaluation environments'
    agents and neighbour lists, and one collected batch (observation and next observation of every agent-step,
    at least two coordinates per neighbour).

    Example::

        memory_needed(compose_config(["experiment=tiny"]))   # a few hundred kB
    """
    t, n = cfg.trainer, int(cfg.task.n_agents)
    k = int(cfg.task.get("k") or 1)
    obs = 2 * k
    envs = (int(t.num_envs) + int(t.eval_envs)) * n * (AGENT_BYTES + k * NEIGHBOUR_BYTES + 4 * obs)
    batch = int(t.frames_per_batch) * n * (2 * 4 * obs + 16)
    return envs + batch


def check_memory(cfg: Any) -> None:
    """Refuse, naming the keys, a configuration whose lower-bound size exceeds the memory free now."""
    need, free = memory_needed(cfg), available_memory()
    if need > free:
        t = cfg.trainer
        raise ValueError(
            f"this configuration needs about {need / 2**30:.1f} GiB or more (task.n_agents={cfg.task.n_agents} "
            f"agents in trainer.num_envs={t.num_envs} + trainer.eval_envs={t.eval_envs} environments, "
            f"trainer.frames_per_batch={t.frames_per_batch}), more than the {free / 2**30:.1f} GiB free here; "
            "lower task.n_agents, trainer.num_envs or trainer.frames_per_batch"
        )
