"""Structured tasks (teams, coverage): structure, observations, rewards and metrics against independent references.

References are built with plain ``math`` and networkx from the positions alone (k-nearest / radius graphs,
Dijkstra, BFS, connected components), never with the code under test.
"""

from __future__ import annotations

import math

import networkx as nx
import pytest
import torch
from _cli import make_task
from torchrl.envs.utils import check_env_specs, step_mdp

import scarlib
from scarlib.aggregate import AggregateEngine
from scarlib.envs.task import WorldState
from scarlib.tasks.coverage import coverage_observation
from scarlib.tasks.teams import teams_observation


# -- references ------------------------------------------------------------------------------------------------
def knn_graph(points: list[tuple[float, float]], k: int) -> nx.Graph:
    """Symmetric k-nearest graph (i - j when j is among i's k nearest or i among j's), weighted by distance."""
    g = nx.Graph()
    g.add_nodes_from(range(len(points)))
    for i, p in enumerate(points):
        near = sorted((math.dist(p, q), j) for j, q in enumerate(points) if j != i)[:k]
        for d, j in near:
            g.add_edge(i, j, weight=d)
    return g


def radius_graph(points: list[tuple[float, float]], r: float) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(len(points)))
    for i, p in enumerate(points):
        for j in range(i + 1, len(points)):
            if math.dist(p, points[j]) <= r:
                g.add_edge(i, j, weight=math.dist(p, points[j]))
    return g


def priority(i: int) -> int:
    """The stdlib's default election priority (a hash of the id)."""
    return (i * 2654435761) % 4294967296


def greedy_leaders(g: nx.Graph, grain: float) -> set[int]:
    """Greedy maximal grain-independent set in decreasing priority (the S block's fixed point)."""
    chosen: set[int] = set()
    for i in sorted(g.nodes, key=priority, reverse=True):
        dist = nx.single_source_dijkstra_path_length(g, i, cutoff=grain)
        if not any(j in chosen and d < grain for j, d in dist.items()):
            chosen.add(i)
    return chosen


def points_of(state: WorldState, b: int = 0) -> list[tuple[float, float]]:
    return [tuple(p) for p in state.positions[b].tolist()]


def converged_teams(n=24, grain=2.0, seed=0, rounds=80):
    task = make_task("teams", n_agents=n, grain=grain, spawn_rounds=rounds)
    state = task.spawn(2, torch.Generator().manual_seed(seed))
    return task, state


# -- teams -----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("grain", [1.0, 2.0, 3.5])
def test_teams_leaders_are_the_greedy_grain_independent_set(grain):
    task, state = converged_teams(grain=grain)
    for b in range(2):
        g = knn_graph(points_of(state, b), task.k)
        leaders = set(torch.nonzero(state.extras["leader"][b]).flatten().tolist())
        assert leaders == greedy_leaders(g, grain)
        for i in leaders:  # pairwise >= grain apart, every device < grain from a leader
            d = nx.single_source_dijkstra_path_length(g, i)
            assert all(d[j] >= grain - 1e-5 for j in leaders if j != i)
        cover = nx.multi_source_dijkstra_path_length(g, leaders)
        assert max(cover.values()) < grain


def test_teams_partition_is_the_nearest_leader_by_dijkstra():
    task, state = converged_teams(grain=2.0, seed=1)
    for b in range(2):
        g = knn_graph(points_of(state, b), task.k)
        leaders = set(torch.nonzero(state.extras["leader"][b]).flatten().tolist())
        _, paths = nx.multi_source_dijkstra(g, leaders)
        expected = [paths[i][0] for i in range(task.n_agents)]
        assert state.extras["team"][b].tolist() == expected
        sizes = task.team_sizes(state)[b]
        for lead in leaders:
            assert sizes[lead].item() == expected.count(lead)


def test_teams_rewards_by_hand():
    task, state = converged_teams(n=20, grain=1.5, seed=2)
    r = task.rewards(state, task.topology(state))
    assert set(r) == {"collision", "distance_to_leader"}
    pts = points_of(state)
    team = state.extras["team"][0].tolist()
    for i in range(task.n_agents):
        d_min = min(math.dist(pts[i], q) for j, q in enumerate(pts) if j != i)
        coll = 0.0 if d_min >= task.delta else max(2 * math.log(d_min / task.delta), task.collision_floor)
        assert r["collision"][0, i].item() == pytest.approx(coll, abs=1e-5)
        assert r["distance_to_leader"][0, i].item() == pytest.approx(-math.dist(pts[i], pts[team[i]]), abs=1e-5)


def test_teams_observation_points_along_the_team_route():
    task, state = converged_teams(n=24, grain=2.5, seed=3)
    eng = AggregateEngine(teams_observation, 2, task.n_devices)
    obs = eng.step(task.topology(state), task.sensors(state), rounds=60)
    k = task.k
    assert obs.shape == (2, task.n_agents, 2 * k + 3)
    for b in range(2):
        pts = points_of(state, b)
        g = knn_graph(pts, k)
        team = state.extras["team"][b].tolist()
        inside = g.edge_subgraph([(u, v) for u, v in g.edges if team[u] == team[v]]).copy()
        inside.add_nodes_from(g.nodes)
        leaders = set(torch.nonzero(state.extras["leader"][b]).flatten().tolist())
        dist, _ = nx.multi_source_dijkstra(inside, leaders)
        for i in range(task.n_agents):
            near = sorted((math.dist(pts[i], q), j) for j, q in enumerate(pts) if j != i)
            assert obs[b, i, :2].tolist() == pytest.approx(
                [pts[near[0][1]][0] - pts[i][0], pts[near[0][1]][1] - pts[i][1]], abs=1e-5
            )
            vec = obs[b, i, 2 * k : 2 * k + 2]
            assert obs[b, i, -1].item() == float(i in leaders)
            if i in leaders:
                assert vec.tolist() == [0.0, 0.0]
                continue
            assert vec.norm().item() == pytest.approx(dist[i], rel=1e-4)  # the route's length
            hops = [j for j in inside[i] if dist[j] + inside[i][j]["weight"] == pytest.approx(dist[i], rel=1e-5)]
            hop_dirs = [(pts[j][0] - pts[i][0], pts[j][1] - pts[i][1]) for j in hops]
            unit = (vec / vec.norm()).tolist()
            assert any(
                unit == pytest.approx([x / math.hypot(x, y), y / math.hypot(x, y)], abs=1e-4) for x, y in hop_dirs
            )


def test_teams_metrics_by_hand():
    task, state = converged_teams(n=24, grain=2.0, seed=4)
    m = task.metrics(state, task.topology(state))
    for b in range(2):
        team = state.extras["team"][b].tolist()
        leaders = sorted(set(team))
        sizes = [team.count(lead) for lead in leaders]
        mean = sum(sizes) / len(sizes)
        assert m["n_teams"][b].item() == len(leaders) == int(state.extras["leader"][b].sum())
        assert m["team_size_std"][b].item() == pytest.approx(
            math.sqrt(sum((s - mean) ** 2 for s in sizes) / len(sizes)), abs=1e-5
        )
        pts = points_of(state, b)
        expected = sum(math.dist(pts[i], pts[team[i]]) for i in range(task.n_agents)) / task.n_agents
        assert m["leader_distance_mean"][b].item() == pytest.approx(expected, abs=1e-5)
        assert m["leader_churn"][b].item() == 0.0


def test_teams_churn_counts_flips_and_stays_put_when_still():
    task, state = converged_teams(n=24, grain=2.0, seed=5)
    gen = torch.Generator().manual_seed(0)
    still = torch.full((2, task.n_agents), 8)
    for _ in range(3):
        state = task.move(state, still, gen)
    assert state.extras["churn"].tolist() == [0.0, 0.0]  # converged: a still world re-elects the same leaders
    before = state.extras["leader"].clone()
    state.positions[0, :] *= 0.5  # squeeze env 0: leaders closer than the grain must resign
    state = task.move(state, still, gen)
    state = task.move(state, still, gen)
    flips = (state.extras["leader"] != before).float().sum(-1) / task.n_agents
    assert state.extras["churn"][0].item() >= flips[0].item() > 0
    assert state.extras["churn"][1].item() == 0.0


def test_teams_heuristic_by_hand():
    task = make_task("teams", n_agents=10)
    k = task.k
    obs = torch.zeros(1, 4, 2 * k + 3)
    obs[0, :, :2] = torch.tensor([1.0, 0.0])  # nearest neighbour 1 away, to the east
    obs[0, 0, 2 * k : 2 * k + 2] = torch.tensor([0.0, 2.0])  # leader to the north, far -> N (0)
    obs[0, 1, 2 * k : 2 * k + 2] = torch.tensor([0.0, 0.2])  # leader close (< 1.5 delta) -> stay (8)
    obs[0, 2, :2] = torch.tensor([0.1, 0.0])  # crowded from the east -> W (3)
    obs[0, 2, 2 * k : 2 * k + 2] = torch.tensor([0.0, 2.0])
    obs[0, 3, -1] = 1.0  # a leader stays
    obs[0, 3, 2 * k : 2 * k + 2] = torch.tensor([5.0, 0.0])
    assert task.heuristic_actions(obs).tolist() == [[0, 8, 3, 8]]


def test_teams_env_specs_partial_reset_and_state_carry():
    env = scarlib.make_env(task="teams", num_envs=3, n_agents=12, episode_length=5, spawn_rounds=10)
    check_env_specs(env)
    td = env.reset()
    for _ in range(3):
        td = step_mdp(env.step(env.rand_action(td)))
    keep = {k: v.clone() for k, v in env.state.extras.items()}
    mask = torch.tensor([True, False, False])
    td.set("_reset", mask.view(3, 1))
    env.reset(td)
    assert env.state.step.tolist() == [0, 3, 3]
    for k, v in env.state.extras.items():  # env 1 and 2 keep their aggregate state, env 0 starts afresh
        assert torch.equal(v[1:], keep[k][1:])
    assert env.state.extras["churn"][0].item() == 0.0


# -- coverage --------------------------------------------------------------------------------------------------
def coverage_world(points, n_agents, comm_range=0.6, rounds=60):
    task = make_task("coverage", n_agents=n_agents, comm_range=comm_range, spawn_rounds=rounds)
    pos = torch.tensor([points], dtype=torch.float32)
    state = WorldState(pos, torch.zeros(1, dtype=torch.long))
    return task, task._update_structure(state, rounds, fresh=True)


def test_coverage_count_matches_networkx_with_a_cut_off_part():
    gen = torch.Generator().manual_seed(0)
    near = ((torch.rand(25, 2, generator=gen) * 2 - 1) * 1.0).tolist()
    far = (torch.rand(8, 2, generator=gen) * 0.6 + torch.tensor([6.0, 6.0])).tolist()
    pts = [tuple(p) for p in near + far] + [(0.0, 0.0)]  # the base last
    n = len(pts) - 1
    task, state = coverage_world(pts, n)
    g = radius_graph(pts, task.comm_range)
    linked = nx.node_connected_component(g, n)
    expected = [float(len(linked) - 1) if i in linked else 0.0 for i in range(n + 1)]
    assert state.extras["connected_count"][0].tolist() == expected
    assert 0 < len(linked) - 1 < n  # the far group really is cut off

    r = task.rewards(state, task.topology(state))
    c = len(linked) - 1
    for i in range(n):
        d1 = min(
            (math.dist(pts[i], q) for j, q in enumerate(pts) if j != i and math.dist(pts[i], q) <= 0.6), default=0.6
        )
        assert r["spread"][0, i].item() == pytest.approx(d1 - 0.6, abs=1e-5)
        assert r["connectivity"][0, i].item() == pytest.approx((c / n - 1) if i in linked else -1.0, abs=1e-6)

    m = task.metrics(state, task.topology(state))
    assert m["n_components"][0].item() == nx.number_connected_components(g)
    assert m["connected_fraction"][0].item() == pytest.approx(c / n)

    obs = AggregateEngine(coverage_observation, 1, n + 1).step(task.topology(state), task.sensors(state))
    assert obs.shape == (1, n + 1, 2 * task.k + 1)
    assert obs[0, :n, -1].tolist() == pytest.approx([e / n for e in expected[:n]])


def test_coverage_count_tracks_a_cut_within_max_hops_rounds():
    pts = [(0.5 * i, 0.0) for i in range(1, 9)] + [(0.0, 0.0)]  # a line of 8 agents off the base
    task, state = coverage_world(pts, 8, rounds=40)
    assert state.extras["connected_count"][0].tolist() == [8.0] * 9
    state.positions[0, 4:8, 0] += 0.5  # the link 3 - 4 breaks: agents 4..7 are cut off
    state = task._update_structure(state, task.max_hops + 12, fresh=False)
    assert state.extras["connected_count"][0].tolist() == [4.0] * 4 + [0.0] * 4 + [4.0]


def test_coverage_covered_area_by_hand():
    task = make_task("coverage", n_agents=10, comm_range=0.6)
    pos = torch.tensor([[[0.0, 0.0], [5.0, 5.0], [5.05, 5.0]]])
    keep = torch.tensor([[True, True, False]])
    disc = math.pi * 0.3**2
    assert task.covered_area(pos, keep)[0].item() == pytest.approx(2 * disc, rel=0.08)
    assert task.covered_area(pos[:, :1], keep[:, :1])[0].item() == pytest.approx(disc, rel=0.08)


def test_coverage_heuristic_by_hand():
    task = make_task("coverage", n_agents=10)
    k = task.k
    obs = torch.zeros(1, 3, 2 * k + 1)
    obs[0, :, -1] = 1.0
    obs[0, 0, :2] = torch.tensor([0.2, 0.0])  # too close from the east -> W (3)
    obs[0, 1, :2] = torch.tensor([0.55, 0.0])  # far enough -> stay (8)
    obs[0, 2, :4] = torch.tensor([0.0, 0.5, 0.0, 0.5])  # cut off -> toward the centroid, north (0)
    obs[0, 2, -1] = 0.0
    assert task.heuristic_actions(obs).tolist() == [[3, 8, 0]]


def test_coverage_env_specs():
    env = scarlib.make_env(task="coverage", num_envs=2, n_agents=12, episode_length=5, spawn_rounds=10)
    check_env_specs(env)
    assert env.obs_size == 2 * 5 + 1


# -- the neighbour graph of a state (issue 35) -----------------------------------------------------------------
def graph_edges(topo, b: int = 0) -> set[frozenset[int]]:
    """The undirected links a topology holds in env ``b``."""
    idx, mask = topo.idx[b].tolist(), topo.mask[b].tolist()
    return {frozenset((i, j)) for i, row in enumerate(idx) for j, m in zip(row, mask[i], strict=True) if m}


def reference_edges(task, points: list[tuple[float, float]]) -> set[frozenset[int]]:
    """The task's graph from the positions alone: symmetric k-nearest (teams) or radius (coverage)."""
    g = knn_graph(points, task.k) if task.name == "teams" else radius_graph(points, task.comm_range)
    return {frozenset(e) for e in g.edges}


@pytest.mark.parametrize("name", ["teams", "coverage"])
def test_every_new_state_gets_the_graph_of_its_own_positions(name):
    """States made and freed in a loop (a freed tensor's id is reused by the next one): each state's graph is
    the one of its own positions, never a previous state's."""
    task = make_task(name, n_agents=10)
    gen = torch.Generator().manual_seed(0)
    for i in range(200):
        state = WorldState(torch.rand(1, task.n_devices, 2, generator=gen) * 1.5, torch.zeros(1, dtype=torch.long))
        assert graph_edges(task.topology(state)) == reference_edges(task, points_of(state)), f"state {i}"
        del state


@pytest.mark.parametrize("name", ["teams", "coverage"])
def test_a_state_written_in_place_gets_the_graph_of_its_new_positions(name):
    task = make_task(name, n_agents=10)
    state = WorldState(
        torch.rand(1, task.n_devices, 2, generator=torch.Generator().manual_seed(1)) * 1.5,
        torch.zeros(1, dtype=torch.long),
    )
    before = graph_edges(task.topology(state))
    state.positions.numpy()[0, :5] += 0.7  # through numpy: torch does not see the write
    after = reference_edges(task, points_of(state))
    assert after != before  # the write changed the graph
    assert graph_edges(task.topology(state)) == after


@pytest.mark.parametrize("name", ["teams", "coverage"])
def test_env_graph_after_steps_and_partial_resets_is_that_of_its_positions(name):
    """What the env hands the observation and the reward: the graph of the state it holds, after moves, a reset
    of one env (its positions replaced) and a checkpoint load."""
    env = scarlib.make_env(task=name, num_envs=2, n_agents=10, spawn_rounds=5)
    td = env.reset()

    def check() -> None:
        for b in range(2):
            assert graph_edges(env.topology, b) == reference_edges(env.task, points_of(env.state, b))

    check()
    for _ in range(3):
        td = step_mdp(env.step(env.rand_action(td)))
        check()
    td.set("_reset", torch.tensor([[True], [False]]))
    env.reset(td)
    check()
    saved = env.state_dict()
    env.reset()
    env.load_state_dict(saved)
    check()
