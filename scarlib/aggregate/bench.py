"""Benchmark of the engine: gradient rounds per second (``scarlib-bench aggregate``)."""

from __future__ import annotations

import time
from typing import Any

import torch

from .engine import AggregateEngine
from .lib import distance_to
from .primitives import sense
from .topology import knn

__all__ = ["bench_gradient"]


def bench_gradient(
    n: int = 1000, num_envs: int = 64, rounds: int = 100, k: int = 5, warmup: int = 10
) -> dict:
    """Time ``rounds`` gradient rounds (topology built once, random positions, fixed seed); sets nothing
    global.

    Example:
        >>> r = bench_gradient(n=1000, num_envs=64)
        >>> r["device_rounds_per_s"]                # devices x rounds per second
        >>> r["round_ms"]
    """
    gen = torch.Generator().manual_seed(0)
    positions = torch.rand(num_envs, n, 2, generator=gen) * (n**0.5 / 10)
    topo = knn(positions, k=k)
    sensors = {"source": torch.arange(n).expand(num_envs, n) == 0}
    engine = AggregateEngine(lambda: distance_to(sense("source")), num_envs, n)
    engine.step(topo, sensors, rounds=warmup)
    start = time.perf_counter()
    out: Any = engine.step(topo, sensors, rounds=rounds)
    elapsed = time.perf_counter() - start
    assert out.shape == (num_envs, n)
    return {
        "bench": "aggregate",
        "n_agents": n,
        "num_envs": num_envs,
        "rounds": rounds,
        "k": k,
        "device_rounds_per_s": num_envs * n * rounds / elapsed,
        "round_ms": 1000.0 * elapsed / rounds,
    }
