"""Open populations, asynchronous clocks and a lossy channel in SwarmEnv and the tasks (issue 37), each against an
independent reference: numpy re-draws of the churn, numpy all-pairs metrics and brute-force kNN on the alive
devices, and the config errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scarlib.config.build import build_env, compose_config, validate_config
from scarlib.config.registry import make_task
from scarlib.envs.task import WorldState


def _env(*overrides: str, task: str = "flocking", n: int = 20, b: int = 3):
    cfg = compose_config([f"task={task}", f"task.n_agents={n}", *overrides])
    validate_config(cfg)
    return build_env(cfg.task, cfg.observation, num_envs=b, seed=0)


def _rand_actions(env, gen):
    return torch.randint(0, env.task.n_actions, (env.num_envs, env.n_agents), generator=gen)


# -- churn bookkeeping ------------------------------------------------------------------------------------------
def test_fail_at_step_kills_the_share_a_numpy_redraw_names():
    task = make_task("flocking", n_agents=20, fail_at_step=1, fail_fraction=0.3)
    gen = torch.Generator().manual_seed(5)
    state = task.move(task.spawn(4, gen), torch.zeros(4, 20, dtype=torch.long), gen)  # flocking's move draws nothing
    replay = torch.Generator().manual_seed(5)
    replay.set_state(gen.get_state())
    after = task.apply_churn(state, gen)
    u = torch.rand(4, 20, generator=replay).numpy()
    expected = np.zeros((4, 20), bool)
    for b in range(4):
        expected[b, np.argsort(u[b], kind="stable")[: round(0.3 * 20)]] = True  # the 6 smallest draws die
    assert np.array_equal(~after.alive.numpy(), expected)
    assert after.alive.sum(-1).tolist() == [14] * 4
    later = task.apply_churn(task.move(after, torch.zeros(4, 20, dtype=torch.long), gen), gen)
    assert torch.equal(later.alive, after.alive)  # only at fail_at_step


def test_rates_follow_their_draws_and_joins_land_near_the_swarm():
    task = make_task("flocking", n_agents=30, initial_alive_fraction=0.5, fail_rate=0.2, join_rate=0.3)
    gen = torch.Generator().manual_seed(1)
    state = task.spawn(3, gen)
    assert state.alive.sum(-1).tolist() == [15] * 3
    replay = torch.Generator()
    replay.set_state(gen.get_state())
    after = task.apply_churn(state, gen)
    u_fail = torch.rand(3, 30, generator=replay).numpy()
    u_join = torch.rand(3, 30, generator=replay).numpy()
    alive = state.alive.numpy()
    died = alive & (u_fail < 0.2)
    joined = ~alive & (u_join < 0.3)
    assert np.array_equal(after.alive.numpy(), (alive & ~died) | joined)
    pos, new = state.positions.numpy(), after.positions.numpy()
    assert np.array_equal(new[~joined], pos[~joined])  # nobody else moves
    survivors = alive & ~died
    for b, i in zip(*np.nonzero(joined), strict=True):  # within δ per axis of an agent alive after the failures
        gap = np.abs(pos[b][survivors[b]] - new[b, i]).max(-1)
        assert gap.min() <= task.delta + 1e-6


def test_failures_never_take_the_last_agent():
    task = make_task("flocking", n_agents=8, fail_rate=0.95)
    gen = torch.Generator().manual_seed(0)
    state = task.spawn(16, gen)
    for _ in range(20):
        state = task.apply_churn(task.move(state, torch.zeros(16, 8, dtype=torch.long), gen), gen)
        assert bool((state.alive.sum(-1) >= 1).all())


# -- metrics and topology over the alive devices ----------------------------------------------------------------
def _numpy_metrics(pos: np.ndarray, alive_agents: np.ndarray, n: int, k: int, delta: float) -> dict[str, float]:
    """All pairs among the alive devices (agents + any scripted device, always alive) of one world."""
    bodies = np.concatenate([alive_agents, np.ones(len(pos) - n, bool)])
    d_i, nearest = [], []
    for i in np.flatnonzero(alive_agents):
        others = [j for j in np.flatnonzero(bodies) if j != i]
        d = np.sort(np.linalg.norm(pos[others] - pos[i], axis=-1))
        d_i.append(d[:k].mean())
        nearest.append(d[0])
    d_i, nearest = np.array(d_i), np.array(nearest)
    return {
        "nn_dist_mean": d_i.mean(),
        "nn_dist_min": d_i.min(),
        "min_pair_distance": nearest.min(),
        "collision_fraction": (nearest < delta / 2).mean(),
        "alive_fraction": alive_agents.mean(),
    }


@pytest.mark.parametrize("name", ["flocking", "leader"])
def test_metrics_are_over_the_alive_agents_as_numpy_all_pairs(name):
    task = make_task(name, n_agents=25, fail_rate=0.1)  # open population
    gen = torch.Generator().manual_seed(2)
    pos = torch.rand(3, task.n_devices, 2, generator=gen) * 1.5
    alive = torch.rand(3, 25, generator=gen) > 0.4
    state = WorldState(pos, torch.zeros(3, dtype=torch.long), alive=alive)
    got = task.metrics(state, task.topology(state))
    for b in range(3):
        ref = _numpy_metrics(pos[b].double().numpy(), alive[b].numpy(), 25, task.k, task.delta)
        for key, value in ref.items():
            assert float(got[key][b]) == pytest.approx(value, rel=1e-5), key
        if name == "leader":
            lead = np.linalg.norm(pos[b, :25].numpy() - pos[b, 25].numpy(), axis=-1)[alive[b].numpy()].mean()
            assert float(got["leader_distance_mean"][b]) == pytest.approx(lead, rel=1e-5)


def test_dead_devices_are_no_ones_neighbours_as_brute_force_knn_on_the_alive():
    env = _env("task.fail_at_step=2", "task.fail_fraction=0.4", "task.join_rate=0.1", task="leader", n=30)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    for _ in range(4):
        td.set(("agents", "action"), _rand_actions(env, gen))
        td = env.step(td)["next"]
    topo, alive = env.topology, env.task.device_alive(env.state)
    assert not bool(alive.all())
    pos = env.state.positions.double().numpy()
    for b in range(env.num_envs):
        live = np.flatnonzero(alive[b].numpy())
        for i in range(pos.shape[1]):
            got = set(topo.idx[b, i][topo.mask[b, i]].tolist())
            if i not in live:
                assert got == set()
                continue
            others = [j for j in live if j != i]
            d = np.linalg.norm(pos[b, others] - pos[b, i], axis=-1)
            assert got == {others[j] for j in np.argsort(d, kind="stable")[: env.task.k]}


def test_dead_agents_observe_zeros_get_zero_reward_and_stay_put():
    env = _env("task.fail_at_step=2", "task.fail_fraction=0.5")
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    for t in range(4):
        td.set(("agents", "action"), _rand_actions(env, gen))
        before = env.state.positions.clone()
        out = env.step(td)["next"]
        dead = ~out.get(("agents", "alive"))[..., 0]
        if t >= 2:  # dead before this step (killed at step 2): they did not move
            assert bool(dead.any()) and torch.equal(env.state.positions[dead], before[dead])
        assert bool((out.get(("agents", "observation"))[dead] == 0).all())
        assert bool((out.get(("agents", "reward"))[dead] == 0).all())
        assert not bool(out.get(("agents", "done")).any())  # deaths do not reset the env
        td = out


def test_closed_population_and_lock_step_add_nothing():
    env = _env()
    td = env.rollout(3)
    assert env.state.alive is None and env.clocks is None and env.engine.channel is None
    assert ("agents", "alive") not in td.keys(True) and ("agents", "decides") not in td.keys(True)
    assert "alive_fraction" not in env.world_metrics()


# -- asynchronous acting ----------------------------------------------------------------------------------------
def test_an_agent_off_its_ticks_repeats_its_previous_action():
    env = _env("observation.clock_period=3", "observation.clock_jitter=1", "observation.message_loss=0.3")
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    assert bool(td.get(("agents", "decides")).all())  # everyone decides its first action
    previous = None
    seen_repeat = False
    for _ in range(6):
        decides = td.get(("agents", "decides"))[..., 0].clone()
        chosen = _rand_actions(env, gen)
        td.set(("agents", "action"), chosen)
        out = env.step(td)
        executed = out.get(("agents", "action"))
        assert torch.equal(executed[decides], chosen[decides])
        if previous is not None:
            assert torch.equal(executed[~decides], previous[~decides])
            seen_repeat |= bool((~decides).any())
        previous = executed.clone()
        td = out["next"]
    assert seen_repeat


def test_open_asynchronous_env_resumes_bit_identically():
    over = ("task.fail_rate=0.05", "task.join_rate=0.2", "observation.clock_period=2", "observation.message_loss=0.2")
    a, b = _env(*over), _env(*over)
    gen = torch.Generator().manual_seed(0)
    actions = [_rand_actions(a, gen) for _ in range(8)]
    td = a.reset()
    for t in range(4):
        td = a.step(td.set(("agents", "action"), actions[t]))["next"]
    b.reset()
    b.load_state_dict(a.state_dict())
    tb = td.clone()
    for t in range(4, 8):
        td = a.step(td.set(("agents", "action"), actions[t]))["next"]
        tb = b.step(tb.set(("agents", "action"), actions[t]))["next"]
        assert torch.equal(td.get(("agents", "observation")), tb.get(("agents", "observation")))
        assert torch.equal(a.state.alive, b.state.alive)


# -- config errors ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "override, words",
    [
        ("task.fail_fraction=1.5", ["task.fail_fraction=1.5", "[0, 1)"]),
        ("task.fail_rate=-0.1", ["task.fail_rate", "[0, 1)"]),
        ("task.join_rate=2", ["task.join_rate", "[0, 1]"]),
        ("task.initial_alive_fraction=0", ["task.initial_alive_fraction", "(0, 1]"]),
        ("task.fail_at_step=0", ["task.fail_at_step", "[1, inf)"]),
        ("observation.clock_period=0", ["observation.clock_period", "[1, inf)"]),
        ("observation.fire_prob=0", ["observation.fire_prob", "(0, 1]"]),
        ("observation.message_loss=1.0", ["observation.message_loss", "[0, 1)"]),
        ("observation.message_delay=-1", ["observation.message_delay", "[0, inf)"]),
        ("observation.message_max_age=0", ["observation.message_max_age", "[1, inf)"]),
    ],
)
def test_churn_and_runtime_keys_are_checked_at_load(override, words):
    with pytest.raises(ValueError) as err:
        validate_config(compose_config(["experiment=tiny", override]))
    assert all(w in str(err.value) for w in words), str(err.value)


@pytest.mark.parametrize(
    "overrides, words",
    [
        (["task.fail_at_step=5"], ["task.fail_fraction", "(0, 1)"]),
        (["task.fail_fraction=0.2"], ["task.fail_at_step"]),
        (["task.join_at_step=3"], ["task.join_count"]),
    ],
)
def test_churn_keys_that_do_nothing_alone_are_refused(overrides, words):
    with pytest.raises(ValueError) as err:
        _env(*overrides)
    assert all(w in str(err.value) for w in words), str(err.value)


def test_a_task_without_churn_support_refuses_churn():
    with pytest.raises(ValueError, match=r"task\.fail_rate.*teams.*closed population"):
        make_task("teams", fail_rate=0.1)


def test_evaluation_reward_mean_leaves_the_dead_out_as_training_does():
    from scarlib.evaluate.rollout import ConstantPolicy, rollout

    env = _env("task.fail_at_step=2", "task.fail_fraction=0.5")
    series = rollout(ConstantPolicy(1), env, steps=4)
    env.set_seed(0)  # the layouts rollout saw (the env was built with seed 0)
    td = env.reset()
    for t in range(1, 5):
        td.set(("agents", "action"), torch.ones(env.num_envs, env.n_agents, dtype=torch.long))
        out = env.step(td)["next"]
        r, alive = out["agents", "reward"][..., 0].numpy(), out["agents", "alive"][..., 0].numpy()
        want = np.array([r[b][alive[b]].mean() for b in range(env.num_envs)])  # a plain mean over the alive
        assert (alive.sum(1) < env.n_agents).all() == (t >= 2)
        np.testing.assert_allclose(series["reward_mean"][t].numpy(), want, rtol=1e-6)
        td = out
