"""The PettingZoo view against PettingZoo's own API and seed tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _cli import task_config
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test, parallel_seed_test

import scarlib
from scarlib.config.build import build_env
from scarlib.envs.pettingzoo_env import SwarmParallelEnv


def fast_penv(task: str, seed: int = 0, **task_overrides):
    """Like ``scarlib.make_pettingzoo_env`` but composes each task once."""
    cfg = task_config(task)
    return SwarmParallelEnv(build_env(cfg.task, cfg.observation, num_envs=1, seed=seed, **task_overrides))


@pytest.mark.parametrize("task", ["flocking", "leader"])
@pytest.mark.parametrize("n", [6, 10, 50])
def test_parallel_api(task, n):
    make = scarlib.make_pettingzoo_env if n == 10 else fast_penv
    penv = make(task, n_agents=n, episode_length=20)
    assert isinstance(penv, ParallelEnv)
    parallel_api_test(penv, num_cycles=50)


@pytest.mark.parametrize("task", ["flocking", "leader"])
@pytest.mark.parametrize("n", [6, 10, 50])
def test_parallel_seed(task, n):
    parallel_seed_test(lambda: fast_penv(task, n_agents=n, episode_length=15), num_cycles=20)


def test_parallel_api_default_episode():
    parallel_api_test(fast_penv("flocking", n_agents=6), num_cycles=110)  # the default 100-step episode


@pytest.mark.parametrize("task, n_actions, obs", [("flocking", 8, 10), ("leader", 9, 12)])
def test_spaces_episode_and_infos(task, n_actions, obs):
    penv = fast_penv(task, n_agents=7, episode_length=3)
    assert penv.possible_agents == [f"agent_{i}" for i in range(7)]
    assert penv.agents == []
    o, infos = penv.reset(seed=3)
    assert penv.agents == penv.possible_agents and set(infos) == set(penv.agents)
    for a in penv.agents:
        assert penv.action_space(a).n == n_actions
        assert penv.observation_space(a).shape == (obs,)
        assert o[a].shape == (obs,) and o[a].dtype == np.float32 and penv.observation_space(a).contains(o[a])
    components = penv.env.task.reward_components
    for t in range(3):
        o, rew, term, trunc, infos = penv.step({a: 0 for a in penv.agents})
        assert set(o) == set(rew) == set(term) == set(trunc) == set(infos) == set(penv.possible_agents)
        for a in penv.possible_agents:
            assert isinstance(rew[a], float) and not term[a]
            assert trunc[a] is (t == 2)
            assert set(infos[a]) == set(components)
            assert rew[a] == pytest.approx(sum(infos[a].values()), abs=1e-5)
    assert penv.agents == []
    o2, _ = penv.reset()
    assert penv.agents == penv.possible_agents


def test_matches_torchrl_env():
    penv = scarlib.make_pettingzoo_env("leader", n_agents=6, seed=4)
    cfg = task_config("leader")
    env = build_env(cfg.task, cfg.observation, num_envs=1, seed=4, n_agents=6)
    o, _ = penv.reset(seed=9)
    env.set_seed(9)
    td = env.reset()
    np.testing.assert_array_equal(np.stack([o[a] for a in penv.agents]), td["agents", "observation"][0].numpy())
    acts = {a: i % 9 for i, a in enumerate(penv.agents)}
    o, rew, *_ = penv.step(acts)
    td.set(("agents", "action"), torch.tensor([[i % 9 for i in range(6)]]))
    nxt = env.step(td)["next"]
    np.testing.assert_array_equal(np.stack([o[a] for a in penv.agents]), nxt["agents", "observation"][0].numpy())
    np.testing.assert_allclose([rew[a] for a in penv.agents], nxt["agents", "reward"][0, :, 0].numpy(), atol=1e-6)


def test_reset_seed_reproducible_and_distinct():
    penv = fast_penv("flocking", n_agents=6)
    a, _ = penv.reset(seed=1)
    b, _ = penv.reset(seed=1)
    c, _ = penv.reset(seed=2)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not all(np.array_equal(a[k], c[k]) for k in a)


def test_missing_actions_rejected_and_batch_refused():
    penv = scarlib.make_pettingzoo_env("flocking", n_agents=6)
    penv.reset(seed=0)
    with pytest.raises(ValueError, match="agent_5"):
        penv.step({f"agent_{i}": 0 for i in range(5)})
    with pytest.raises(ValueError, match="num_envs=1"):
        SwarmParallelEnv(scarlib.make_env("flocking", num_envs=2, n_agents=6))


def test_agents_that_die_leave_the_view_and_joins_are_refused():
    n = 10
    penv = fast_penv("flocking", n_agents=n, episode_length=20, fail_at_step=5, fail_fraction=0.5)
    parallel_api_test(penv, num_cycles=30)  # PettingZoo's own rules for agents that terminate mid-episode
    penv.reset(seed=2)
    for t in range(1, 8):
        acting = list(penv.agents)
        o, rew, term, trunc, infos = penv.step(dict.fromkeys(acting, 1))
        assert set(o) == set(rew) == set(term) == set(infos) == set(acting)
        alive = penv.env.state.alive[0].tolist()  # the world's own mask
        assert penv.agents == [a for i, a in enumerate(penv.possible_agents) if alive[i]]
        dead_now = sorted(a for a in acting if term[a])
        assert len(dead_now) == (n // 2 if t == 5 else 0)  # round(0.5 x 10) of the alive die at step 5
    with pytest.raises(ValueError, match="task.join_rate=0.1"):
        fast_penv("flocking", n_agents=n, fail_rate=0.1, join_rate=0.1)
