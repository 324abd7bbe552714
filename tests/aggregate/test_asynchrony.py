"""Open populations, asynchronous rounds and an imperfect channel (``scarlib.aggregate.asynchrony``), held to
independent references: an event-driven per-device simulation (numpy + heapq, its own clocks, mailboxes and
gradient / hop-count updates) fed the same random draws, networkx on the surviving graph, and hand-computed
tables of what each device hears."""

from __future__ import annotations

import heapq
import math
from typing import Any

import networkx as nx
import numpy as np
import pytest
import torch

from scarlib.aggregate import (
    AggregateEngine,
    Channel,
    Clocks,
    branch,
    knn,
    mid,
    min_hood,
    mux,
    nbr,
    radius,
    reify_hood,
    rep,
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
    timer,
)

F32 = np.float32
INF = F32(np.inf)


def positions(seed: int, b: int, n: int) -> torch.Tensor:
    return torch.rand(b, n, 2, generator=torch.Generator().manual_seed(seed))


def same(a: Any, b: Any) -> bool:
    """Bit-equal trees of tensors."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


# ---- 1. the defaults are the lock-step engine, bit for bit -----------------------------------------------------

PROGRAMS = {
    "distance_to": lambda: distance_to(sense("s")),
    "hops": lambda: distance_to(sense("s"), hop_metric),
    "broadcast": lambda: broadcast(sense("s"), sense("v")),
    "collect": lambda: collect(distance_to(sense("s")), 1.0),
    "elect_leaders": lambda: elect_leaders(0.3),
    "decay": lambda: decay(sense("v"), 0.1),
    "channel": lambda: channel(sense("s"), sense("d"), 0.1),
    "direction_to": lambda: direction_to(sense("s")),
    "branch_share": lambda: branch(
        mid() % 2 == 0,
        lambda: sum_hood(nbr(sense("v"))),
        lambda: share(0.0, lambda nv: min_hood(nv) + sense("v")),
    ),
}


@pytest.mark.parametrize("name", sorted(PROGRAMS))
def test_no_op_alive_clocks_and_perfect_channel_give_the_lock_step_tensors(name):
    b, n = 2, 40
    pos = positions(1, b, n)
    g = torch.Generator().manual_seed(2)
    sensors = {
        "s": torch.arange(n).expand(b, n) < 2,
        "d": torch.arange(n).expand(b, n) == n - 1,
        "v": torch.rand(b, n, generator=g),
    }
    # the topology moves every 5 rounds (slots change neighbours), an env is reset in the middle
    topos = [knn(pos + 0.05 * torch.rand(b, n, 2, generator=g), k=5, symmetric=True) for _ in range(6)]
    everyone = torch.ones(b, n, dtype=torch.bool)
    variants = {
        "alive": ({}, {"alive": everyone}),
        "fires": ({}, {"fires": everyone}),
        "clocks": ({}, {"fires": Clocks(b, n, period=1)}),
        "channel": ({"channel": Channel()}, {}),
        "all": ({"channel": Channel(loss=0.0, delay=0, max_age=None)}, {"alive": everyone, "fires": Clocks(b, n)}),
    }
    plain = AggregateEngine(PROGRAMS[name], b, n)
    others = {k: (AggregateEngine(PROGRAMS[name], b, n, **ctor), step) for k, (ctor, step) in variants.items()}
    for r in range(30):
        topo = topos[r // 5]
        if r == 17:
            for eng in [plain, *(e for e, _ in others.values())]:
                eng.reset(torch.tensor([True, False]))
        want = plain.step(topo, sensors)
        for k, (eng, step) in others.items():
            assert same(eng.step(topo, sensors, **step), want), (name, k, r)
    # and the state a checkpoint sees is the same
    for k, (eng, _) in others.items():
        a, z = plain.state_dict()["state"], eng.state_dict()["state"]
        assert a.keys() == z.keys(), k
        for key in a:
            assert same(a[key]["values"], z[key]["values"]), (k, key)


# ---- 2. against an event-driven simulation, with the same draws --------------------------------------------


def ref_neighbours(pos: np.ndarray, alive: np.ndarray, i: int, k: int) -> list[int]:
    """The k nearest alive other devices of i, by (squared distance, index), float32 as the engine."""
    cand = [j for j in range(len(pos)) if j != i and alive[j]]
    d2 = [F32(F32(pos[j, 0] - pos[i, 0]) ** 2 + F32(pos[j, 1] - pos[i, 1]) ** 2) for j in cand]
    order = sorted(range(len(cand)), key=lambda s: (d2[s], cand[s]))
    return [cand[s] for s in order[:k]]


def ref_range(pos: np.ndarray, i: int, j: int) -> np.float32:
    """The link's length as the engine's float32 arithmetic gives it (the square root taken by torch, whose
    float32 ``sqrt`` is not always the correctly rounded one that numpy's is)."""
    vx, vy = F32(pos[j, 0] - pos[i, 0]), F32(pos[j, 1] - pos[i, 1])
    return F32(torch.tensor(F32(F32(vx * vx) + F32(vy * vy))).sqrt().item())


class Device:
    """One device of the reference: its own state, mailbox and the two programs' updates, written out by hand.

    ``distance_to`` is the library's (distance, hops) relaxation: ``nbr`` inside ``rep`` shares the state *before*
    the round's update; the share hop count shares the value it computes in the round."""

    def __init__(self, i: int, source: bool, n: int) -> None:
        self.i, self.source, self.n = i, source, n
        self.restart()

    def restart(self) -> None:
        self.d = self.h = self.hop = INF  # rep / share initial values
        self.fresh = True
        self.mail: dict[int, tuple[dict[str, np.float32], int]] = {}  # neighbour -> (its export, arrival round)
        self.last_export: dict[str, np.float32] | None = None
        zero_or_inf = F32(0.0) if self.source else INF
        self.out = (zero_or_inf, zero_or_inf)  # what a lone device with fresh state computes

    def fire(self, heard: list[tuple[dict[str, np.float32], np.float32]]) -> dict[str, np.float32]:
        """Run one round on the exports ``heard`` (with each link's range); return this round's export."""
        export = {"d": self.d, "h": self.h}
        nd = np.array([F32(m["d"] + w) for m, w in heard], dtype=F32)
        best = nd.min() if len(nd) else INF
        with np.errstate(invalid="ignore", over="ignore"):
            via = np.array(
                [F32(m["h"] + F32(F32(x - best) * F32(1e30))) for (m, _), x in zip(heard, nd, strict=True)], dtype=F32
            )
        hops = F32(np.maximum(via.min(), F32(0.0)) + F32(1.0)) if len(via) else INF
        ok = bool(best < INF) and bool(hops < self.n)
        self.d = F32(0.0) if self.source else (best if ok else INF)
        self.h = F32(0.0) if self.source else (hops if ok else INF)
        hop_heard = np.array([m["hop"] for m, _ in heard], dtype=F32)
        self.hop = F32(0.0) if self.source else F32((hop_heard.min() if len(hop_heard) else INF) + F32(1.0))
        export["hop"] = self.hop
        self.out = (self.d, self.hop)
        self.fresh = False
        self.last_export = export
        return export


def simulate(
    pos: list[np.ndarray],
    alive: np.ndarray,
    fires: np.ndarray,
    lost: np.ndarray,
    source: np.ndarray,
    k: int,
    channel: tuple[int, int | None] | None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Event-driven run of one environment: per round, messages due arrive (a heap of (arrival, sender)), then the
    devices whose clock ticks (or that just joined) fire. ``channel``: ``(delay, max_age)``, or ``None`` for the
    engine without a channel (a device hears each neighbour's latest export). Returns per round the outputs."""
    n = len(source)
    devs = [Device(i, bool(source[i]), n) for i in range(n)]
    heap: list[tuple[int, int, int, dict[str, np.float32]]] = []
    seq, outs = 0, []
    for t in range(len(pos)):
        nbrs = {i: ref_neighbours(pos[t], alive[t], i, k) if alive[t, i] else [] for i in range(n)}
        for dev in devs:
            if not alive[t, dev.i]:
                dev.restart()
            dev.mail = {j: m for j, m in dev.mail.items() if j in nbrs[dev.i]}  # a link that is gone forgets
        while heap and heap[0][0] == t:
            _, _, j, export = heapq.heappop(heap)
            for i in range(n):
                if j in nbrs[i] and not lost[t, i, j]:
                    devs[i].mail[j] = (export, t)
        firing = [d for d in devs if alive[t, d.i] and (fires[t, d.i] or d.fresh)]
        heard_by = {}
        for d in firing:
            heard = []
            for j in nbrs[d.i]:
                if channel is None:
                    m = devs[j].last_export
                else:
                    got = d.mail.get(j)
                    max_age = channel[1]
                    m = got[0] if got is not None and (max_age is None or t - got[1] < max_age) else None
                if m is not None:
                    heard.append((m, ref_range(pos[t], d.i, j)))
            heard_by[d.i] = heard
        for d in firing:  # everyone reads before anyone's export changes
            export = d.fire(heard_by[d.i])
            if channel is not None:
                heapq.heappush(heap, (t + 1 + channel[0], seq, d.i, export))
                seq += 1
        outs.append((np.array([d.out[0] for d in devs]), np.array([d.out[1] for d in devs])))
    return outs


def share_hops() -> torch.Tensor:
    return share(math.inf, lambda nh: mux(sense("s"), 0.0, min_hood(nh) + 1.0))


@pytest.mark.parametrize(
    "loss, delay, max_age",
    [(None, 0, None), (0.0, 0, None), (0.3, 0, None), (0.25, 2, 3), (0.4, 1, 1), (0.1, 3, None)],
    ids=["no-channel", "perfect", "loss", "loss-delay-stale", "fresh-only", "long-delay"],
)
def test_engine_equals_event_driven_simulation_round_by_round(loss, delay, max_age):
    b, n, k, rounds = 2, 30, 4, 70
    g = torch.Generator().manual_seed(11)
    pos0 = positions(10, b, n)
    # the world: devices die at round 15 (a source among them), some rejoin at 35, all at 50; positions drift
    alive = torch.ones(rounds, b, n, dtype=torch.bool)
    dead = torch.rand(b, n, generator=g) < 0.3
    dead[0, 0] = True  # one of env 0's two sources
    back = dead & (torch.rand(b, n, generator=g) < 0.5)
    alive[15:35] = ~dead
    alive[35:50] = ~dead | back
    drift = [pos0 + 0.08 * torch.rand(b, n, 2, generator=g) for _ in range(4)]
    pos = [drift[min(t // 20, 3)] for t in range(rounds)]
    # the clocks and the losses, drawn up front and fed to both
    clocks = Clocks(b, n, period=torch.randint(1, 4, (b, n), generator=g), jitter=1, fire_prob=0.8, seed=5)
    fires = torch.stack([clocks.tick() for _ in range(rounds)])
    lost = torch.rand(rounds, b, n, n, generator=g) < (loss or 0.0)
    source = torch.zeros(b, n, dtype=torch.bool)
    source[0, [0, 7]] = True
    source[1, 3] = True

    topos = [knn(pos[t], k=k, alive=alive[t]) for t in range(rounds)]
    ch = None
    if loss is not None:
        ch = Channel.replay((lost[t].gather(2, topos[t].idx) for t in range(rounds)), delay=delay, max_age=max_age)
    eng = AggregateEngine(lambda: (distance_to(sense("s")), share_hops()), b, n, channel=ch)
    got = []
    for t in range(rounds):
        assert torch.equal(topos[t].masked(alive[t]).idx, topos[t].idx)  # the slots the loss draws refer to
        d, h = eng.step(topos[t], {"s": source}, alive=alive[t], fires=fires[t])
        got.append((d.numpy(), h.numpy()))
    assert any(bool((fires[t] != fires[0]).any()) for t in range(rounds))  # asynchronous indeed
    for e in range(b):
        ref = simulate(
            [p[e].numpy() for p in pos],
            alive[:, e].numpy(),
            fires[:, e].numpy(),
            lost[:, e].numpy(),
            source[e].numpy(),
            k,
            None if loss is None else (delay, max_age),
        )
        for t in range(rounds):
            for what, (x, y) in zip(("distance_to", "share hops"), zip(got[t], ref[t], strict=True), strict=True):
                x = x[e]
                assert np.array_equal(x, y), f"env {e} round {t} {what}: engine {x} vs reference {y}"
    # not trivial: devices off the sources knew finite distances in many rounds
    assert sum(int((np.isfinite(d) & (d > 0)).sum()) for d, _ in got) > 4 * rounds


# ---- 3. self-stabilisation after failures and rejoins, against networkx on the surviving graph -------------

R = 0.22  # radius of the topology below: about 9 neighbours each, a few stragglers apart
GRAIN = 0.3


def blocks() -> tuple[torch.Tensor, ...]:
    s = sense("s")
    return (
        distance_to(s),
        distance_to(s, hop_metric),
        broadcast(s, sense("v")),
        collect(distance_to(s), 1.0),
        elect_leaders(GRAIN),
        timer(30),
    )


def full_graph(topo, e: int) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(topo.n))
    idx, mask, dist = topo.idx[e].numpy(), topo.mask[e].numpy(), topo.dist[e].double().numpy()
    for i in range(topo.n):
        for s in range(topo.k):
            if mask[i, s]:
                g.add_edge(i, int(idx[i, s]), weight=float(dist[i, s]))
    return g


def check_blocks(out, full: list[nx.Graph], alive: torch.Tensor, source: torch.Tensor, v: torch.Tensor) -> None:
    """Every block on the alive devices equals its networkx answer on the subgraph of the alive devices; a dead
    device reads what a lone device reads."""
    dist, hops, value, count, leaders, _ = out
    n = alive.shape[1]
    prio = ((np.arange(n) * 2654435761) % 4294967296).tolist()
    for e, graph in enumerate(full):
        live = alive[e].nonzero().view(-1).tolist()
        g = graph.subgraph(live)
        srcs = [i for i in live if source[e, i]]
        want_d = dict(nx.multi_source_dijkstra_path_length(g, srcs, weight="weight")) if srcs else {}
        want_h = dict(nx.multi_source_dijkstra_path_length(g, srcs, weight=lambda *_: 1)) if srcs else {}
        for i in live:
            assert math.isclose(float(dist[e, i]), want_d.get(i, math.inf), rel_tol=1e-5, abs_tol=1e-6), (e, i)
            assert float(hops[e, i]) == want_h.get(i, math.inf), (e, i)
            nearest = [s for s in srcs if nx.has_path(g, s, i)]
            if not nearest:
                assert float(value[e, i]) == 0.0 and float(count[e, i]) == 1.0, (e, i)
            elif len(srcs) == 1:
                assert float(value[e, i]) == float(v[e, srcs[0]]), (e, i)
        for s in srcs:
            if len(srcs) == 1:
                assert float(count[e, s]) == len(nx.node_connected_component(g, s)), (e, s)
        # S: exactly the greedy maximal GRAIN-independent set, in decreasing priority, of the surviving graph
        far = dict(nx.all_pairs_dijkstra_path_length(g, weight="weight"))
        greedy: list[int] = []
        for i in sorted(live, key=lambda i: -prio[i]):
            if all(far[i].get(j, math.inf) >= GRAIN for j in greedy):
                greedy.append(i)
        assert sorted(greedy) == [i for i in live if leaders[e, i]], e
        for i in set(range(n)) - set(live):  # dead: alone, with fresh state
            lone = 0.0 if source[e, i] else math.inf
            assert float(dist[e, i]) == lone and float(hops[e, i]) == lone and bool(leaders[e, i])


@pytest.mark.parametrize("mode", ["lock-step", "async-lossy"])
def test_blocks_self_stabilise_on_the_surviving_graph_after_failures_and_rejoins(mode):
    b, n = 2, 60
    pos = positions(21, b, n)
    g = torch.Generator().manual_seed(22)
    source = torch.zeros(b, n, dtype=torch.bool)
    source[0, [0, 1]] = True  # env 0 loses one of its two sources, env 1 its only one
    source[1, 0] = True
    sensors = {"s": source, "v": torch.rand(b, n, generator=g)}
    topo = radius(pos, R)
    full = [full_graph(topo, e) for e in range(b)]
    dead = torch.rand(b, n, generator=g) < 0.25
    dead[:, 0] = True
    dead[0, 1] = False
    assert 0.2 <= float(dead.float().mean()) <= 0.35
    everyone = torch.ones(b, n, dtype=torch.bool)
    if mode == "lock-step":
        eng, clocks, settle = AggregateEngine(blocks, b, n), None, 200
    else:
        ch = Channel(loss=0.2, delay=1, max_age=None, seed=3)
        eng, settle = AggregateEngine(blocks, b, n, channel=ch), 700
        clocks = Clocks(b, n, period=torch.randint(1, 4, (b, n), generator=g), jitter=1, seed=4)

    def run(alive: torch.Tensor, rounds: int, alive_topo: bool = False):
        t = radius(pos, R, alive=alive) if alive_topo else topo
        return eng.step(t, sensors, rounds=rounds, alive=alive, fires=clocks)

    check_blocks(run(everyone, settle), full, everyone, source, sensors["v"])
    # failures: 20-35% of the devices, sources among them; the engine is given the full topology and the mask
    out = run(~dead, settle)
    check_blocks(out, full, ~dead, source, sensors["v"])
    assert not out[0][1][~dead[1]].isfinite().any()  # env 1 has no source left: no finite distance
    assert same(run(~dead, 10, alive_topo=True), out) or mode != "lock-step"  # a topology of the alive: the same
    # rejoins: the dead come back with fresh state (their timers restart), then everything converges again
    out = run(everyone, 10)
    if mode == "lock-step":
        assert torch.equal(out[5], torch.where(dead, 20, 0))
    check_blocks(run(everyone, settle), full, everyone, source, sensors["v"])


# ---- 4. hand-computed: what each device hears ------------------------------------------------------------

LINE = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])  # 0 - 1 - 2; slots: 0 [1, -], 1 [0, 2], 2 [1, -]


def heard() -> tuple[torch.Tensor, torch.Tensor]:
    """Each device's count of its own firings, and what it hears: 10 * a neighbour's count + its id."""
    c = rep(0, lambda r: r + 1)
    return c, reify_hood(nbr(c * 10 + mid()), fill=-1)


def test_loss_delay_and_staleness_by_hand():
    topo = radius(LINE, 1.5)
    lost = torch.zeros(9, 1, 3, 2, dtype=torch.bool)
    lost[2, 0, 0, 0] = True  # round 2: 0 loses 1's message (the first that would arrive)
    lost[3, 0, 1, 1] = True  # round 3: 1 loses 2's message
    lost[5:7, 0, 1, 1] = True  # rounds 5 and 6: 1 loses 2's messages
    eng = AggregateEngine(heard, 1, 3, channel=Channel.replay(lost, delay=1, max_age=2))
    # everyone fires every round: device j's export of round t is 10 (t + 1) + j, and arrives at round t + 2;
    # a value is used in the round it arrives and the next one (max_age 2)
    want_1 = [
        [-1, -1],  # round 0: nothing sent yet
        [-1, -1],  # round 1: round 0's messages are still on their way
        [10, 12],
        [20, 12],  # 2's message lost: its previous one, one round old, still counts
        [30, 32],
        [40, 32],  # lost again: one round old, still counts
        [50, -1],  # lost again: now two rounds old, gone
        [60, 62],
        [70, 72],
    ]
    want_0 = [[-1, -1], [-1, -1], [-1, -1], [21, -1], [31, -1], [41, -1], [51, -1], [61, -1], [71, -1]]
    for t in range(9):
        c, h = eng.step(topo)
        assert c.tolist() == [[t + 1] * 3]
        assert h[0, 1].tolist() == want_1[t], t
        assert h[0, 0].tolist() == want_0[t], t
        assert h[0, 2].tolist() == ([-1, -1] if t < 2 else [10 * (t - 1) + 1, -1]), t


def test_sleeping_dying_and_rejoining_devices_by_hand():
    topo = radius(LINE, 1.5)
    eng = AggregateEngine(heard, 1, 3)  # no channel: a device hears its neighbours' latest exports
    T, F = True, False
    plan = [  # (fires, alive, counts, what 0, 1 and 2 hear)
        ([T, T, F], None, [1, 1, 1], [[-1, -1], [-1, -1], [-1, -1]]),  # the first round: everyone joins, fires
        ([T, T, F], None, [2, 2, 1], [[11, -1], [10, 12], [-1, -1]]),  # 2 sleeps: its output is kept
        ([T, T, F], None, [3, 3, 1], [[21, -1], [20, 12], [-1, -1]]),  # 1 still hears 2's latest export
        ([T, T, T], None, [4, 4, 2], [[31, -1], [30, 12], [31, -1]]),
        ([T, T, F], [F, T, T], [1, 5, 2], [[-1, -1], [22, -1], [31, -1]]),  # 0 dead: alone, afresh; 1's slots shift
        ([F, T, F], None, [1, 6, 2], [[51, -1], [-1, 22], [31, -1]]),  # 0 rejoins (fires): restarts; exported nothing
        ([T, T, F], None, [2, 7, 2], [[61, -1], [10, 22], [31, -1]]),
    ]
    for t, (fires, alive, counts, hears) in enumerate(plan):
        c, h = eng.step(topo, fires=torch.tensor([fires]), alive=None if alive is None else torch.tensor([alive]))
        assert c.tolist() == [counts], t
        assert h[0].tolist() == hears, t


def test_mailboxes_follow_the_neighbours_id_not_the_slot():
    # device 0 hears two neighbours; they swap slots, then one is replaced by a newcomer
    a = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [9.0, 9.0]]])  # 0's slots: [1, 2]
    b = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [0.0, 2.0], [9.0, 9.0]]])  # 1 moved away: [2, 1]
    c = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [9.0, 9.0], [0.0, 2.5]]])  # 2 gone, 3 in its place: [1, 3]
    assert [knn(p, k=2).idx[0, 0].tolist() for p in (a, b, c)] == [[1, 2], [2, 1], [1, 3]]
    eng = AggregateEngine(heard, 1, 4, channel=Channel())  # a perfect channel: only who sends matters
    quiet = torch.tensor([[True, False, False, False]])  # after the first two rounds, only 0 fires
    eng.step(knn(a, k=2), rounds=2)
    _, h = eng.step(knn(a, k=2), fires=quiet)
    assert h[0, 0].tolist() == [21, 22]  # round 2: the exports of round 1
    _, h = eng.step(knn(b, k=2), fires=quiet)
    assert h[0, 0].tolist() == [22, 21]  # nothing new arrives: each value follows its sender into its new slot
    _, h = eng.step(knn(c, k=2), fires=quiet)
    assert h[0, 0].tolist() == [21, -1]  # the newcomer 3 has sent nothing since it became a neighbour


# ---- 5. topologies of the alive --------------------------------------------------------------------------


@pytest.mark.parametrize("n, method", [(50, "brute"), (500, "brute"), (500, "grid"), (500, "kdtree"), (1000, "auto")])
@pytest.mark.parametrize("symmetric", [False, True])
def test_knn_of_the_alive_equals_knn_of_the_alive_alone(n, method, symmetric):
    if method == "kdtree":
        pytest.importorskip("scipy")
    g = torch.Generator().manual_seed(n)
    pos = torch.rand(3, n, 2, generator=g) * n**0.5
    alive = torch.rand(3, n, generator=g) > 0.3
    alive[2, 3:] = False  # env 2: three alive, fewer than k
    t = knn(pos, k=5, method=method, alive=alive, symmetric=symmetric)
    for e in range(3):
        keep = alive[e].nonzero().view(-1)
        sub = knn(pos[e : e + 1, keep], k=5, method="brute", symmetric=symmetric)
        kk = sub.k
        assert torch.equal(t.mask[e, keep, :kk], sub.mask[0]) and not t.mask[e, keep, kk:].any()
        assert torch.equal(t.idx[e, keep, :kk][sub.mask[0]], keep[sub.idx[0][sub.mask[0]]])
        assert torch.equal(t.dist[e, keep, :kk], sub.dist[0])
        assert not t.mask[e, ~alive[e]].any()
    everyone = knn(pos, k=5, method=method, symmetric=symmetric, alive=torch.ones_like(alive))
    plain = knn(pos, k=5, method=method, symmetric=symmetric)
    assert all(
        torch.equal(x, y)
        for x, y in zip((everyone.idx, everyone.mask, everyone.vec), (plain.idx, plain.mask, plain.vec), strict=True)
    )


def test_radius_of_the_alive_is_the_masked_radius_and_masked_compacts():
    pos = positions(5, 2, 80)
    alive = torch.rand(2, 80, generator=torch.Generator().manual_seed(6)) > 0.3
    a, m = radius(pos, 0.2, alive=alive), radius(pos, 0.2).masked(alive)
    for t in (a, m):  # valid slots first, nearest first, a dead device neither has nor is a neighbour
        assert not (t.mask[..., 1:] & ~t.mask[..., :-1]).any()
        assert (t.dist[..., 1:] >= t.dist[..., :-1])[t.mask[..., 1:]].all()
        assert not t.mask[~alive].any() and alive.gather(1, t.idx.flatten(1)).view_as(t.mask)[t.mask].all()
    k = a.k
    assert torch.equal(m.mask[..., :k], a.mask) and not m.mask[..., k:].any()
    assert torch.equal(m.idx[..., :k][a.mask], a.idx[a.mask]) and torch.equal(m.dist[..., :k], a.dist)


# ---- 6. clocks, checkpoints, reset ------------------------------------------------------------------------


def test_clocks_periods_jitter_probability_and_replay():
    b, n, rounds = 2, 50, 120
    period = torch.randint(1, 6, (b, n), generator=torch.Generator().manual_seed(1))
    clocks = Clocks(b, n, period=period, seed=2)
    ticks = torch.stack([clocks.tick() for _ in range(rounds)])
    for e in range(b):
        for i in range(n):
            when = ticks[:, e, i].nonzero().view(-1)
            assert int(when[0]) < int(period[e, i])  # a random phase within the first period
            assert (when.diff() == period[e, i]).all()  # then every period
    jit = Clocks(b, n, period=4, jitter=2, seed=3)
    ticks = torch.stack([jit.tick() for _ in range(rounds)])
    gaps = torch.cat([ticks[:, e, i].nonzero().view(-1).diff() for e in range(b) for i in range(n)])
    assert int(gaps.min()) >= 2 and int(gaps.max()) <= 6 and len(set(gaps.tolist())) == 5
    maybe = Clocks(b, n, period=1, fire_prob=0.3, seed=4)
    rate = torch.stack([maybe.tick() for _ in range(rounds)]).float().mean()
    assert 0.25 < float(rate) < 0.35
    assert torch.stack([Clocks(b, n).tick() for _ in range(3)]).all()  # period 1: everyone, every round
    # the same seed replays the same firings; a checkpoint goes on with them
    one, two = (
        Clocks(b, n, period=3, jitter=1, fire_prob=0.7, seed=9),
        Clocks(b, n, period=3, jitter=1, fire_prob=0.7, seed=9),
    )
    for _ in range(7):
        assert torch.equal(one.tick(), two.tick())
    sd = one.state_dict()
    later = [one.tick() for _ in range(5)]
    three = Clocks(b, n, period=3, jitter=1, fire_prob=0.7, seed=0)
    three.load_state_dict(sd)
    assert all(torch.equal(x, three.tick()) for x in later)


def test_checkpoint_of_an_asynchronous_lossy_engine_restores_bit_identically():
    b, n = 2, 40
    pos = positions(8, b, n)
    program = lambda: (distance_to(sense("s")), broadcast(sense("s"), mid() * 1.0), share_hops())
    sensors = {"s": torch.arange(n).expand(b, n) < 2}
    alive = torch.rand(b, n, generator=torch.Generator().manual_seed(1)) > 0.2
    a = AggregateEngine(program, b, n, channel=Channel(loss=0.3, delay=2, max_age=4, seed=1))
    clocks = Clocks(b, n, period=2, jitter=1, fire_prob=0.9, seed=2)
    a.step(knn(pos, k=4), sensors, rounds=9, fires=clocks)
    a.step(knn(pos, k=4, alive=alive), sensors, rounds=4, fires=clocks, alive=alive)
    sd, csd = a.state_dict(), clocks.state_dict()
    z = AggregateEngine(program, b, n, channel=Channel(loss=0.3, delay=2, max_age=4, seed=99))
    z.load_state_dict(sd)
    clocks_z = Clocks(b, n, period=2, jitter=1, fire_prob=0.9, seed=77)
    clocks_z.load_state_dict(csd)
    moved = knn(pos + 0.1, k=4)  # and a new topology: the restored mailboxes are remapped by device id
    for _ in range(6):
        assert same(a.step(moved, sensors, fires=clocks), z.step(moved, sensors, fires=clocks_z))


def test_reset_with_a_channel_restarts_the_env_and_drops_its_messages_in_flight():
    b, n = 2, 30
    topo = knn(positions(4, b, n), k=4)
    sensors = {"s": torch.arange(n).expand(b, n) == 0}
    program = lambda: (distance_to(sense("s")), share_hops())
    make = lambda: AggregateEngine(program, b, n, channel=Channel(delay=2, max_age=3))
    clocks = lambda: Clocks(b, n, period=2, phase=torch.arange(n).expand(b, n) % 2)  # back in phase every 2 rounds
    eng, ck = make(), clocks()
    twin, ck_twin = make(), clocks()  # the same run, without the reset
    eng.step(topo, sensors, rounds=20, fires=ck)
    twin.step(topo, sensors, rounds=20, fires=ck_twin)
    eng.reset(torch.tensor([True, False]))
    fresh, ck_fresh = make(), clocks()  # what env 0 must now do: start afresh, nothing of the past arriving
    for t in range(12):
        got = eng.step(topo, sensors, fires=ck)
        other, new = twin.step(topo, sensors, fires=ck_twin), fresh.step(topo, sensors, fires=ck_fresh)
        for x, y, z in zip(got, other, new, strict=True):
            assert torch.equal(x[0], z[0]), t  # env 0: as a new engine
            assert torch.equal(x[1], y[1]), t  # env 1: untouched
        if t == 1:
            assert not torch.equal(got[0][0], other[0][0])  # (and the past would have shown)
