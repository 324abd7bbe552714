"""The aggregate standard library (G, C, S, T blocks and friends), written only with the field-calculus primitives.

All blocks are self-stabilising: under a constant topology and constant inputs they converge to a value that does
not depend on their history (``rep`` state), only on the inputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .field import NbrField
from .primitives import (
    all_hood, any_hood, argmin_hood, max_hood, mid, min_hood, mux, nbr, nbr_range, nbr_vector, reify_hood, rep,
    sum_hood,
)

__all__ = [
    "hop_metric", "distance_to", "gradient", "broadcast", "collect", "elect_leaders", "timer", "decay", "dilate",
    "channel", "sorted_neighbour_vectors", "direction_to",
]

INF = math.inf
Metric = Callable[[], NbrField]


def hop_metric() -> NbrField:
    """A metric of 1 per edge (so ``distance_to`` gives hop counts).

    Example:
        >>> distance_to(src, metric=hop_metric)   # BFS depth
        >>> broadcast(src, x, metric=hop_metric)
        >>> elect_leaders(3, metric=hop_metric)
    """
    return 0.0 * nbr_range() + 1.0


def distance_to(source: Tensor, metric: Metric = nbr_range) -> Tensor:
    """Gradient: shortest-path distance to the nearest ``source`` device (+inf where none is reachable).

    Example:
        >>> d = distance_to(sense("source"))       # [B, N]
        >>> hops = distance_to(src, hop_metric)
        >>> near = distance_to(src) < 0.3
    """
    return rep(INF, lambda d: mux(source, 0.0, min_hood(nbr(d) + metric())))


gradient = distance_to


def broadcast(source: Tensor, value: Any, metric: Metric = nbr_range) -> Tensor:
    """G: the ``value`` of the nearest source, spread along the gradient (zeros where no source is reachable).

    Example:
        >>> broadcast(sense("leader"), mid())      # every device learns its nearest leader's id
        >>> broadcast(src, sense("temperature"))
        >>> broadcast(src, pos, metric=hop_metric) # works for vector fields too
    """

    def step(state: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        d, v = state
        nd = nbr(d) + metric()
        return mux(source, 0.0, min_hood(nd)), mux(source, value, nbr(v)[argmin_hood(nd)])

    return rep((INF, value), step)[1]


_COLLECT_OPS: dict[str, tuple[Callable[..., Tensor], Callable[[Tensor, Tensor], Tensor], Any]] = {
    "sum": (sum_hood, torch.add, 0),
    "max": (max_hood, torch.maximum, -INF),
    "min": (min_hood, torch.minimum, INF),
    "any": (any_hood, torch.logical_or, False),
    "all": (all_hood, torch.logical_and, True),
}


def collect(potential: Tensor, local: Any, op: str = "sum") -> Tensor:
    """C: accumulate ``local`` down the ``potential`` toward its minimum (the source); exact at the tree's root.

    Each device's parent is its neighbour with the smallest potential, if smaller than its own; a device
    combines its ``local`` with its children's accumulated values. Needs a symmetric topology (a child must be
    among its parent's neighbours), e.g. ``knn(..., symmetric=True)`` or ``radius``.

    Example:
        >>> count = collect(distance_to(src), 1)           # at the source: size of its connected component
        >>> total = collect(distance_to(src), sense("x"))
        >>> hottest = collect(distance_to(src), temp, op="max")
    """
    fold, combine, identity = _COLLECT_OPS[op]
    np_ = nbr(potential)
    ix = argmin_hood(np_)
    parent = mux(ix.valid & (np_[ix] < potential), nbr(mid())[ix], -1)
    children = nbr(parent) == mid()
    return rep(local, lambda v: combine(local, fold(mux(children, nbr(v), identity))))


def _default_priority() -> Tensor:
    """A deterministic pseudo-random priority per device, unique for ids < 2**32 (odd multiplier mod 2**32)."""
    return ((mid() * 2654435761) % 4294967296).double()


def _best(d: Tensor, key: Tensor) -> tuple[Tensor, Tensor]:
    """Smallest ``d`` per device and, among the candidates reaching it, the largest ``key`` (-inf if none)."""
    m = d.amin(-1)
    k = torch.where((d == m[..., None]) & (d < INF), key, -INF).amax(-1)
    return m, k


def _two_nearest_sources(source: Tensor, key: Tensor, metric: Metric, bound: float) -> tuple[Tensor, ...]:
    """Distance and key of the nearest and second-nearest distinct sources closer than ``bound``.

    Top-2 propagation is exact: every device on a shortest path to the i-th nearest source has it among its own
    two nearest. Entries at distance >= ``bound`` are dropped, so stale information dies out.
    """
    none = torch.full_like(key, -INF)

    def step(s: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        d1, k1, d2, k2 = s
        w = metric()
        cand_d = torch.cat(
            [mux(source, 0.0, INF)[..., None], reify_hood(nbr(d1) + w, INF), reify_hood(nbr(d2) + w, INF)], -1
        )
        cand_k = torch.cat([key[..., None], reify_hood(nbr(k1), -INF), reify_hood(nbr(k2), -INF)], -1)
        cand_d = mux(cand_d < bound, cand_d, INF)
        d1, k1 = _best(cand_d, cand_k)
        d2, k2 = _best(mux(cand_k == k1[..., None], INF, cand_d), cand_k)
        return d1, k1, d2, k2

    return rep((INF, none, INF, none), step)


def elect_leaders(grain: float, metric: Metric = nbr_range, priority: Tensor | None = None) -> Tensor:
    """S: sparse choice. Returns a bool field of leaders.

    Rule: a device is a leader unless the nearest *other* leader is closer than ``grain`` and has a higher
    priority. Guarantee (at convergence, constant topology, unique priorities, no exact distance ties): leaders are
    pairwise at shortest-path distance >= ``grain``, and every device is at distance < ``grain`` from a leader
    (itself included), i.e. a maximal ``grain``-independent set. ``priority`` defaults to a hash of the id.

    Example:
        >>> leaders = elect_leaders(0.5)
        >>> region = broadcast(leaders, mid())    # each device's leader id
        >>> elect_leaders(3, metric=hop_metric)
    """
    key = _default_priority() if priority is None else priority.double()

    def step(leader: Tensor) -> Tensor:
        d1, k1, d2, k2 = _two_nearest_sources(leader, key, metric, grain)
        mine = k1 == key
        other_d, other_k = mux(mine, d2, d1), mux(mine, k2, k1)
        return ~((other_d < grain) & (other_k > key))

    return rep(True, step)


def decay(value: Any, rate: float) -> Tensor:
    """T: starts at ``value`` and decreases by ``rate`` per round, floored at 0 (``value - rate * rounds``).

    Example:
        >>> decay(10.0, 0.5)                       # 9.5, 9.0, ... 0.0
        >>> alive = decay(5.0, 1.0) > 0
        >>> decay(sense("energy"), 0.1)
    """
    return rep(value, lambda v: mux(v - rate > 0, v - rate, 0.0))


def timer(duration: Any) -> Tensor:
    """T: rounds remaining of a countdown from ``duration`` (``max(duration - rounds_elapsed, 0)``).

    Example:
        >>> expired = timer(10) == 0                # true from the 10th round on
        >>> timer(sense("ttl"))
        >>> mux(timer(3) > 0, a, b)
    """
    return decay(duration, 1)


def dilate(region: Tensor, width: float, metric: Metric = nbr_range) -> Tensor:
    """Devices within ``width`` (inclusive) of the ``region``.

    Example:
        >>> dilate(sense("obstacle"), 0.2)
        >>> dilate(mid() == 0, 2, metric=hop_metric)
        >>> dilate(channel_core, 1.0)
    """
    return distance_to(region, metric) <= width


def channel(
    source: Tensor, destination: Tensor, width: float, metric: Metric = nbr_range, eps: float = 1e-5
) -> Tensor:
    """The channel of thesis listing 2.1: devices within ``width`` of a near-shortest path source -> destination.

    ``dilate(distance_to(source) + distance_to(destination) <= distance(source, destination) + eps, width)``,
    where ``distance(source, destination)`` is the destination's gradient read at the source and broadcast.
    ``eps`` is relative to that distance (and absolute below 1).

    Example:
        >>> channel(sense("source"), sense("dest"), 0.1)
        >>> channel(mid() == 0, mid() == 99, 1, metric=hop_metric)
        >>> path = channel(src, dst, 0.0)           # the shortest-path devices only
    """
    ds = distance_to(source, metric)
    dd = distance_to(destination, metric)
    d_sd = broadcast(source, dd, metric)
    core = (ds + dd <= d_sd + eps * mux(d_sd > 1.0, d_sd, 1.0)) & (d_sd < INF)
    return dilate(core, width, metric)


def sorted_neighbour_vectors() -> Tensor:
    """Vectors to the K neighbours, nearest first, flattened to ``[B, N, 2K]`` (zeros for missing ones).

    Example:
        >>> obs = sorted_neighbour_vectors()        # the flocking observation
        >>> obs[..., :2]                            # vector to the nearest neighbour
        >>> obs.shape[-1] == 2 * topology.k
    """
    return reify_hood(nbr_vector()).flatten(2)


def direction_to(source: Tensor, metric: Metric = nbr_range) -> Tensor:
    """Vector to the neighbour with the smallest gradient toward ``source`` (zeros without neighbours).

    Example:
        >>> direction_to(sense("leader"))           # the follow-the-leader observation
        >>> direction_to(src, metric=hop_metric)
        >>> torch.linalg.norm(direction_to(src), dim=-1)
    """
    return nbr_vector()[argmin_hood(nbr(distance_to(source, metric)))]
