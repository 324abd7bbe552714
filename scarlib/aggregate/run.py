"""Running a program on given positions, without any reinforcement learning."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from torch import Tensor

from .engine import AggregateEngine
from .topology import Topology, knn

__all__ = ["run_program"]


def run_program(
    program: Callable[[], Any],
    positions: Tensor,
    rounds: int,
    sensors: dict[str, Tensor] | None = None,
    neighbourhood: Callable[[Tensor], Topology] | None = None,
) -> Any:
    """Run ``program`` for ``rounds`` rounds on fixed ``positions [B, N, 2]``; return the last round's value.

    ``neighbourhood`` maps positions to a :class:`Topology` (default ``knn(k=5)``).

    Example:
        >>> import torch
        >>> from scarlib.aggregate import mid, sense
        >>> from scarlib.aggregate.lib import distance_to
        >>> src = {"source": torch.arange(20)[None] == 0}
        >>> d = run_program(lambda: distance_to(sense("source")), torch.rand(1, 20, 2), 30, sensors=src)
        >>> d.shape, float(d[0, 0])                  # [B, N]; the source is at distance 0 from itself
        (torch.Size([1, 20]), 0.0)
        >>> run_program(lambda: mid() * 2, torch.rand(3, 10, 2), 1)[0].tolist()   # device ids, doubled
        [0, 2, 4, 6, 8, 10, 12, 14, 16, 18]
    """
    topo = (neighbourhood or knn)(positions)
    engine = AggregateEngine(program, positions.shape[0], positions.shape[1], device=positions.device)
    return engine.step(topo, sensors, rounds=rounds)
