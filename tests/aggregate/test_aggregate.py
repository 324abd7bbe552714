"""Aggregate engine: semantics and standard library against independent references (networkx, numpy loops)."""

from __future__ import annotations

import importlib.util
import math
import sys

import networkx as nx
import numpy as np
import pytest
import torch

from scarlib.aggregate import (
    AggregateEngine,
    StateMismatchError,
    all_hood,
    any_hood,
    argmin_hood,
    branch,
    foldhood,
    knn,
    max_hood,
    mean_hood,
    mid,
    min_hood,
    nbr,
    nbr_range,
    nbr_vector,
    radius,
    reify_hood,
    rep,
    run_program,
    sense,
    share,
    sum_hood,
)
from scarlib.aggregate.lib import (
    broadcast,
    channel,
    collect,
    decay,
    direction_to,
    distance_to,
    elect_leaders,
    hop_metric,
    sorted_neighbour_vectors,
    timer,
)


def layouts(seed: int, b: int = 3, n: int = 50) -> torch.Tensor:
    """A different random layout per environment (one clustered, one stretched, one uniform)."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(b, n, 2, generator=g)
    pos[0] *= 0.5
    if b > 1:
        pos[1, :, 0] *= 3.0
    return pos


def digraph(topo, b: int) -> nx.DiGraph:
    """Edge i -> j weighted by range when j is in i's neighbour list (i hears j)."""
    g = nx.DiGraph()
    g.add_nodes_from(range(topo.n))
    idx, mask, dist = topo.idx[b].numpy(), topo.mask[b].numpy(), topo.dist[b].double().numpy()
    for i in range(topo.n):
        for s in range(topo.k):
            if mask[i, s]:
                g.add_edge(i, int(idx[i, s]), weight=float(dist[i, s]))
    return g


def dist_to_sources(g: nx.DiGraph, sources, n: int, weight: str | None = "weight") -> np.ndarray:
    """Distance from each device to its nearest source along 'hears' edges (Dijkstra, reversed)."""
    out = np.full(n, np.inf)
    srcs = [int(s) for s in sources]
    if not srcs:
        return out
    if weight is None:
        lengths = nx.multi_source_dijkstra_path_length(g.reverse(), srcs, weight=lambda u, v, d: 1)
    else:
        lengths = nx.multi_source_dijkstra_path_length(g.reverse(), srcs, weight=weight)
    for v, d in lengths.items():
        out[v] = d
    return out


def run(program, topo, rounds, sensors=None):
    eng = AggregateEngine(program, topo.num_envs, topo.n)
    return eng.step(topo, sensors, rounds=rounds), eng


# ---- topology ----------------------------------------------------------------------------------------------


def knn_reference(pos: np.ndarray, k: int):
    """Numpy loop: per device, others sorted by (squared distance, index), first k."""
    b, n, _ = pos.shape
    out = np.zeros((b, n, k), dtype=np.int64)
    valid = np.zeros((b, n, k), dtype=bool)
    for e in range(b):
        for i in range(n):
            d2 = [
                ((pos[e, j, 0] - pos[e, i, 0]) ** 2 + (pos[e, j, 1] - pos[e, i, 1]) ** 2, j) for j in range(n) if j != i
            ]
            d2.sort()
            for s, (_, j) in enumerate(d2[:k]):
                out[e, i, s] = j
                valid[e, i, s] = True
    return out, valid


@pytest.mark.parametrize("kind", ["random", "grid"])
def test_knn_matches_bruteforce_reference(kind):
    if kind == "random":
        pos = layouts(1, b=2, n=40)
    else:  # integer grid: many exact distance ties
        xs = torch.stack(torch.meshgrid(torch.arange(6.0), torch.arange(7.0), indexing="ij"), -1).reshape(-1, 2)
        pos = torch.stack([xs, xs[torch.randperm(len(xs), generator=torch.Generator().manual_seed(0))]])
    for k in (1, 5, 8):
        topo = knn(pos, k=k)
        ref, valid = knn_reference(pos.double().numpy(), k)
        assert topo.idx.shape == (pos.shape[0], pos.shape[1], k)
        assert torch.equal(topo.mask, torch.from_numpy(valid))
        assert torch.equal(topo.idx, torch.from_numpy(ref))
        nb = torch.gather(pos, 1, topo.idx.reshape(pos.shape[0], -1, 1).expand(-1, -1, 2)).view(*topo.idx.shape, 2)
        assert torch.allclose(topo.vec, nb - pos[:, :, None])
        assert torch.allclose(topo.dist, topo.vec.norm(dim=-1))
        assert (topo.dist[..., 1:] >= topo.dist[..., :-1]).all()


def test_knn_chunked_equals_bruteforce_with_ties():
    xs = torch.stack(torch.meshgrid(torch.arange(9.0), torch.arange(9.0), indexing="ij"), -1).reshape(1, -1, 2)
    pos = torch.cat([xs, layouts(2, b=1, n=81) * 9])
    for symmetric in (False, True):
        brute = knn(pos, k=6, symmetric=symmetric, chunk_elements=10**9)
        for chunk in (1, 100, 1000):
            chunked = knn(pos, k=6, symmetric=symmetric, chunk_elements=chunk)
            for a, b in [(brute.idx, chunked.idx), (brute.mask, chunked.mask), (brute.dist, chunked.dist)]:
                assert torch.equal(a, b)


def test_knn_pads_when_few_devices_and_symmetric_closure():
    pos = torch.rand(2, 3, 2)
    topo = knn(pos, k=5)
    assert topo.k == 5 and topo.mask.sum(-1).eq(2).all() and not topo.mask[..., 2:].any()
    pos = layouts(3, b=2, n=30)
    d, s = knn(pos, k=3), knn(pos, k=3, symmetric=True)
    for b in range(2):
        gd, gs = digraph(d, b), digraph(s, b)
        expected = {(i, j) for i, j in gd.edges} | {(j, i) for i, j in gd.edges}
        assert set(gs.edges) == expected
        assert s.k == int(s.mask.sum(-1).max())
    assert (s.dist[..., 1:] >= s.dist[..., :-1])[s.mask[..., 1:]].all()


def test_radius_matches_reference():
    pos = layouts(4, b=2, n=40)
    topo = radius(pos, 0.2)
    for b in range(2):
        p = pos[b].double()
        dd = torch.cdist(p, p)
        expected = {(i, j) for i in range(40) for j in range(40) if i != j and dd[i, j] <= 0.2}
        assert set(digraph(topo, b).edges) == expected
    assert (topo.dist[topo.mask] <= 0.2).all()
    capped = radius(pos, 0.2, max_neighbors=2)
    assert capped.k == 2 and torch.equal(capped.idx[capped.mask], topo.idx[..., :2][capped.mask])


# ---- gradient, against Dijkstra / BFS ----------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("symmetric", [False, True])
def test_gradient_equals_dijkstra_and_hops_equal_bfs(seed, symmetric):
    pos = layouts(seed, b=3, n=60)
    topo = knn(pos, k=4, symmetric=symmetric)
    g = torch.Generator().manual_seed(seed + 10)
    source = torch.rand(3, 60, generator=g) < 0.05
    source[:, 0] = True
    out, _ = run(lambda: (distance_to(sense("s")), distance_to(sense("s"), hop_metric)), topo, 70, {"s": source})
    d, hops = out
    for b in range(3):
        graph = digraph(topo, b)
        srcs = source[b].nonzero().flatten().tolist()
        np.testing.assert_allclose(d[b].double().numpy(), dist_to_sources(graph, srcs, 60), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(hops[b].numpy(), dist_to_sources(graph, srcs, 60, weight=None))


def test_gradient_self_stabilises_after_source_moves():
    pos = layouts(5, b=2, n=40)
    topo = knn(pos, k=4, symmetric=True)
    eng = AggregateEngine(lambda: distance_to(sense("s")), 2, 40)
    s1 = mid_field(2, 40) == 0
    eng.step(topo, {"s": s1}, rounds=60)
    s2 = mid_field(2, 40) == 17
    d = eng.step(topo, {"s": s2}, rounds=1500)
    for b in range(2):
        np.testing.assert_allclose(d[b].double().numpy(), dist_to_sources(digraph(topo, b), [17], 40), rtol=1e-5)


def mid_field(b: int, n: int) -> torch.Tensor:
    return torch.arange(n).expand(b, n)


def test_share_gradient_equals_rep_gradient():
    topo = knn(layouts(6), k=4)
    src = {"s": mid_field(3, 50) == 3}
    via_share = lambda: share(math.inf, lambda nd: torch.where(sense("s"), 0.0, min_hood(nd + nbr_range())))
    a, _ = run(via_share, topo, 60, src)
    b, _ = run(lambda: distance_to(sense("s")), topo, 60, src)
    assert torch.equal(a, b)


# ---- alignment ---------------------------------------------------------------------------------------------


def test_branch_isolates_the_two_sides():
    pos = layouts(7, b=2, n=60)
    topo = knn(pos, k=6, symmetric=True)
    side = (pos[..., 0] > pos[..., 0].median(dim=1, keepdim=True).values) | (mid_field(2, 60) % 7 == 0)
    src = mid_field(2, 60) % 11 == 0
    program = lambda: branch(sense("side"), lambda: distance_to(sense("s")), lambda: distance_to(sense("s")) + 100)
    d, _ = run(program, topo, 80, {"s": src, "side": side})
    for b in range(2):
        full = digraph(topo, b)
        for flag, offset in ((True, 0.0), (False, 100.0)):
            nodes = [i for i in range(60) if bool(side[b, i]) == flag]
            sub = full.subgraph(nodes).copy()
            sub.add_nodes_from(range(60))
            expected = dist_to_sources(sub, [i for i in nodes if src[b, i]], 60)[nodes] + offset
            np.testing.assert_allclose(d[b, nodes].double().numpy(), expected, rtol=1e-5)


def test_branch_devices_switching_sides_drop_state():
    topo = knn(layouts(8, b=1, n=10), k=3)
    counter = lambda: branch(sense("c"), lambda: rep(0, lambda r: r + 1), lambda: rep(0, lambda r: r + 100))
    eng = AggregateEngine(counter, 1, 10)
    c = mid_field(1, 10) < 5
    eng.step(topo, {"c": c}, rounds=3)
    out = eng.step(topo, {"c": ~c}, rounds=1)
    assert out.tolist() == [[100] * 5 + [1] * 5]  # both sides restart from init after switching


def test_rep_is_separate_per_call_site():
    def count():
        return rep(0, lambda r: r + 1)

    def program():
        a = count()
        b = count()
        loop = [rep(0, lambda r, i=i: r + i) for i in range(1, 4)]
        return a, b, loop[0], loop[1], loop[2]

    out, _ = run(program, knn(torch.rand(2, 5, 2), k=2), 4)
    assert [int(x[0, 0]) for x in out] == [4, 4, 4, 8, 12]

    # two gradients from the same library function keep separate state
    def two():
        return distance_to(mid() == 0), distance_to(mid() == 4)

    topo = knn(layouts(9, b=2, n=30), k=4, symmetric=True)
    (d0, d4), _ = run(two, topo, 40)
    assert (d0[:, 0] == 0).all() and (d4[:, 4] == 0).all() and (d0[:, 4] > 0).all()


def test_nbr_delay_semantics():
    topo = knn(layouts(10, b=2, n=12), k=3)
    program = lambda: (reify_hood(nbr(rep(0, lambda r: r + 1)), fill=-1), nbr(mid() * 1.0))
    eng = AggregateEngine(program, 2, 12)
    r1, nf1 = eng.step(topo)
    assert (r1 == -1).all() and not nf1.mask.any()  # round 1: nobody has exported yet
    assert torch.equal(nf1.self_value, mid_field(2, 12) * 1.0)
    r2, nf2 = eng.step(topo)
    assert torch.equal(r2, torch.ones_like(r2))  # round 2 sees the neighbours' round-1 values
    assert torch.equal(nf2.values, topo.idx.float()) and torch.equal(nf2.mask, topo.mask)
    r3, _ = eng.step(topo)
    assert torch.equal(r3, 2 * torch.ones_like(r3))
    assert eng.round_count == 3


def test_reset_only_resets_selected_envs():
    topo = knn(layouts(11, b=3, n=10), k=3)
    program = lambda: (rep(0, lambda r: r + 1), any_hood(nbr(True)))
    eng = AggregateEngine(program, 3, 10)
    eng.step(topo, rounds=5)
    eng.reset(torch.tensor([False, True, False]))
    count, heard = eng.step(topo)
    assert count[:, 0].tolist() == [6, 1, 6]
    assert heard.all(1).tolist() == [True, False, True]
    eng.reset()
    count, heard = eng.step(topo)
    assert (count == 1).all() and not heard.any()


def test_state_survives_topology_change_and_is_indexed_by_device():
    pos = layouts(12, b=2, n=20)
    program = lambda: (rep(0, lambda r: r + mid()), nbr(mid() * 10))
    eng = AggregateEngine(program, 2, 20)
    eng.step(knn(pos, k=3), rounds=3)
    new = knn(torch.rand(2, 20, 2), k=4)
    acc, nf = eng.step(new)
    assert torch.equal(acc, 4 * mid_field(2, 20))
    assert torch.equal(nf.values, new.idx * 10) and torch.equal(nf.mask, new.mask)


def test_state_dict_restores_bit_identically():
    topo = knn(layouts(13), k=4)
    src = {"s": mid_field(3, 50) == 0}
    program = lambda: (distance_to(sense("s")), elect_leaders(0.3))
    a = AggregateEngine(program, 3, 50)
    a.step(topo, src, rounds=5)
    a.reset(torch.tensor([True, False, False]))
    sd = a.state_dict()
    b = AggregateEngine(program, 3, 50)
    b.load_state_dict(sd)
    for x, y in zip(a.step(topo, src, rounds=3), b.step(topo, src, rounds=3), strict=True):
        assert torch.equal(x, y)
    assert a.round_count == b.round_count == 8


# ---- alignment keys and checkpoints across source edits ------------------------------------------------------

PROGRAM_SOURCE = """
import torch
from scarlib.aggregate import branch, mid, rep, sense, share, sum_hood
from scarlib.aggregate.lib import broadcast, distance_to
{top}

def counter(step):{counter_pad}
    return {counter_body}


def program():{pad}
    src = sense("s")
    d = distance_to(src){pad}
    loop = [counter(i) for i in range(1, 4)]{extra}
    total = 0
    for i in range(2):{pad}
        total = total + counter(10 * i + 1)
    side = branch(mid() % 2 == 0, lambda: distance_to(src), lambda: counter(5) * 1.0)
    heard = share(0.0, lambda nh: sum_hood(nh) * 0.5 + mid() * 1.0)
    spread = broadcast(src, mid()){tail}
    return d, spread, torch.stack(loop), total, side, heard
"""
COMMENTS = "\n    # a comment line\n\n    # and another, after a blank line\n"


def program_module(tmp_path, top="", pad="", extra="", tail="", counter_pad="", counter_body=None):
    """Write the program's source to a module file (always the same module name) and import it afresh."""
    body = counter_body or "rep(0, lambda r: r + step)"
    text = PROGRAM_SOURCE.format(top=top, pad=pad, extra=extra, tail=tail, counter_pad=counter_pad, counter_body=body)
    path = tmp_path / "edited_program.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("edited_program", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules.pop("edited_program", None)
    spec.loader.exec_module(module)
    return module


def run_saved(tmp_path, rounds=6):
    topo = knn(layouts(16, b=2, n=12), k=3, symmetric=True)
    sensors = {"s": mid_field(2, 12) % 5 == 0}
    original = program_module(tmp_path)
    eng = AggregateEngine(original.program, 2, 12)
    eng.step(topo, sensors, rounds=rounds)
    return eng, eng.state_dict(), topo, sensors, original


def test_checkpoint_survives_comment_and_blank_line_edits_above_call_sites(tmp_path):
    eng, sd, topo, sensors, original = run_saved(tmp_path)
    line = original.program.__code__.co_firstlineno
    edited = program_module(
        tmp_path,
        top="# a header comment\n\n\n# grows the file by many lines\n" * 5,
        pad=COMMENTS,
        counter_pad=COMMENTS,
    )
    assert edited.program.__code__.co_firstlineno > line + 10  # every call site moved (and its bytecode)
    resumed = AggregateEngine(edited.program, 2, 12)
    resumed.load_state_dict(sd)
    for _ in range(3):  # identical to the uninterrupted engine, round after round
        for a, b in zip(eng.step(topo, sensors), resumed.step(topo, sensors), strict=True):
            assert torch.equal(a, b)
    assert set(resumed.state_dict()["state"]) == set(sd["state"])


def test_checkpoint_of_a_structurally_changed_program_fails_loudly(tmp_path):
    eng, sd, topo, sensors, _ = run_saved(tmp_path)
    changed = program_module(tmp_path, extra="\n    first = counter(7)")  # a new call before the loop's
    resumed = AggregateEngine(changed.program, 2, 12)
    resumed.load_state_dict(sd)
    with pytest.raises(StateMismatchError, match=r"lacks: '.*counter.*'.*go unused: '.*'") as err:
        resumed.step(topo, sensors)
    assert isinstance(err.value, ValueError)
    assert resumed.round_count == sd["round_count"]  # nothing was updated ...
    with pytest.raises(StateMismatchError):
        resumed.step(topo, sensors)  # ... and it keeps refusing
    resumed.reset()  # a deliberate fresh start is allowed
    resumed.step(topo, sensors)

    # a value of another arity at the same key (the counter now keeps a pair)
    paired = program_module(tmp_path, counter_body="rep((0, 0), lambda r: (r[0] + step, r[1]))[0]")
    resumed = AggregateEngine(paired.program, 2, 12)
    resumed.load_state_dict(sd)
    with pytest.raises(StateMismatchError, match="do not fit"):
        resumed.step(topo, sensors)

    # only calls added after all the old ones: every loaded key is used, the new ones start afresh
    grown = program_module(tmp_path, tail="\n    extra = counter(7)")
    resumed = AggregateEngine(grown.program, 2, 12)
    resumed.load_state_dict(sd)
    for a, b in zip(eng.step(topo, sensors), resumed.step(topo, sensors), strict=True):
        assert torch.equal(a, b)


def test_old_and_unknown_state_formats_are_refused(tmp_path):
    _, sd, _, _, original = run_saved(tmp_path)
    old = {k: v for k, v in sd.items() if k not in ("format", "key_scheme")}
    old["state"] = {"rep|edited_program.py:counter:9@12#0": {"values": [torch.zeros(24)]}}  # how keys used to be
    eng = AggregateEngine(original.program, 2, 12)
    with pytest.raises(ValueError, match=r"format 1 .*reads only format 2"):
        eng.load_state_dict(old)
    with pytest.raises(ValueError, match=r"format 3 .*reads only format 2"):
        eng.load_state_dict({**sd, "format": 3})
    with pytest.raises(ValueError, match="key scheme 'other'"):
        eng.load_state_dict({**sd, "key_scheme": "other"})
    assert eng.round_count == 0 and not eng.state_dict()["state"]


def test_keys_are_call_paths():
    def helper():
        return rep(0, lambda r: r + 1)

    def with_loop():
        d = distance_to(mid() == 0)
        out = []
        for _ in range(3):
            out.append(helper())
        return d, out

    def with_comprehension():  # Python 3.12 inlines comprehensions: their frame must not matter
        return distance_to(mid() == 0), [helper() for _ in range(3)]

    topo = knn(torch.rand(1, 6, 2), k=2)
    keys = []
    for program in (with_loop, with_comprehension):
        eng = AggregateEngine(program, 1, 6)
        eng.step(topo, rounds=2)
        keys.append(sorted(k.split("/", 1)[1] for k in eng.state_dict()["state"]))
    assert keys[0] == keys[1]
    helpers = [k.rsplit(".", 1)[-1] for k in keys[0] if "helper" in k]
    assert helpers == ["helper:1/rep:0", "helper:2/rep:0", "helper:3/rep:0"]  # distance_to is call 0
    assert all(":" in step and "@" not in step for key in keys[0] for step in key.split("/"))


# ---- folds and observations --------------------------------------------------------------------------------


def test_hood_identities_on_empty_neighbourhood_and_include_self():
    topo = knn(torch.rand(1, 4, 2), k=2)
    x = torch.tensor([[3.0, 1.0, 2.0, 5.0]])

    def program():
        nf = nbr(sense("x"))
        return (
            min_hood(nf),
            max_hood(nf),
            sum_hood(nf),
            mean_hood(nf),
            any_hood(nf > 0),
            all_hood(nf > 0),
            min_hood(nf, include_self=True),
            sum_hood(nf, include_self=True),
            nbr_vector()[argmin_hood(nf)],
            foldhood(0.0, torch.add, nf, include_self=True),
        )

    eng = AggregateEngine(program, 1, 4)
    r = eng.step(topo, {"x": x})  # round 1: no neighbour exported yet
    assert (r[0] == math.inf).all() and (r[1] == -math.inf).all() and (r[2] == 0).all() and (r[3] == 0).all()
    assert not r[4].any() and r[5].all() and torch.equal(r[6], x) and torch.equal(r[7], x)
    assert (r[8] == 0).all() and torch.equal(r[9], x)
    r = eng.step(topo, {"x": x})
    nv = x[0][topo.idx[0]]
    assert torch.equal(r[0][0], nv.min(-1).values) and torch.equal(r[2][0], nv.sum(-1))
    assert torch.allclose(r[3][0], nv.mean(-1)) and torch.equal(r[7][0], nv.sum(-1) + x[0])
    assert torch.equal(r[9][0], nv.sum(-1) + x[0])
    assert torch.equal(r[8][0], topo.vec[0, torch.arange(4), nv.argmin(-1)])


def test_sorted_neighbour_vectors_and_direction_to_against_bruteforce():
    pos = layouts(14, b=2, n=25)
    topo = knn(pos, k=5)
    obs = run_program(sorted_neighbour_vectors, pos, 1)
    ref, _ = knn_reference(pos.double().numpy(), 5)
    expected = np.stack([pos[b].numpy()[ref[b]] - pos[b].numpy()[:, None] for b in range(2)]).reshape(2, 25, 10)
    np.testing.assert_allclose(obs.numpy(), expected, atol=1e-6)
    src = {"s": mid_field(2, 25) == 0}
    vec = run_program(lambda: direction_to(sense("s")), pos, 40, sensors=src)
    for b in range(2):
        d = dist_to_sources(digraph(topo, b), [0], 25)
        for i in range(25):
            j = min(topo.idx[b, i].tolist(), key=lambda j: d[j])  # first minimum in distance order
            np.testing.assert_allclose(vec[b, i].numpy(), (pos[b, j] - pos[b, i]).numpy(), atol=1e-6)


# ---- G, C, S, T, channel -----------------------------------------------------------------------------------


def test_broadcast_spreads_the_nearest_sources_value():
    pos = layouts(15, b=2, n=50)
    topo = knn(pos, k=5, symmetric=True)
    src = (mid_field(2, 50) % 10) == 0
    val = torch.randn(2, 50)
    out, _ = run(lambda: broadcast(sense("s"), sense("v")), topo, 80, {"s": src, "v": val})
    for b in range(2):
        g = digraph(topo, b)
        per_src = {s: dist_to_sources(g, [s], 50) for s in src[b].nonzero().flatten().tolist()}
        for i in range(50):
            nearest = min(per_src, key=lambda s: per_src[s][i])
            if np.isfinite(per_src[nearest][i]):
                assert out[b, i] == val[b, nearest]


@pytest.mark.parametrize("seed", [0, 1])
def test_collect_count_equals_component_size(seed):
    pos = layouts(20 + seed, b=3, n=60)
    topo = radius(pos, 0.15)
    src = mid_field(3, 60) == 0
    program = lambda: collect(distance_to(sense("s")), 1)
    count, _ = run(program, topo, 150, {"s": src})
    sums, _ = run(lambda: collect(distance_to(sense("s")), sense("x")), topo, 150, {"s": src, "x": pos[..., 0]})
    for b in range(3):
        comp = nx.node_connected_component(digraph(topo, b).to_undirected(), 0)
        assert int(count[b, 0]) == len(comp)
        assert math.isclose(float(sums[b, 0]), float(pos[b, sorted(comp), 0].sum()), rel_tol=1e-4)


@pytest.mark.parametrize("metric", ["range", "hops"])
def test_elect_leaders_is_a_maximal_grain_independent_set(metric):
    pos = layouts(30, b=3, n=60)
    topo = knn(pos, k=5, symmetric=True)
    grain, m, w = (0.25, nbr_range, "weight") if metric == "range" else (3, hop_metric, None)
    eng = AggregateEngine(lambda: elect_leaders(grain, metric=m), 3, 60)
    leaders = eng.step(topo, rounds=150)
    assert torch.equal(eng.step(topo, rounds=5), leaders)  # converged (stable)
    for b in range(3):
        g = digraph(topo, b).to_undirected()
        lead = leaders[b].nonzero().flatten().tolist()
        assert lead
        if w is None:
            dist = dict(nx.all_pairs_shortest_path_length(g))
        else:
            dist = dict(nx.all_pairs_dijkstra_path_length(g, weight="weight"))
        for i in lead:
            for j in lead:
                if i != j:
                    assert dist[i].get(j, math.inf) >= grain - 1e-6
        for v in range(60):
            assert min(dist[v].get(i, math.inf) for i in lead) < grain
        # and exactly the greedy maximal independent set in decreasing priority (the default hash of the id)
        prio = ((np.arange(60) * 2654435761) % 4294967296).tolist()
        greedy: list[int] = []
        for v in sorted(range(60), key=lambda v: -prio[v]):
            if all(dist[v].get(i, math.inf) >= grain for i in greedy):
                greedy.append(v)
        assert sorted(greedy) == lead


def test_channel_marks_the_band_on_a_grid():
    side = 11
    xs = torch.stack(torch.meshgrid(torch.arange(float(side)), torch.arange(float(side)), indexing="ij"), -1)
    pos = xs.reshape(1, -1, 2)
    topo = radius(pos, 1.0)  # 4-neighbour grid, unit weights
    n = side * side
    ids = torch.arange(n)
    src, dst = ids == 2 * side + 3, ids == 6 * side + 8
    for width in (0.0, 1.0, 2.0):
        out, _ = run(lambda w=width: channel(sense("s"), sense("d"), w), topo, 60, {"s": src[None], "d": dst[None]})
        g = digraph(topo, 0).to_undirected()
        ds = nx.single_source_dijkstra_path_length(g, int(src.nonzero()))
        dd = nx.single_source_dijkstra_path_length(g, int(dst.nonzero()))
        total = ds[int(dst.nonzero())]
        band = [v for v in range(n) if ds[v] + dd[v] <= total + 1e-9]
        near = nx.multi_source_dijkstra_path_length(g, band)
        expected = {v for v in range(n) if near[v] <= width + 1e-9}
        assert set(out[0].nonzero().flatten().tolist()) == expected
    # the band of a 4-grid is the rectangle spanned by source and destination
    assert len(band) == 5 * 6


def test_timer_and_decay():
    topo = knn(torch.rand(1, 3, 2), k=2)
    eng = AggregateEngine(lambda: (timer(3), decay(1.0, 0.25)), 1, 3)
    seen = [tuple(float(x[0, 0]) for x in eng.step(topo)) for _ in range(5)]
    assert seen == [(2, 0.75), (1, 0.5), (0, 0.25), (0, 0.0), (0, 0.0)]


def test_primitives_outside_a_round_raise():
    with pytest.raises(RuntimeError):
        nbr(torch.zeros(1, 1))
