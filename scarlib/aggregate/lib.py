"""The aggregate standard library (G, C, S, T blocks and friends), written only with the field-calculus
primitives.

All blocks are self-stabilising: under a constant topology and constant inputs they converge to a value that
does not depend on their history (``rep`` state), only on the inputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .field import NbrField
from .primitives import (
    all_hood,
    any_hood,
    argmin_hood,
    max_hood,
    mid,
    min_hood,
    mux,
    nbr,
    nbr_range,
    nbr_vector,
    reify_hood,
    rep,
    sum_hood,
)

__all__ = [
    "hop_metric",
    "distance_to",
    "gradient",
    "broadcast",
    "collect",
    "elect_leaders",
    "timer",
    "decay",
    "dilate",
    "channel",
    "sorted_neighbour_vectors",
    "direction_to",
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
    """C: accumulate ``local`` down the ``potential`` toward its minimum (the source); exact at the tree's
    root.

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
    """A deterministic pseudo-random priority per device, unique for ids < 2**32."""
    return ((mid() * 2654435761) % 4294967296).double()


def _leaders_heard(leader: Tensor, key: Tensor, metric: Metric, bound: float, capacity: int) -> Tensor:
    """Per device, the Pareto front of (distance, key) of the ``leader`` devices closer than ``bound``.

    An entry is kept unless another leader is both at most as far and of higher key. Front propagation is
    exact (a leader dominated somewhere on a shortest path is dominated at its end too) while a device's
    front has at most ``capacity`` entries; the nearest ``capacity`` are kept. Returns the front's keys ``[B,
    N, capacity]`` (-inf in unused slots); entries beyond ``bound`` are dropped, so stale information dies
    out.
    """
    nowhere = mux(leader, INF, INF)[..., None].expand(*leader.shape, capacity)
    nobody = torch.full_like(nowhere, -INF)

    def step(s: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        d, k = s
        w = metric().map(lambda v: v[..., None])
        cand_d = torch.cat([mux(leader, 0.0, INF)[..., None], reify_hood(nbr(d) + w, INF).flatten(2)], -1)
        cand_k = torch.cat([key[..., None], reify_hood(nbr(k), -INF).flatten(2)], -1)
        cand_d = mux(cand_d < bound, cand_d, INF)
        # order by distance, ties by higher key first
        order = cand_k.argsort(dim=-1, descending=True, stable=True)
        cand_d, cand_k = cand_d.gather(-1, order), cand_k.gather(-1, order)
        order = cand_d.argsort(dim=-1, stable=True)
        cand_d, cand_k = cand_d.gather(-1, order), cand_k.gather(-1, order)
        best_before = torch.cat(
            [torch.full_like(cand_k[..., :1], -INF), cand_k.cummax(-1).values[..., :-1]], -1
        )
        front = (cand_k > best_before) & (cand_d < INF)
        first = (~front).to(torch.uint8).argsort(dim=-1, stable=True)[..., :capacity]
        kept = front.gather(-1, first)
        return mux(kept, cand_d.gather(-1, first), INF), mux(kept, cand_k.gather(-1, first), -INF)

    return rep((nowhere, nobody), step)[1]


def elect_leaders(
    grain: float, metric: Metric = nbr_range, priority: Tensor | None = None, capacity: int = 4
) -> Tensor:
    """S: sparse choice. Returns a bool field of leaders.

    Rule: a device is a leader iff it hears of no leader of higher priority closer than ``grain``
    (shortest-path distance under ``metric``). Guarantee, at convergence under a constant topology, with
    unique priorities and while no device hears of more than ``capacity`` non-dominated leaders: the leaders
    are exactly the greedy maximal ``grain``-independent set in decreasing priority, hence pairwise at
    distance >= ``grain``, and every device is at distance < ``grain`` from a leader (itself included).
    ``priority`` defaults to a hash of the id.

    Example:
        >>> leaders = elect_leaders(0.5)
        >>> region = broadcast(leaders, mid())    # each device's leader id
        >>> elect_leaders(3, metric=hop_metric)
    """
    key = _default_priority() if priority is None else priority.double()
    return rep(
        True,
        lambda leader: ~((_leaders_heard(leader, key, metric, grain, capacity) > key[..., None]).any(-1)),
    )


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
    """The channel of thesis listing 2.1: devices within ``width`` of a near-shortest path source ->
    destination.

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
