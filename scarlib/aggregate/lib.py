"""The aggregate standard library (G, C, S, T blocks and friends), written only with the field-calculus
primitives.

All blocks are self-stabilising: under a constant topology and constant inputs they converge, from any state
(``rep`` state corrupted, sources added or removed), to a value that depends only on the inputs, including
where no source is reachable (a component without a source, an isolated device): each block documents the
value it reads there.

The examples run on a line of three devices and a separate pair (``0 - 1 - 2   3 - 4``, unit spacing, a radius
topology), with device 0 as the only source.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .field import NbrField, NbrIndex
from .hoods import all_hood, any_hood, argmin_hood, max_hood, min_hood, reify_hood, sum_hood
from .primitives import mid, mux, nbr, nbr_range, nbr_vector, rep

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
_OFF_ROUTE = 1e30


def hop_metric() -> NbrField:
    """A metric of 1 per edge (so ``distance_to`` gives hop counts).

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program, sense
        >>> pos = torch.tensor([[[0.0, 0], [0.9, 0], [1.8, 0], [100, 0], [101, 0]]])
        >>> src = {"s": torch.tensor([[True, False, False, False, False]])}
        >>> run_program(lambda: distance_to(sense("s"), hop_metric), pos, 10, src, lambda p: radius(p, 1.1))
        tensor([[0., 1., 2., inf, inf]])
    """
    return 0.0 * nbr_range() + 1.0


def _relax(
    source: Tensor, metric: Metric, d: Tensor, h: Tensor, choose: bool
) -> tuple[Tensor, Tensor, NbrIndex | None]:
    """One relaxation of the shortest routes to ``source``, on ``(distance, hops)`` pairs ordered
    lexicographically (an edge adds ``(length, 1)``).

    Returns the new distance and hop count (``0`` at sources, ``inf`` where no route is known) and, with
    ``choose``, the neighbour the route goes through (the one with the fewest hops among the nearest, then the
    first in topology order; invalid at sources and where no route is known).

    A route of ``N`` hops or more repeats a device, so it is never a shortest one: it is dropped. Values no
    source supports any more (a source went away, the state was corrupted) gain a hop every two rounds (``nbr``
    inside ``rep`` reads the neighbours' previous state), so they are gone within ``2N`` rounds, where a plain
    Bellman-Ford gradient counts up forever and never reaches +inf. Choosing the fewest hops among equally
    near neighbours keeps zero-length edges (co-located devices) from supporting each other in a loop.
    """
    nd = nbr(d) + metric()
    best = min_hood(nd)
    # hop counts through each neighbour; one off the shortest routes (slack > 0) is pushed past any real count
    # (a multiply-add: cheaper than a masked select, and exact unless the slack is ~1e-27 or less)
    hops_via = nbr(h) + (nd - best) * _OFF_ROUTE
    ix = argmin_hood(hops_via) if choose else None
    hops = (min_hood(hops_via) if ix is None else hops_via[ix]).clamp_min(0.0) + 1.0  # corrupt counts < 0
    ok = (best < INF) & (hops < mid().shape[1])
    if ix is not None:
        ix = NbrIndex(ix.slot, ix.valid & ok & ~source)
    return mux(source, 0.0, mux(ok, best, INF)), mux(source, 0.0, mux(ok, hops, INF)), ix


def distance_to(source: Tensor, metric: Metric = nbr_range) -> Tensor:
    """Gradient: shortest-path distance to the nearest ``source`` device (+inf where none is reachable).

    ``metric`` gives each edge's length (``>= 0``). Self-stabilising: from any state the exact distances, and
    +inf on every device no source reaches, hold within about ``2 (N + H)`` rounds of the inputs settling
    (``H``: most hops on a shortest route), also after a source disappears.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program, sense
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
        >>> src = {"s": torch.tensor([[True, False, False, False, False]])}
        >>> line = lambda p: radius(p, 1.1)        # 0 - 1 - 2     3 - 4
        >>> run_program(lambda: distance_to(sense("s")), pos, 10, sensors=src, neighbourhood=line)
        tensor([[0., 1., 2., inf, inf]])
    """

    def step(s: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        d, h, _ = _relax(source, metric, s[0], s[1], choose=False)
        return d, h

    return rep((INF, INF), step)[0]


gradient = distance_to


def broadcast(source: Tensor, value: Any, metric: Metric = nbr_range) -> Tensor:
    """G: the ``value`` of the nearest source, spread along the gradient (zeros where no source is reachable).

    Among equally near sources the one reached in fewer hops wins, then the one through the nearer neighbour.
    Self-stabilising like :func:`distance_to`: whatever they held, devices no source reaches read zeros (of
    ``value``'s dtype and shape), the others their nearest source's current ``value``.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program, sense
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
        >>> s = {"s": torch.tensor([[True, False, False, False, False]]), "v": torch.tensor([[7.0, 1, 2, 3, 4]])}
        >>> line = lambda p: radius(p, 1.1)        # 0 - 1 - 2     3 - 4
        >>> run_program(lambda: broadcast(sense("s"), sense("v")), pos, 10, sensors=s, neighbourhood=line)
        tensor([[7., 7., 7., 0., 0.]])
        >>> run_program(lambda: broadcast(sense("s"), mid() + 10), pos, 10, s, line)  # the source's id + 10
        tensor([[10, 10, 10,  0,  0]])
    """

    def step(s: tuple[Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        d, h, parent = _relax(source, metric, s[0], s[1], choose=True)
        assert parent is not None
        return d, h, mux(source, value, nbr(s[2])[parent])  # zeros where there is no parent

    return rep((INF, INF, value), step)[2]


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

    Each device's parent is its neighbour with the smallest potential, if strictly smaller than its own (so
    parents never form a loop); a device combines its ``local`` with its children's accumulated values. A device
    without a parent is a root: a source, an isolated device, or any device whose potential is +inf (no source
    reachable) or a local minimum. Where no source is reachable every device is thus its own root and reads its
    own ``local``. Self-stabilising for a constant potential: exact after as many rounds as the deepest tree is
    deep, whatever the state. Needs a symmetric topology (a child must be among its parent's neighbours), e.g.
    ``knn(..., symmetric=True)`` or ``radius``.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program, sense
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
        >>> s = {"s": torch.tensor([[True, False, False, False, False]]), "x": torch.tensor([[1.0, 2, 4, 8, 16]])}
        >>> line = lambda p: radius(p, 1.1)        # 0 - 1 - 2     3 - 4
        >>> run_program(lambda: collect(distance_to(sense("s")), 1), pos, 20, s, line)  # the source counts 3
        tensor([[3, 2, 1, 1, 1]])
        >>> run_program(lambda: collect(distance_to(sense("s")), sense("x"), op="max"), pos, 20, s, line)
        tensor([[ 4.,  4.,  4.,  8., 16.]])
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
    N, capacity]`` (-inf in unused slots). Stale entries (of devices that are no longer leaders, or from a
    corrupted state) die out: entries beyond ``bound`` are dropped, and so are entries of ``N`` hops or more,
    which also covers zero-length edges (an entry's hops grow along a loop; of equal entries the one with fewer
    hops is kept).
    """
    nowhere = mux(leader, INF, INF)[..., None].expand(*leader.shape, capacity)
    nobody = torch.full_like(nowhere, -INF)
    n = mid().shape[1]

    def step(s: tuple[Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        d, k, h = s
        w = metric().map(lambda v: v[..., None])
        cand_d = torch.cat([mux(leader, 0.0, INF)[..., None], reify_hood(nbr(d) + w, INF).flatten(2)], -1)
        cand_k = torch.cat([key[..., None], reify_hood(nbr(k), -INF).flatten(2)], -1)
        heard_h = reify_hood(nbr(h) + 1.0, INF).flatten(2)
        cand_h = torch.cat([torch.zeros_like(cand_d[..., :1]), mux(heard_h < 1.0, 1.0, heard_h)], -1)
        cand_d = mux((cand_d < bound) & (cand_h < n), cand_d, INF)
        # order by distance, ties by higher key first, then by fewer hops (stable sorts, last key first)
        for by, descending in ((2, False), (1, True), (0, False)):
            order = (cand_d, cand_k, cand_h)[by].argsort(dim=-1, descending=descending, stable=True)
            cand_d, cand_k, cand_h = cand_d.gather(-1, order), cand_k.gather(-1, order), cand_h.gather(-1, order)
        best_before = torch.cat([torch.full_like(cand_k[..., :1], -INF), cand_k.cummax(-1).values[..., :-1]], -1)
        front = (cand_k > best_before) & (cand_d < INF)
        first = (~front).to(torch.uint8).argsort(dim=-1, stable=True)[..., :capacity]
        kept = front.gather(-1, first)
        return (
            mux(kept, cand_d.gather(-1, first), INF),
            mux(kept, cand_k.gather(-1, first), -INF),
            mux(kept, cand_h.gather(-1, first), INF),
        )

    return rep((nowhere, nobody, nowhere), step)[1]


def elect_leaders(
    grain: float, metric: Metric = nbr_range, priority: Tensor | None = None, capacity: int = 4
) -> Tensor:
    """S: sparse choice. Returns a bool field of leaders.

    Rule: a device is a leader iff it hears of no leader of higher priority closer than ``grain``
    (shortest-path distance under ``metric``). Guarantee, at convergence under a constant topology, with
    unique priorities and while no device hears of more than ``capacity`` non-dominated leaders: the leaders
    are exactly the greedy maximal ``grain``-independent set in decreasing priority, hence pairwise at
    distance >= ``grain``, and every device is at distance < ``grain`` from a leader (itself included); an
    isolated device, or one with no other device closer than ``grain``, leads itself. Self-stabilising: the
    same set is reached from any state. ``priority`` defaults to a hash of the id.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
        >>> line = lambda p: radius(p, 1.1)        # 0 - 1 - 2     3 - 4
        >>> prio = torch.tensor([[5.0, 4, 3, 2, 1]])
        >>> run_program(lambda: elect_leaders(1.5, priority=prio), pos, 20, neighbourhood=line)
        tensor([[ True, False,  True,  True, False]])
        >>> run_program(lambda: elect_leaders(3, metric=hop_metric, priority=prio), pos, 20, neighbourhood=line)
        tensor([[ True, False, False,  True, False]])
    """
    key = _default_priority() if priority is None else priority.double()
    return rep(
        True,
        lambda leader: ~((_leaders_heard(leader, key, metric, grain, capacity) > key[..., None]).any(-1)),
    )


def decay(value: Any, rate: float) -> Tensor:
    """T: starts at ``value`` and decreases by ``rate`` (> 0) per round, floored at 0 (``value - rate *
    rounds``).

    The countdown never exceeds ``value`` (as ScaFi's ``T``), so it self-stabilises: from any state it reaches 0
    within ``value / rate`` rounds (a NaN state restarts it from ``value``); a ``value`` that drops below the
    countdown carries it down.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import AggregateEngine, knn
        >>> eng = AggregateEngine(lambda: decay(1.0, 0.25), num_envs=1, n=2)
        >>> topo = knn(torch.rand(1, 2, 2), k=1)
        >>> [eng.step(topo)[0, 0].item() for _ in range(5)]
        [0.75, 0.5, 0.25, 0.0, 0.0]
    """

    def step(v: Tensor) -> Tensor:
        v = mux(v < value, v, value) - rate
        return mux(v > 0, v, 0.0)

    return rep(value, step)


def timer(duration: Any) -> Tensor:
    """T: rounds remaining of a countdown from ``duration`` (``max(duration - rounds_elapsed, 0)``).

    Example:
        >>> import torch
        >>> from scarlib.aggregate import AggregateEngine, knn
        >>> eng = AggregateEngine(lambda: timer(3) == 0, num_envs=1, n=2)   # expired?
        >>> topo = knn(torch.rand(1, 2, 2), k=1)
        >>> [eng.step(topo)[0, 0].item() for _ in range(4)]
        [False, False, True, True]
    """
    return decay(duration, 1)


def dilate(region: Tensor, width: float, metric: Metric = nbr_range) -> Tensor:
    """Devices within ``width`` (inclusive) of the ``region`` (none where the region is unreachable).

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
        >>> run_program(lambda: dilate(mid() == 0, 1.0), pos, 10, neighbourhood=lambda p: radius(p, 1.1))
        tensor([[ True,  True, False, False, False]])
    """
    return distance_to(region, metric) <= width


def channel(source: Tensor, destination: Tensor, width: float, metric: Metric = nbr_range, eps: float = 1e-5) -> Tensor:
    """The channel of thesis listing 2.1: devices within ``width`` of a near-shortest path source ->
    destination.

    ``dilate(distance_to(source) + distance_to(destination) <= distance(source, destination) + eps, width)``,
    where ``distance(source, destination)`` is the destination's gradient read at the source and broadcast.
    ``eps`` is relative to that distance (and absolute below 1). Empty on components where the source or the
    destination is missing.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
        >>> line = lambda p: radius(p, 1.1)        # 0 - 1 - 2     3 - 4
        >>> run_program(lambda: channel(mid() == 0, mid() == 1, 0.0), pos, 20, neighbourhood=line)
        tensor([[ True,  True, False, False, False]])
        >>> run_program(lambda: channel(mid() == 0, mid() == 4, 0.0), pos, 20, neighbourhood=line)  # apart
        tensor([[False, False, False, False, False]])
    """
    ds = distance_to(source, metric)
    dd = distance_to(destination, metric)
    d_sd = broadcast(source, dd, metric)
    core = (ds + dd <= d_sd + eps * mux(d_sd > 1.0, d_sd, 1.0)) & (d_sd < INF)
    return dilate(core, width, metric)


def sorted_neighbour_vectors() -> Tensor:
    """Vectors to the K neighbours, nearest first, flattened to ``[B, N, 2K]`` (zeros for missing ones).

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
        >>> run_program(sorted_neighbour_vectors, pos, 1, neighbourhood=lambda p: radius(p, 1.1))[0]
        tensor([[ 1.,  0.,  0.,  0.],
                [-1.,  0.,  1.,  0.],
                [-1.,  0.,  0.,  0.],
                [ 1.,  0.,  0.,  0.],
                [-1.,  0.,  0.,  0.]])
    """
    return reify_hood(nbr_vector()).flatten(2)


def direction_to(source: Tensor, metric: Metric = nbr_range) -> Tensor:
    """Vector to the neighbour with the smallest gradient toward ``source`` (ties: the nearer neighbour); zeros
    without neighbours and where no source is reachable.

    Example:
        >>> import torch
        >>> from scarlib.aggregate import radius, run_program, sense
        >>> pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
        >>> src = {"s": torch.tensor([[True, False, False, False, False]])}
        >>> run_program(lambda: direction_to(sense("s")), pos, 10, src, lambda p: radius(p, 1.1))[0]
        tensor([[ 1.,  0.],
                [-1.,  0.],
                [-1.,  0.],
                [ 0.,  0.],
                [ 0.,  0.]])
    """
    ng = nbr(distance_to(source, metric))
    ix = argmin_hood(ng)
    return nbr_vector()[NbrIndex(ix.slot, ix.valid & (ng[ix] < INF))]
