"""Task rules (spawn, moves, rewards) against hand-computed values on fixed layouts.

Expected values are computed with plain ``math`` from the layouts, never with the code under test.
"""

from __future__ import annotations

import math

import pytest
import torch
from _cli import make_task, task_config

from scarlib.aggregate import knn
from scarlib.aggregate.lib import distance_to
from scarlib.envs.task import WorldState
from scarlib.tasks.leader import LinkedFollowTheLeader

DELTA = 0.2
K = 5


def world(points: list[tuple[float, float]]) -> WorldState:
    """One env holding the given device positions."""
    return WorldState(torch.tensor([points], dtype=torch.float32), torch.zeros(1, dtype=torch.long))


def knn_dists(points, i, k=K):
    """Sorted distances from device ``i`` to its ``k`` nearest other devices (plain math)."""
    return sorted(math.dist(points[i], p) for j, p in enumerate(points) if j != i)[:k]


def ref_cohesion(d_max, delta=DELTA):
    return -(d_max - delta) if d_max > delta else 0.0


def ref_collision(d_min, delta=DELTA, floor=-10.0):
    if d_min >= delta:
        return 0.0
    if d_min == 0.0:
        return floor
    return max(2 * math.log(d_min / delta), floor)


def hexagon(radius):
    return [(radius * math.cos(a * math.pi / 3), radius * math.sin(a * math.pi / 3)) for a in range(6)]


def check_flocking(points, task=None):
    task = task or make_task("flocking", n_agents=len(points))
    state = world(points)
    r = task.rewards(state, task.topology(state))
    assert set(r) == {"cohesion", "collision"}
    for name in r:
        assert r[name].shape == (1, len(points))
        assert torch.isfinite(r[name]).all()
    for i in range(len(points)):
        d = knn_dists(points, i)
        assert r["cohesion"][0, i].item() == pytest.approx(ref_cohesion(d[-1]), abs=1e-5)
        assert r["collision"][0, i].item() == pytest.approx(ref_collision(d[0]), abs=1e-5)
    return r


# -- flocking rewards ---------------------------------------------------------------------------
def test_cohesion_only_layout():
    # six agents on a line 0.25 apart: every d_min >= δ, every d_max > δ
    points = [(0.25 * i, 0.0) for i in range(6)]
    r = check_flocking(points)
    assert (r["collision"] == 0).all()
    # hand values: ends see 1.25, the inner ones 1.0 or 0.75 as their farthest neighbour
    expected = [-(1.25 - 0.2), -(1.0 - 0.2), -(0.75 - 0.2), -(0.75 - 0.2), -(1.0 - 0.2), -(1.25 - 0.2)]
    assert r["cohesion"][0].tolist() == pytest.approx(expected, abs=1e-5)


def test_cohesion_uses_only_the_k_nearest():
    # eight agents on a line: agent 0's 5 nearest reach 1.25, not 1.75
    points = [(0.25 * i, 0.0) for i in range(8)]
    r = check_flocking(points)
    assert r["cohesion"][0, 0].item() == pytest.approx(-(1.25 - 0.2), abs=1e-5)
    assert r["cohesion"][0, 3].item() == pytest.approx(-(0.75 - 0.2), abs=1e-5)  # 0,1,2 / 4,5,6 -> max 0.75


def test_collision_only_layout():
    # a regular hexagon of radius 0.09: side (d_min) 0.09 < δ, diameter (d_max) 0.18 <= δ
    r = check_flocking(hexagon(0.09))
    assert (r["cohesion"] == 0).all()
    assert r["collision"][0].tolist() == pytest.approx([2 * math.log(0.09 / 0.2)] * 6, abs=1e-5)


def test_cohesion_and_collision_together():
    points = [(0.1 * i, 0.0) for i in range(6)]
    r = check_flocking(points)
    assert r["cohesion"][0, 0].item() == pytest.approx(-(0.5 - 0.2), abs=1e-5)
    assert r["collision"][0, 0].item() == pytest.approx(2 * math.log(0.5), abs=1e-5)
    assert r["cohesion"][0, 2].item() == pytest.approx(-(0.3 - 0.2), abs=1e-5)


def test_boundaries_exactly_at_delta_give_zero():
    # d_max == δ (no cohesion penalty) and d_min == δ (no collision), in exact binary arithmetic: six agents
    # 0.5 apart on a line, δ = 0.5, k = 2. Every d_min is 0.5 = δ. The inner agents' two nearest are both at
    # 0.5 (d_max = δ: zero); the ends' second nearest is at 1.0 (d_max = 1.0 > δ: -(1.0 - 0.5) = -0.5).
    task = make_task("flocking", n_agents=6, delta=0.5, k=2)
    points = [(0.5 * i, 0.0) for i in range(6)]
    state = world(points)
    r = task.rewards(state, task.topology(state))
    assert r["collision"][0].tolist() == [0.0] * 6
    assert r["cohesion"][0].tolist() == [-0.5, 0.0, 0.0, 0.0, 0.0, -0.5]


def test_random_layout_matches_brute_force():
    g = torch.Generator().manual_seed(3)
    pts = (torch.rand(12, 2, generator=g) * 0.8).tolist()
    check_flocking([tuple(p) for p in pts])


def test_weights_scale_components():
    points = [(0.1 * i, 0.0) for i in range(6)]
    task = make_task("flocking", n_agents=6, cohesion_weight=2.0, collision_weight=0.5)
    state = world(points)
    r = task.rewards(state, task.topology(state))
    assert r["cohesion"][0, 0].item() == pytest.approx(2.0 * -(0.5 - 0.2), abs=1e-5)
    assert r["collision"][0, 0].item() == pytest.approx(0.5 * 2 * math.log(0.5), abs=1e-5)


@pytest.mark.parametrize("floor", [-10.0, -3.0])
def test_collision_log_floor_same_spot(floor):
    points = [(0.0, 0.0), (0.0, 0.0), (0.15, 0.0), (0.0, 0.15), (-0.15, 0.0), (0.0, -0.15)]
    task = make_task("flocking", n_agents=6, collision_floor=floor)
    state = world(points)
    r = task.rewards(state, task.topology(state))
    col = r["collision"][0]
    assert torch.isfinite(col).all() and not torch.isnan(col).any()
    assert col[0].item() == floor and col[1].item() == floor
    assert col[2].item() == pytest.approx(max(2 * math.log(0.15 / 0.2), floor), abs=1e-5)
    # almost-coincident agents are floored too
    near = world([(0.0, 0.0), (1e-30, 0.0), *points[2:]])
    assert task.rewards(near, task.topology(near))["collision"][0, 0].item() == floor


def test_contact_penalty_prices_exactly_the_collisions_the_metric_counts():
    # nearest distances: 0.05 (agents 0, 1: below δ/2 = 0.1), 0.15 (2..5: between δ/2 and δ)
    points = [(0.0, 0.0), (0.05, 0.0), (1.0, 0.0), (1.15, 0.0), (2.0, 0.0), (2.15, 0.0)]
    plain = make_task("flocking", n_agents=6, collision_weight=2.0)
    priced = make_task("flocking", n_agents=6, collision_weight=2.0, contact_penalty=3.0)
    state = world(points)
    base = plain.rewards(state, plain.topology(state))["collision"][0]
    got = priced.rewards(state, priced.topology(state))["collision"][0]
    expected = [2.0 * (2 * math.log(d / 0.2) - (3.0 if d < 0.1 else 0.0)) for d in (0.05, 0.05, *[0.15] * 4)]
    assert got.tolist() == pytest.approx(expected, abs=1e-5)
    assert base.tolist() == pytest.approx([2.0 * 2 * math.log(d / 0.2) for d in (0.05, 0.05, *[0.15] * 4)], abs=1e-5)
    assert priced.metrics(state, priced.topology(state))["collision_fraction"].item() == pytest.approx(2 / 6)
    with pytest.raises(ValueError, match="task.contact_penalty"):
        make_task("flocking", n_agents=6, contact_penalty=-1.0)


# -- leader rewards -----------------------------------------------------------------------------
def test_leader_distance_and_collision():
    followers = [(0.1 * i, 0.0) for i in range(6)]
    leader = (3.0, 4.0)  # far from everyone: never among a follower's 5 nearest
    points = [*followers, leader]
    task = make_task("leader", n_agents=6)
    state = world(points)
    r = task.rewards(state, task.topology(state))
    assert set(r) == {"collision", "distance_to_leader"}
    assert r["distance_to_leader"].shape == (1, 6)
    for i, p in enumerate(followers):
        assert r["distance_to_leader"][0, i].item() == pytest.approx(-math.dist(p, leader), abs=1e-5)
        assert r["collision"][0, i].item() == pytest.approx(ref_collision(knn_dists(points, i)[0]), abs=1e-5)
    assert r["distance_to_leader"][0, 0].item() == pytest.approx(-5.0, abs=1e-5)  # 3-4-5 triangle
    weighted = make_task("leader", n_agents=6, leader_distance_weight=0.5)
    assert weighted.rewards(state, task.topology(state))["distance_to_leader"][0, 0].item() == pytest.approx(-2.5)


def test_leader_sensor_marks_only_the_leader():
    task = make_task("leader", n_agents=7)
    state = task.spawn(2, torch.Generator().manual_seed(0))
    assert state.positions.shape == (2, 8, 2)
    s = task.sensors(state)["leader"]
    assert s.shape == (2, 8) and s.dtype == torch.bool
    assert s[:, 7].all() and not s[:, :7].any()


# -- spawn ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("n, half", [(50, 5.0), (100, 5 * math.sqrt(2)), (200, 10.0), (8, 5 * math.sqrt(8 / 50))])
def test_spawn_square_grows_with_sqrt_n(n, half):
    task = make_task("flocking", n_agents=n)
    assert task.spawn_extent == pytest.approx(half, rel=1e-6)
    pos = task.spawn(20, torch.Generator().manual_seed(1)).positions
    assert pos.shape == (20, n, 2)
    assert pos.abs().max().item() <= half + 1e-6
    # uniform in the square: the extremes come close to the border, the mean near the centre
    assert pos.abs().amax(dim=(0, 1)).min().item() > 0.9 * half
    assert pos.mean().abs().item() < 0.1 * half


def test_spawn_seeded():
    task = make_task("leader", n_agents=10)
    a = task.spawn(3, torch.Generator().manual_seed(5)).positions
    b = task.spawn(3, torch.Generator().manual_seed(5)).positions
    c = task.spawn(3, torch.Generator().manual_seed(6)).positions
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert not torch.equal(a[0], a[1])  # each env gets its own layout


# -- moves ----------------------------------------------------------------------------------------
MOVE_NAMES = {  # thesis order: N, S, E, W, NE, NW, SE, SW
    0: (0.0, 1.0),
    1: (0.0, -1.0),
    2: (1.0, 0.0),
    3: (-1.0, 0.0),
    4: (1.0, 1.0),
    5: (-1.0, 1.0),
    6: (1.0, -1.0),
    7: (-1.0, -1.0),
}


@pytest.mark.parametrize("task_name, n_actions", [("flocking", 8), ("leader", 9)])
def test_each_move_displaces_by_step_per_axis(task_name, n_actions):
    task = make_task(task_name, n_agents=n_actions)  # one agent per action
    assert task.n_actions == n_actions
    state = task.spawn(1, torch.Generator().manual_seed(0))
    actions = torch.arange(n_actions).view(1, -1)
    new = task.move(state, actions, torch.Generator().manual_seed(0))
    disp = (new.positions - state.positions)[0]
    for a in range(n_actions):
        ex = MOVE_NAMES.get(a, (0.0, 0.0))
        assert disp[a].tolist() == pytest.approx([0.05 * ex[0], 0.05 * ex[1]], abs=1e-6)
        norm = disp[a].norm().item()
        assert norm == pytest.approx({0: 0.05, 1: 0.05, 2: 0.05, 3: 0.05}.get(a, 0.0707 if a < 8 else 0.0), abs=1e-4)
    assert new.step.tolist() == [1]
    assert not torch.equal(new.positions, state.positions) and state.step.tolist() == [0]  # input untouched


def test_leader_still_while_training():
    task = make_task("leader", n_agents=6)
    g = torch.Generator().manual_seed(0)
    state = task.spawn(2, g)
    start = state.positions[:, 6].clone()
    for _ in range(25):
        state = task.move(state, torch.randint(0, 9, (2, 6), generator=g), g)
    assert torch.equal(state.positions[:, 6], start)


@pytest.mark.parametrize("h", [1, 3])
def test_moving_leader_changes_direction_every_h_steps(h):
    task = make_task("leader", n_agents=6, leader_moves=True, change_every=h)
    g = torch.Generator().manual_seed(0)
    state = task.spawn(4, g)
    stay = torch.full((4, 6), 8)
    steps = []
    for _ in range(12 * h):
        new = task.move(state, stay, g)
        steps.append(new.positions[:, 6] - state.positions[:, 6])
        assert torch.equal(new.positions[:, :6], state.positions[:, :6])  # followers stayed
        state = new
    disp = torch.stack(steps, 1)  # [B, T, 2]
    unit = disp / 0.05
    # every step is one of the 8 moves (never still)
    assert torch.allclose(unit.abs().round(), unit.abs(), atol=1e-4)
    assert (unit.abs().sum(-1) >= 1 - 1e-4).all()
    blocks = unit.view(4, 12, h, 2)
    assert torch.allclose(blocks, blocks[:, :, :1].expand_as(blocks), atol=1e-4)  # constant within a block
    headings = {tuple(x) for x in blocks[:, :, 0].round().view(-1, 2).tolist()}
    assert len(headings) >= 4  # the direction is redrawn


def test_leader_step_size_override():
    task = make_task("leader", n_agents=6, leader_moves=True, leader_step_size=0.2)
    g = torch.Generator().manual_seed(0)
    state = task.spawn(3, g)
    new = task.move(state, torch.full((3, 6), 8), g)
    per_axis = (new.positions[:, 6] - state.positions[:, 6]).abs()
    assert ((per_axis - 0.2).abs() < 1e-5).any(-1).all()
    assert (((per_axis - 0.2).abs() < 1e-5) | (per_axis < 1e-6)).all()


def test_leader_training_spawn_scales_stay_in_their_squares_and_evaluation_resets_them():
    plain = make_task("leader", n_agents=50)
    wide = make_task("leader_linked_spread", n_agents=50)
    assert (wide.train_spawn_scale, wide.train_leader_scale) == (2.0, 3.0)
    assert plain.spawn_extent == pytest.approx(5.0)
    p = plain.spawn(256, torch.Generator().manual_seed(0)).positions
    w = wide.spawn(256, torch.Generator().manual_seed(0)).positions
    s = 5.0
    assert p.abs().max() <= s
    followers, leader = w[:, :50], w[:, 50]
    assert followers.abs().max() <= 2 * s and followers.abs().max() > 1.5 * s  # each world scaled by U[1, 2]
    assert leader.abs().max() <= 2 * 3 * s and leader.abs().max() > 2 * s  # the leader by U[1, 3] on top
    scale = followers.abs().amax(dim=(1, 2)) / s  # ~ each world's spawn factor (its farthest follower)
    assert (scale <= 2 + 1e-5).all() and (scale > 1.2).float().mean() > 0.5
    # half the worlds keep the leader inside the (scaled) square of its followers
    inside = (leader.abs().amax(-1) <= followers.abs().amax(dim=(1, 2)) + 1e-5).float().mean()
    assert 0.4 < inside < 0.8
    overrides = wide.evaluation_overrides()
    assert overrides == {"leader_moves": True, "train_spawn_scale": 1.0, "train_leader_scale": 1.0}
    evaluated = make_task("leader_linked_spread", n_agents=50, **overrides)
    e = evaluated.spawn(64, torch.Generator().manual_seed(0)).positions
    assert e.abs().max() <= s and evaluated.leader_moves
    for key in ("train_spawn_scale", "train_leader_scale"):
        with pytest.raises(ValueError, match=f"task.{key}"):
            make_task("leader", n_agents=50, **{key: 0.5})


# -- metrics --------------------------------------------------------------------------------------
def test_metrics_on_fixed_layout():
    points = [(0.1 * i, 0.0) for i in range(6)]
    task = make_task("flocking", n_agents=6)
    state = world(points)
    m = task.metrics(state, task.topology(state))
    means = [sum(knn_dists(points, i)) / 5 for i in range(6)]
    assert m["nn_dist_mean"].item() == pytest.approx(sum(means) / 6, abs=1e-5)
    assert m["nn_dist_min"].item() == pytest.approx(min(means), abs=1e-5)
    assert m["min_pair_distance"].item() == pytest.approx(0.1, abs=1e-5)
    close = world([(0.12 * i, 0.0) for i in range(3)] + [(5.0 + 0.05 * i, 0.0) for i in range(3)])
    # agents 3..5 are 0.05 < δ/2 from their nearest, agents 0..2 are 0.12 away
    assert task.metrics(close, task.topology(close))["collision_fraction"].item() == pytest.approx(0.5)
    lt = make_task("leader", n_agents=6)
    ls = world([*points, (3.0, 4.0)])
    assert lt.metrics(ls, lt.topology(ls))["leader_distance_mean"].item() == pytest.approx(
        sum(math.dist(p, (3.0, 4.0)) for p in points) / 6, abs=1e-5
    )


# -- scripted heuristics (the `heuristic` baseline of scarlib-eval) ------------------------------------
def leader_obs(directions):
    """A [1, n, 12] leader observation whose last two numbers are the given directions."""
    obs = torch.zeros(1, len(directions), 2 * K + 2)
    obs[0, :, -2:] = torch.tensor(directions)
    return obs


def test_base_task_has_no_heuristic():
    from scarlib.envs.task import Task

    common = {k: v for k, v in task_config("flocking").task.items() if k in Task.__init__.__code__.co_varnames}
    assert Task(**{**common, "n_agents": 10, "name": None}).heuristic_actions(torch.zeros(1, 10, 10)) is None
    # no neighbour seen: a zero wanted direction, and flocking has no stay move, so the first move (0, N)
    assert make_task("flocking", n_agents=10).heuristic_actions(torch.zeros(1, 10, 10)).tolist() == [[0] * 10]


def test_leader_heuristic_picks_the_best_matching_move():
    # moves: 0 N, 1 S, 2 E, 3 W, 4 NE, 5 NW, 6 SE, 7 SW, 8 stay
    # (1, .1): E (cos .995) beats NE (.774);  (-1, -1.2): SW (cos .996) beats S (.768), W (.640)
    # (0, -3): S;  (.3, .29): NE (cos .99997) beats E (.72);  (0, 0): no direction -> stay
    directions = [(1.0, 0.1), (-1.0, -1.2), (0.0, -3.0), (0.3, 0.29), (0.0, 0.0), (-0.05, 0.5)]
    actions = make_task("leader", n_agents=10).heuristic_actions(leader_obs(directions))
    assert actions.dtype == torch.long
    assert actions.tolist() == [[2, 7, 1, 4, 8, 0]]


def test_leader_heuristic_ignores_the_neighbour_vectors():
    obs = leader_obs([(0.0, 1.0)])
    obs[0, 0, :10] = torch.tensor([-0.1, 0.0] * 5)  # a neighbour far too close on the west: still N
    assert make_task("leader", n_agents=10).heuristic_actions(obs).tolist() == [[0]]


def flocking_obs(rows):
    """A [1, n, 10] flocking observation from lists of up to 5 neighbour vectors (zero-padded)."""
    obs = torch.zeros(1, len(rows), 2 * K)
    for i, vecs in enumerate(rows):
        flat = [x for v in vecs for x in v]
        obs[0, i, : len(flat)] = torch.tensor(flat)
    return obs


def test_flocking_heuristic_hand_computed():
    rows = [
        # nearest at 0.1 < δ on the east: move away from it -> W, whatever the others
        [(0.1, 0.0), (0.5, 0.5), (0.6, 0.0), (0.0, 0.7), (0.8, 0.1)],
        # nearest 0.3 >= δ, farthest 0.707 > δ: toward the mean (0.28, 0.32) -> NE (cos .9975 vs N .752)
        [(0.3, 0.0), (0.0, 0.4), (0.5, 0.5), (0.6, 0.0), (0.0, 0.7)],
        # two neighbours only (zero padding is not a neighbour at distance 0): mean (0, -0.4) -> S
        [(0.0, -0.3), (0.0, -0.5)],
        # nearest at 0.15 on the south-west: away -> NE
        [(-0.106, -0.106), (0.0, 0.9)],
        # every neighbour exactly at δ: flocking has no stay move, so toward the mean (0.2, 0.05) -> E
        [(0.2, 0.0), (0.0, 0.2), (0.2, 0.0), (0.2, 0.0), (0.2, -0.2 + 1e-9)],
    ]
    actions = make_task("flocking", n_agents=10).heuristic_actions(flocking_obs(rows))
    assert actions.dtype == torch.long
    assert actions.tolist() == [[3, 4, 1, 4, 2]]


def test_heuristics_are_batched_and_documented():
    for task in (make_task("flocking", n_agents=10), make_task("leader", n_agents=10)):
        obs = torch.randn(3, 10, 2 * K + (2 if task.name == "leader" else 0))
        actions = task.heuristic_actions(obs)
        assert actions.shape == (3, 10) and actions.dtype == torch.long
        assert ((actions >= 0) & (actions < task.n_actions)).all()
        # per-agent calls give the same answer (no mixing across agents or envs)
        assert actions[1, 4].item() == task.heuristic_actions(obs[1:2, 4:5]).item()
        first_line = type(task).heuristic_actions.__doc__.strip().splitlines()[0]
        assert first_line and len(first_line) < 120


def test_leader_heuristic_approaches_the_still_leader():
    import scarlib

    env = scarlib.make_env(task="leader", num_envs=2, n_agents=20, seed=0)
    td = env.reset()
    start = env.task.leader_distance(env.state).mean()
    for _ in range(30):
        td.set(("agents", "action"), env.task.heuristic_actions(td.get(("agents", "observation"))))
        td = env.step(td)["next"]
    assert env.task.leader_distance(env.state).mean() < start - 0.5


# -- the leader's graph: symmetric k-nearest links ----------------------------------------------------
def clump_layout():
    """Followers on a line from the leader (x = 0.5 .. 4.5, step 0.5), a clump of 6 at x ≈ 4.8, leader at 0.

    Follower 4.5's 5 nearest are the clump (≈ 0.3 away), the clump's are each other (< 0.05 away), so on
    the directed 5-NN graph no clump member has a route to the leader; the reverse link 4.5 -> clump gives one.
    """
    line = [(0.5 * i, 0.0) for i in range(1, 10)]
    clump = [(4.8 + 0.02 * math.cos(a * math.pi / 3), 0.02 * math.sin(a * math.pi / 3)) for a in range(6)]
    return line + clump + [(0.0, 0.0)]  # leader last (device N)


def test_leader_graph_keeps_the_k_nearest_first():
    task = make_task("leader_linked", n_agents=15)
    state = world(clump_layout())
    sym, directed = task.topology(state), knn(state.positions, k=K)
    assert sym.idx.shape[-1] > K
    assert torch.equal(sym.idx[..., :K], directed.idx) and torch.allclose(sym.dist[..., :K], directed.dist)
    want = task.metrics(state, directed)
    for name, value in task.metrics(state, sym).items():  # metrics and reward read only the k nearest
        assert value.item() == pytest.approx(want[name].item())
    assert torch.equal(task.rewards(state, sym)["collision"], task.rewards(state, directed)["collision"])


def test_symmetric_links_give_a_clump_its_route_to_the_leader():
    from scarlib.aggregate import run_program, sense
    from scarlib.envs.observation import neighbour_vectors_and_leader

    task = make_task("leader_linked", n_agents=15)
    state = world(clump_layout())
    sensors = task.sensors(state)
    program = lambda: distance_to(sense("leader"))  # noqa: E731
    directed = run_program(program, state.positions, 60, sensors)
    linked = run_program(
        program, state.positions, 60, sensors, neighbourhood=lambda p: task.topology(world(p[0].tolist()))
    )
    assert torch.isinf(directed[0, 9:15]).all()
    # clump member: 4.5 on the line (4.5 hops of 0.5), then ≈ 0.3 to the clump
    assert torch.isfinite(linked[0, 9:15]).all() and (linked[0, 9:15] > 4.7).all() and (linked[0, 9:15] < 4.9).all()
    obs = run_program(
        neighbour_vectors_and_leader,
        state.positions,
        60,
        sensors,
        neighbourhood=lambda p: task.topology(world(p[0].tolist())),
    )
    assert obs.shape == (1, 16, 2 * K + 2)
    assert (obs[0, 9:15, -2] < 0).all()  # every clump member now points toward the leader side (via 4.5)
    assert torch.allclose(obs[0, :15, : 2 * K], knn(state.positions, k=K).vec[0, :15].flatten(1))


def test_crowding_observation_points_away_from_neighbours_closer_than_delta():
    from scarlib.aggregate import run_program
    from scarlib.envs.observation import scaled_neighbour_vectors_and_leader as scaled
    from scarlib.envs.observation import scaled_neighbour_vectors_crowding_and_leader as crowding

    # follower 0 at the origin, follower 1 0.05 to its east (δ/4), the rest >= 1 away; leader last
    points = [(0.0, 0.0), (0.05, 0.0), *[(1.0 + 0.5 * i, 1.0) for i in range(6)], (-2.0, 0.0)]
    task = make_task("leader_linked", n_agents=8)
    state = world(points)
    args = (state.positions, 60, task.sensors(state))
    hood = {"neighbourhood": lambda p: task.topology(world(p[0].tolist()))}
    obs, plain = run_program(crowding, *args, **hood), run_program(scaled, *args, **hood)
    assert obs.shape == (1, 9, 2 * K + 4)
    assert torch.allclose(obs[..., : 2 * K], plain[..., : 2 * K]) and torch.allclose(obs[..., -2:], plain[..., -2:])
    push = math.log(DELTA / 0.05)  # ln(δ/d) = ln 4; the other neighbours are farther than δ: no push
    assert obs[0, 0, 2 * K : 2 * K + 2].tolist() == pytest.approx([-push, 0.0], abs=1e-4)  # away: west
    assert obs[0, 1, 2 * K : 2 * K + 2].tolist() == pytest.approx([push, 0.0], abs=1e-4)  # away: east
    assert obs[0, 2:8, 2 * K : 2 * K + 2].abs().max().item() == 0.0  # nobody closer than δ


@pytest.mark.parametrize("preset", ["leader_ctde_dqn", "leader_ctde_ppo"])
def test_leader_presets_weight_the_distance_so_collisions_dominate(preset):
    from scarlib.config.build import build_env, compose_config

    cfg = compose_config([f"experiment={preset}"])
    assert cfg.algorithm.name == preset.split("_")[-1]
    want_obs = "leader_crowding"  # both presets: the same task and observation
    assert cfg.observation.name == want_obs and cfg.task.leader_distance_weight == pytest.approx(0.1)
    env = build_env(cfg.task, cfg.observation, 1, seed=0, n_agents=10)
    assert isinstance(env.task, LinkedFollowTheLeader)
    evaluated = build_env(cfg.task, cfg.observation, 1, seed=0, n_agents=10, **env.task.evaluation_overrides())
    assert evaluated.task.train_spawn_scale == evaluated.task.train_leader_scale == 1.0  # evaluation: plain square
    # a follower 0.1 (δ/2) from a neighbour, 5 from the leader: moving 0.05 away from the neighbour
    # gains more collision reward than the 0.05 of leader distance it may cost
    task = env.task
    near = task.collision_weight * (task.collision(torch.tensor(0.1)) - task.collision(torch.tensor(0.15)))
    assert -near > task.leader_distance_weight * 0.05 * 10  # even over a 1/(1-γ) = 10-step horizon
    state = world([(0.0, 0.0), (0.1, 0.0), *[(1.0 + i, 2.0) for i in range(8)], (3.0, 4.0)])
    r = task.rewards(state, task.topology(state))
    assert r["distance_to_leader"][0, 0].item() == pytest.approx(-0.5, abs=1e-5)  # 0.1 x the 3-4-5 distance
    assert r["collision"][0, 0].item() == pytest.approx(cfg.task.collision_weight * 2 * math.log(0.5), abs=1e-5)


def test_stay_action_is_the_move_that_does_not_move():
    """Flocking has 8 moves and no stay; the leader task's 9th action (index 8) stays put."""
    assert make_task("flocking").stay_action() is None
    leader = make_task("leader", n_agents=9)
    assert leader.stay_action() == 8
    state = leader.spawn(1, torch.Generator().manual_seed(0))
    moved = leader.move(state, torch.full((1, 9), 8), torch.Generator().manual_seed(0))
    assert torch.equal(moved.positions[:, :9], state.positions[:, :9])
