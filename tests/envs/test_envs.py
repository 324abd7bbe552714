"""SwarmEnv (TorchRL) against independent references: TorchRL's spec check, numpy/networkx observations."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
import torch
from _cli import task_config
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import scarlib
from scarlib.config.build import build_env, compose_config

K = 5


def fast_env(task: str, num_envs: int = 1, seed: int = 0, **task_overrides):
    """Like ``scarlib.make_env`` but composes each task once (composition dominates the run time)."""
    cfg = task_config(task)
    return build_env(cfg.task, cfg.observation, num_envs=num_envs, seed=seed, **task_overrides)


def ref_neighbour_vectors(pos: np.ndarray, n_agents: int, k: int = K) -> np.ndarray:
    """Brute force: for each agent, vectors to its k nearest other devices sorted by distance, flattened."""
    out = np.zeros((n_agents, 2 * k))
    for i in range(n_agents):
        d = np.linalg.norm(pos - pos[i], axis=1)
        d[i] = np.inf
        order = np.argsort(d, kind="stable")[:k]
        out[i] = (pos[order] - pos[i]).reshape(-1)
    return out


def knn_lists(pos: np.ndarray, k: int = K) -> list[np.ndarray]:
    out = []
    for i in range(len(pos)):
        d = np.linalg.norm(pos - pos[i], axis=1)
        d[i] = np.inf
        out.append(np.argsort(d, kind="stable")[:k])
    return out


def stay(env) -> TensorDict:
    a = torch.full((env.num_envs, env.n_agents), env.task.n_actions - 1 if env.task.n_actions == 9 else 0)
    return TensorDict({"agents": TensorDict({"action": a}, batch_size=a.shape)}, batch_size=[env.num_envs])


def action_td(env, actions: torch.Tensor) -> TensorDict:
    return TensorDict({"agents": TensorDict({"action": actions}, batch_size=actions.shape)}, batch_size=[env.num_envs])


# -- specs ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["flocking", "leader"])
@pytest.mark.parametrize("n", [6, 10, 50])
@pytest.mark.parametrize("b", [1, 3])
def test_check_env_specs(task, n, b):
    make = scarlib.make_env if n == 10 else fast_env  # the public entry point, and the cached composition
    env = make(task, num_envs=b, n_agents=n, episode_length=4)
    check_env_specs(env)
    td = env.rollout(6, break_when_any_done=False)
    assert td.batch_size == (b, 6)
    size = 10 if task == "flocking" else 12
    assert td["next", "agents", "observation"].shape == (b, 6, n, size)
    assert td["next", "agents", "reward"].shape == (b, 6, n, 1)
    assert td["agents", "action"].max() < env.task.n_actions


# -- observations ---------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [6, 30])
def test_flocking_observation_matches_brute_force(n):
    env = fast_env("flocking", num_envs=2, n_agents=n, seed=3)
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        obs = td["agents", "observation"].numpy()
        pos = env.state.positions.double().numpy()
        for b in range(2):
            np.testing.assert_allclose(obs[b], ref_neighbour_vectors(pos[b], n), atol=1e-5)
        td = env.step(action_td(env, torch.randint(0, 8, (2, n), generator=g)))["next"]


def leader_env(n, rounds=30, seed=0, num_envs=2):
    cfg = compose_config(["task=leader", f"task.n_agents={n}", f"observation.rounds_per_step={rounds}"])
    assert cfg.observation.name == "leader"
    return build_env(cfg.task, cfg.observation, num_envs=num_envs, seed=seed)


@pytest.mark.parametrize("n", [20, 50])
def test_leader_observation_matches_dijkstra(n):
    env = leader_env(n)
    td = env.reset()
    for _ in range(3):  # still leader, agents standing still: the gradient has converged
        td = env.step(stay(env))["next"]
    obs = td["agents", "observation"].numpy()
    assert obs.shape == (2, n, 12)
    checked = 0
    for b in range(2):
        pos = env.state.positions[b].double().numpy()
        assert pos.shape == (n + 1, 2)
        np.testing.assert_allclose(obs[b, :, :10], ref_neighbour_vectors(pos, n), atol=1e-5)
        nbrs = knn_lists(pos)
        graph = nx.DiGraph()
        graph.add_nodes_from(range(n + 1))
        for i, js in enumerate(nbrs):  # device i hears from its k nearest: edge neighbour -> device
            for j in js:
                graph.add_edge(int(j), i, weight=float(np.linalg.norm(pos[j] - pos[i])))
        grad = nx.single_source_dijkstra_path_length(graph, n)  # leader is device n
        for i in range(n):
            gs = [grad.get(int(j), math.inf) for j in nbrs[i]]
            if not any(math.isfinite(x) for x in gs):
                continue  # unreachable from the leader: no defined direction
            best = nbrs[i][int(np.argmin(gs))]
            np.testing.assert_allclose(obs[b, i, 10:], pos[best] - pos[i], atol=1e-5, err_msg=f"env {b} agent {i}")
            checked += 1
    assert checked > n  # most agents are reached by the gradient


def test_leader_neighbour_of_leader_points_at_it():
    env = leader_env(10)
    env.reset()
    td = env.step(stay(env))["next"]
    pos = env.state.positions[0].double().numpy()
    for i, js in enumerate(knn_lists(pos)[:10]):
        if 10 in js:  # the leader is a neighbour: the gradient minimum (0) is the leader itself
            np.testing.assert_allclose(td["agents", "observation"][0, i, 10:].numpy(), pos[10] - pos[i], atol=1e-5)


# -- moves, rewards through the env ---------------------------------------------------------------
def test_env_moves_and_rewards_consistent():
    env = fast_env("leader", num_envs=2, n_agents=9, seed=1)
    env.reset()
    before = env.state.positions.clone()
    actions = torch.arange(9).view(1, 9).expand(2, 9).clone()
    out = env.step(action_td(env, actions))["next"]
    after = env.state.positions
    moves = torch.tensor([[0, 1], [0, -1], [1, 0], [-1, 0], [1, 1], [-1, 1], [1, -1], [-1, -1], [0, 0]]) * 0.05
    torch.testing.assert_close(after[:, :9] - before[:, :9], moves.expand(2, 9, 2), atol=1e-6, rtol=0)
    torch.testing.assert_close(after[:, 9], before[:, 9])  # the leader is still while training
    comp = out["agents", "info"]
    total = comp["collision"] + comp["distance_to_leader"]
    torch.testing.assert_close(out["agents", "reward"], total)
    dist = (after[:, :9] - after[:, 9:]).norm(dim=-1)
    torch.testing.assert_close(comp["distance_to_leader"][..., 0], -dist, atol=1e-5, rtol=0)


def test_env_moving_leader():
    env = fast_env("leader", num_envs=2, n_agents=6, leader_moves=True, change_every=2)
    env.reset()
    start = env.state.positions[:, 6].clone()
    for _ in range(6):
        env.step(stay(env))
    assert (env.state.positions[:, 6] - start).norm(dim=-1).min() > 0


# -- seeding --------------------------------------------------------------------------------------
def run(env, steps=5):
    g = torch.Generator().manual_seed(42)
    td = env.reset()
    obs, rew = [td["agents", "observation"].clone()], []
    for _ in range(steps):
        td = env.step(action_td(env, torch.randint(0, env.task.n_actions, (env.num_envs, env.n_agents), generator=g)))[
            "next"
        ]
        obs.append(td["agents", "observation"].clone())
        rew.append(td["agents", "reward"].clone())
    return torch.stack(obs), torch.stack(rew)


@pytest.mark.parametrize("task", ["flocking", "leader"])
def test_seed_reproducible(task):
    kw = {"leader_moves": True} if task == "leader" else {}
    a = run(fast_env(task, num_envs=2, n_agents=8, seed=7, **kw))
    b = run(fast_env(task, num_envs=2, n_agents=8, seed=7, **kw))
    c = run(fast_env(task, num_envs=2, n_agents=8, seed=8, **kw))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0])
    env = fast_env(task, num_envs=2, n_agents=8, seed=0, **kw)
    env.set_seed(7)
    d = run(env)
    assert torch.equal(a[0], d[0]) and torch.equal(a[1], d[1])


# -- episodes -------------------------------------------------------------------------------------
FLAGS = ("done", "terminated", "truncated")


@pytest.mark.parametrize("task", ["flocking", "leader"])
def test_truncation_at_episode_length(task):
    env = fast_env(task, num_envs=2, n_agents=6, episode_length=4)
    env.reset()
    for t in range(1, 5):
        out = env.step(stay(env))["next"]
        last = t == 4
        for root in (out, out["agents"]):
            assert root["truncated"].all().item() is last and root["done"].all().item() is last
            assert not root["truncated"].any().item() or last
            assert not root["terminated"].any()
    assert out["agents", "truncated"].shape == (2, 6, 1) and out["truncated"].shape == (2, 1)


@pytest.mark.parametrize("task", ["flocking", "leader"])
def test_rollout_auto_resets(task):
    env = fast_env(task, num_envs=2, n_agents=6, episode_length=4)
    td = env.rollout(10, break_when_any_done=False)
    done = td["next", "done"][..., 0]
    expected = torch.tensor([t % 4 == 3 for t in range(10)])
    assert torch.equal(done, expected.expand(2, 10))
    assert torch.equal(td["next", "agents", "done"][..., 0], expected.view(1, 10, 1).expand(2, 10, 6))
    assert not td["next", "terminated"].any() and not td["next", "agents", "terminated"].any()
    # after a done the next root obs is a fresh spawn, not the terminal one
    for t in (4, 8):
        assert not torch.allclose(td[:, t]["agents", "observation"], td[:, t - 1]["next", "agents", "observation"])
        assert not td[:, t]["done"].any()
    short = env.rollout(10)  # break_when_any_done=True stops at the first truncation
    assert short.batch_size == (2, 4)


@pytest.mark.parametrize("task", ["flocking", "leader"])
@pytest.mark.parametrize("level", ["root", "agents"])
def test_partial_reset(task, level):
    kw = {"leader_moves": True} if task == "leader" else {}
    env = fast_env(task, num_envs=3, n_agents=6, episode_length=8, **kw)
    td = env.reset()
    for _ in range(3):
        td = env.step(stay(env))["next"]
    pos = env.state.positions.clone()
    extras = {k: v.clone() for k, v in env.state.extras.items()}
    mask = torch.tensor([[True], [False], [True]])
    assert set(env.reset_keys) == {"_reset", ("agents", "_reset")}
    # TorchRL's contract: the caller passes the current data with the mask; entries of envs not reset are kept
    if level == "root":
        out = env.reset(td.clone().set("_reset", mask))
    else:
        out = env.reset(td.clone().set(("agents", "_reset"), mask.view(3, 1, 1).expand(3, 6, 1).clone()))
    assert env.state.step.tolist() == [0, 3, 0]
    assert torch.equal(env.state.positions[1], pos[1])
    assert not torch.equal(env.state.positions[0], pos[0]) and not torch.equal(env.state.positions[2], pos[2])
    for key, value in extras.items():
        assert torch.equal(env.state.extras[key][1], value[1])
    torch.testing.assert_close(out["agents", "observation"][1], td["agents", "observation"][1])
    for b in range(3):
        ref = ref_neighbour_vectors(env.state.positions[b].double().numpy(), 6)
        np.testing.assert_allclose(out["agents", "observation"][b, :, :10].numpy(), ref, atol=1e-5)
    # the env that was not reset still truncates on schedule, the reset ones later
    env2_done = []
    for _ in range(5):
        env2_done.append(env.step(stay(env))["next", "done"][:, 0].clone())
    assert env2_done[-1].tolist() == [False, True, False]
    assert not any(d.any() for d in env2_done[:-1])
