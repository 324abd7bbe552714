"""The aggregate standard library where no source is reachable (components without a source, isolated devices,
zero-length edges) and its self-stabilisation (corrupted state, sources added and removed), against independent
references: networkx shortest paths and components, and plain-Python loops."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
import torch

from scarlib.aggregate import AggregateEngine, knn, mid, radius, sense
from scarlib.aggregate.lib import (
    broadcast,
    channel,
    collect,
    decay,
    dilate,
    direction_to,
    distance_to,
    elect_leaders,
    hop_metric,
    timer,
)

N = 40


def islands(seed: int, b: int = 2) -> torch.Tensor:
    """Per env: three far-apart clusters of 13 devices (radius 0.35 makes each mostly one component, some
    stragglers apart) and one isolated device far from everything."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(b, N, 2, generator=g)
    pos[:, 13:26, 0] += 10.0
    pos[:, 26:39, 0] += 20.0
    pos[:, 39] = torch.tensor([50.0, 50.0])
    return pos


def graph(topo, b: int) -> nx.DiGraph:
    """Edge j -> i weighted by range when device i hears j (so paths run from a source to a device)."""
    g = nx.DiGraph()
    g.add_nodes_from(range(topo.n))
    idx, mask, dist = topo.idx[b].numpy(), topo.mask[b].numpy(), topo.dist[b].double().numpy()
    for i in range(topo.n):
        for s in range(topo.k):
            if mask[i, s]:
                g.add_edge(int(idx[i, s]), i, weight=float(dist[i, s]))
    return g


def nearest_sources(g: nx.DiGraph, sources: list[int], hops: bool = False) -> tuple[np.ndarray, list[set[int]]]:
    """Per device: distance to its nearest source (inf if none) and the set of sources at that distance."""
    dist = np.full(g.number_of_nodes(), np.inf)
    nearest: list[set[int]] = [set() for _ in range(g.number_of_nodes())]
    for s in sources:
        if hops:
            lengths = nx.single_source_shortest_path_length(g, s)
        else:
            lengths = nx.single_source_dijkstra_path_length(g, s, weight="weight")
        for v, d in lengths.items():
            if d < dist[v] - 1e-9:
                dist[v], nearest[v] = d, {s}
            elif abs(d - dist[v]) <= 1e-9:
                nearest[v].add(s)
    return dist, nearest


def corrupt(engine: AggregateEngine, seed: int, scale: float = 0.05) -> None:
    """Replace every stored value by garbage: mostly small non-negative floats (below any true distance, the hard
    case for a gradient), a few NaNs, infs and large negatives, random bools and ids."""
    g = torch.Generator().manual_seed(seed)
    sd = engine.state_dict()
    for entry in sd["state"].values():
        out = []
        for v in entry["values"]:
            if v.dtype.is_floating_point:
                x = torch.rand(v.shape, generator=g, dtype=torch.float64).to(v.dtype) * scale
                x[torch.rand(v.shape, generator=g) < 0.03] = math.nan
                x[torch.rand(v.shape, generator=g) < 0.03] = math.inf
                x[torch.rand(v.shape, generator=g) < 0.03] = -1e6
                out.append(x)
            elif v.dtype == torch.bool:
                out.append(torch.rand(v.shape, generator=g) < 0.5)
            else:
                out.append(torch.randint(0, N, v.shape, generator=g, dtype=v.dtype))
        entry["values"] = out
    engine.load_state_dict(sd)


def sources_for(b: int, pattern: str) -> torch.Tensor:
    """Sources in clusters 0 and 1 (cluster 2 and the isolated device have none), or moved to cluster 2."""
    src = torch.zeros(b, N, dtype=torch.bool)
    if pattern == "first":
        src[:, 0] = True
        src[:, 14] = True
        src[1, 20] = True  # two sources in one cluster in env 1
    else:
        src[:, 30] = True  # clusters 0 and 1 lose their sources
    return src


# ---- gradient and broadcast ----------------------------------------------------------------------------------


def test_broadcast_reads_zeros_without_a_source_and_settles():
    """The issue's example: devices 3 and 4 used to alternate [0,0], [3,4], [4,3] forever."""
    pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [100, 0], [101, 0]]])
    topo = radius(pos, 1.1)
    s = {"s": torch.tensor([[True, False, False, False, False]]), "v": torch.tensor([[7.0, 1, 2, 3, 4]])}
    eng = AggregateEngine(lambda: broadcast(sense("s"), sense("v")), 1, 5)
    eng.step(topo, s, rounds=10)
    for _ in range(6):
        assert eng.step(topo, s).tolist() == [[7.0, 7.0, 7.0, 0.0, 0.0]]


def check_gradient_and_broadcast(out, topo, src, val, hops: bool):
    d, v, ids = out
    assert ids.dtype == torch.long and v.dtype == val.dtype
    for b in range(topo.num_envs):
        ref, nearest = nearest_sources(graph(topo, b), src[b].nonzero().flatten().tolist(), hops)
        np.testing.assert_allclose(d[b].double().numpy(), ref, rtol=1e-5, atol=1e-6)
        for i in range(N):
            if math.isinf(ref[i]):  # no source reachable: zeros
                assert v[b, i].tolist() == [0.0, 0.0] and ids[b, i] == 0, (b, i)
            else:  # the value of a nearest source (several may be equally near with hop counts)
                assert int(ids[b, i]) in nearest[i], (b, i)
                assert v[b, i].tolist() == val[b, int(ids[b, i])].tolist(), (b, i)


@pytest.mark.parametrize("metric", ["range", "hops"])
def test_gradient_and_broadcast_match_dijkstra_on_components_without_source(metric):
    pos = islands(0)
    topo = radius(pos, 0.35)
    m = hop_metric if metric == "hops" else None
    kw = {} if m is None else {"metric": m}
    val = torch.randn(2, N, 2, generator=torch.Generator().manual_seed(1))

    def program():
        s = sense("s")
        return distance_to(s, **kw), broadcast(s, sense("v"), **kw), broadcast(s, mid(), **kw)

    eng = AggregateEngine(program, 2, N)
    src = sources_for(2, "first")
    sensors = {"s": src, "v": val}
    out = eng.step(topo, sensors, rounds=2 * N + 60)
    check_gradient_and_broadcast(out, topo, src, val, metric == "hops")
    assert torch.isinf(out[0][:, 26:]).all()  # cluster 2 and the isolated device: no source
    again = eng.step(topo, sensors, rounds=7)
    for x, y in zip(out, again, strict=True):
        assert torch.equal(x, y)  # settled, no oscillation

    # self-stabilisation 1: corrupt every stored value, re-converge to the same reference
    corrupt(eng, seed=2)
    out = eng.step(topo, sensors, rounds=2 * N + 60)
    check_gradient_and_broadcast(out, topo, src, val, metric == "hops")

    # 2: the sources move to cluster 2: clusters 0 and 1 lose theirs (their old values must not linger)
    src = sources_for(2, "moved")
    sensors = {"s": src, "v": val}
    out = eng.step(topo, sensors, rounds=2 * N + 60)
    check_gradient_and_broadcast(out, topo, src, val, metric == "hops")
    assert torch.isinf(out[0][:, :26]).all() and (out[1][:, :26] == 0).all()

    # 3: no source at all
    sensors = {"s": torch.zeros(2, N, dtype=torch.bool), "v": val}
    out = eng.step(topo, sensors, rounds=2 * N + 10)
    assert torch.isinf(out[0]).all() and (out[1] == 0).all()


def test_zero_length_edges_neither_freeze_the_gradient_nor_trap_broadcast():
    """Devices 2 and 3 share a position (range 0 between them)."""
    pos = torch.tensor([[[0.0, 0], [1, 0], [2, 0], [2, 0], [3, 0]]])
    topo = radius(pos, 1.1)
    ids = torch.arange(5)[None]
    program = lambda: (distance_to(sense("s")), broadcast(sense("s"), sense("v")))
    eng = AggregateEngine(program, 1, 5)
    v = torch.tensor([[7.0, 1, 2, 3, 4]])
    d, b = eng.step(topo, {"s": ids == 0, "v": v}, rounds=30)
    assert d.tolist() == [[0, 1, 2, 2, 3]]
    assert b.tolist() == [[7.0] * 5]  # the twins took each other's value forever (tie: nearest first)
    d, b = eng.step(topo, {"s": ids == 3, "v": v}, rounds=30)  # the source is one of the twins
    assert d.tolist() == [[2, 1, 0, 0, 1]] and b.tolist() == [[3.0] * 5]
    d, b = eng.step(topo, {"s": ids == 0, "v": v}, rounds=2 * 5 + 20)  # it leaves: the twins' 0 was stuck
    assert d.tolist() == [[0, 1, 2, 2, 3]] and b.tolist() == [[7.0] * 5]
    d, b = eng.step(topo, {"s": ids < 0, "v": v}, rounds=2 * 5 + 10)
    assert torch.isinf(d).all() and (b == 0).all()


def test_isolated_devices_and_empty_topology():
    pos = torch.tensor([[[0.0, 0], [10, 0], [20, 0]]])
    topo = radius(pos, 1.0)  # nobody hears anybody
    program = lambda: (
        distance_to(sense("s")),
        broadcast(sense("s"), sense("v")),
        collect(distance_to(sense("s")), sense("v")),
        elect_leaders(5.0),
        direction_to(sense("s")),
        dilate(sense("s"), 1.0),
        channel(sense("s"), ~sense("s"), 100.0),
    )
    s = {"s": torch.tensor([[True, False, False]]), "v": torch.tensor([[1.0, 2, 3]])}
    d, v, c, lead, vec, near, chan = AggregateEngine(program, 1, 3).step(topo, s, rounds=10)
    assert d.tolist() == [[0, math.inf, math.inf]] and v.tolist() == [[1, 0, 0]] and c.tolist() == [[1, 2, 3]]
    assert lead.all() and (vec == 0).all() and near.tolist() == [[True, False, False]] and not chan.any()


# ---- collect ------------------------------------------------------------------------------------------------


def test_collect_without_source_reads_local_and_self_stabilises():
    pos = islands(3)
    topo = radius(pos, 0.35)
    x = torch.rand(2, N, generator=torch.Generator().manual_seed(4)) + 1.0
    program = lambda: (collect(distance_to(sense("s")), 1), collect(distance_to(sense("s")), sense("x"), "max"))
    src = torch.zeros(2, N, dtype=torch.bool)
    src[:, 0] = True
    src[:, 14] = True
    eng = AggregateEngine(program, 2, N)

    def check(count, top):
        for b in range(2):
            g = graph(topo, b).to_undirected()
            reached = set()
            for s in (0, 14):
                comp = nx.node_connected_component(g, s)
                reached |= comp
                assert int(count[b, s]) == len(comp)
                assert float(top[b, s]) == pytest.approx(float(x[b, sorted(comp)].max()))
            for i in set(range(N)) - reached:  # no source: every device is its own root
                assert int(count[b, i]) == 1 and float(top[b, i]) == pytest.approx(float(x[b, i]))

    sensors = {"s": src, "x": x}
    check(*eng.step(topo, sensors, rounds=4 * N))
    corrupt(eng, seed=5, scale=100.0)
    check(*eng.step(topo, sensors, rounds=4 * N))


# ---- leader election -----------------------------------------------------------------------------------------


def greedy_leaders(g: nx.Graph, grain: float, prio: list[float]) -> list[int]:
    dist = dict(nx.all_pairs_dijkstra_path_length(g, weight="weight"))
    chosen: list[int] = []
    for v in sorted(g.nodes, key=lambda v: -prio[v]):
        if all(dist[v].get(u, math.inf) >= grain for u in chosen):
            chosen.append(v)
    return sorted(chosen)


def test_elect_leaders_self_stabilises_on_islands_and_co_located_devices():
    pos = islands(6)
    pos[:, 5] = pos[:, 4]  # a co-located pair: a zero-length edge
    topo = radius(pos, 0.35)
    prio = torch.rand(2, N, generator=torch.Generator().manual_seed(7)).double()
    eng = AggregateEngine(lambda: elect_leaders(0.3, priority=sense("p")), 2, N)

    def check(leaders):
        for b in range(2):
            assert leaders[b].nonzero().flatten().tolist() == greedy_leaders(
                graph(topo, b).to_undirected(), 0.3, prio[b].tolist()
            )

    sensors = {"p": prio}
    check(eng.step(topo, sensors, rounds=150))
    sd = eng.state_dict()
    for entry in sd["state"].values():  # phantom leaders of huge priority heard close by, everybody a leader
        vals = entry["values"]
        if len(vals) == 1:
            vals[0] = torch.ones_like(vals[0])
        else:
            vals[0].uniform_(0.0, 0.01)
            vals[1].fill_(1e9)
            vals[2].uniform_(0, 3).floor_()
            vals[2][::3] = -1e6  # negative hop counts must not keep phantoms alive
    eng.load_state_dict(sd)
    check(eng.step(topo, sensors, rounds=2 * N + 150))


# ---- timers --------------------------------------------------------------------------------------------------


def test_decay_and_timer_self_stabilise():
    topo = knn(torch.rand(1, 4, 2), k=2)
    eng = AggregateEngine(lambda: (decay(sense("v"), 0.5), timer(3)), 1, 4)
    v = torch.tensor([[2.0, 0.2, -1.0, math.inf]])
    seen = [eng.step(topo, {"v": v}) for _ in range(6)]
    assert [s[0][0, :3].tolist() for s in seen[:5]] == [
        [1.5, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.5, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
    ]
    assert [int(s[1][0, 0]) for s in seen] == [2, 1, 0, 0, 0, 0]
    assert math.isinf(seen[-1][0][0, 3])  # a countdown from +inf never expires
    sd = eng.state_dict()
    for entry in sd["state"].values():  # corrupt: huge, +inf and NaN countdowns
        entry["values"] = [torch.tensor([1e9, math.inf, math.nan, 5.0]).to(entry["values"][0].dtype)]
    eng.load_state_dict(sd)
    first = eng.step(topo, {"v": v})
    assert first[0][0, :3].tolist() == [1.5, 0.0, 0.0] and first[1][0].tolist()[:2] == [2, 2]
    out = eng.step(topo, {"v": v}, rounds=5)
    assert out[0][0, :3].tolist() == [0.0, 0.0, 0.0] and (out[1] == 0).all()


# ---- direction, dilate, channel -----------------------------------------------------------------------------


def test_direction_dilate_and_channel_where_no_source_is_reachable():
    pos = islands(8)
    topo = radius(pos, 0.35)
    src = sources_for(2, "first")
    dst = torch.zeros(2, N, dtype=torch.bool)
    for b in range(2):  # a destination in source 0's component, and one in cluster 2 (which has no source)
        dst[b, max(nx.node_connected_component(graph(topo, b).to_undirected(), 0))] = True
    dst[:, 30] = True

    def program():
        s, t = sense("s"), sense("t")
        return direction_to(s), dilate(s, 0.2), channel(s, t, 0.1)

    vec, near, chan = AggregateEngine(program, 2, N).step(topo, {"s": src, "t": dst}, rounds=2 * N + 60)
    for b in range(2):
        g = graph(topo, b)
        d, _ = nearest_sources(g, src[b].nonzero().flatten().tolist())
        for i in range(N):
            nbrs = [int(j) for j, ok in zip(topo.idx[b, i], topo.mask[b, i], strict=True) if ok]
            if not nbrs or min(d[j] for j in nbrs) == math.inf:
                assert vec[b, i].tolist() == [0.0, 0.0]
            else:
                j = min(nbrs, key=lambda j: d[j])  # first minimum in topology (distance) order
                np.testing.assert_allclose(vec[b, i].numpy(), (pos[b, j] - pos[b, i]).numpy(), atol=1e-6)
        assert near[b].tolist() == [bool(x <= 0.2) for x in d]
        # channel: the band of near-shortest source-destination paths, dilated; only where both are reachable
        dd, _ = nearest_sources(g, dst[b].nonzero().flatten().tolist())
        ref_d = {s: nearest_sources(g, [s])[0] for s in src[b].nonzero().flatten().tolist()}
        nearest = [min(src[b].nonzero().flatten().tolist(), key=lambda s: ref_d[s][v]) for v in range(N)]
        band = set()
        for v in range(N):
            total = dd[nearest[v]]  # the destination's distance read at v's nearest source
            if math.isfinite(total) and d[v] + dd[v] <= total + 1e-5 * max(total, 1.0):
                band.add(v)
        near_band, _ = nearest_sources(g, sorted(band))
        assert chan[b].nonzero().flatten().tolist() == [v for v in range(N) if near_band[v] <= 0.1]
        assert len(band) >= 2 and not chan[b, 26:].any()
