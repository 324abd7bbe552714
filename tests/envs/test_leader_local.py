"""``observation=leader_local`` against numpy/networkx: who is linked to the leader (or within its sensing range),
the vector each of them reads, and the zeros everyone else reads."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from scarlib.config.build import build_env, compose_config

K = 5
DELTA = 0.2


def local_env(task: str, n_agents: int, num_envs: int = 3, seed: int = 0, *overrides: str):
    cfg = compose_config([f"task={task}", "observation=leader_local", *overrides])
    return build_env(cfg.task, cfg.observation, num_envs=num_envs, seed=seed, n_agents=n_agents)


def k_nearest(pos: np.ndarray, i: int, k: int = K) -> np.ndarray:
    d = np.linalg.norm(pos - pos[i], axis=1)
    d[i] = np.inf
    return np.argsort(d, kind="stable")[:k]


def task_graph(pos: np.ndarray, symmetric: bool) -> nx.DiGraph:
    """The k-nearest graph, brute force: i -> j when j is among i's k nearest (and j -> i too when symmetric)."""
    g = nx.DiGraph()
    g.add_nodes_from(range(len(pos)))
    for i in range(len(pos)):
        for j in k_nearest(pos, i):
            g.add_edge(i, int(j))
            if symmetric:
                g.add_edge(int(j), i)
    return g


def reference(pos: np.ndarray, n_agents: int, symmetric: bool, sensing_range: float | None = None) -> np.ndarray:
    """Per follower: its k nearest's vectors / δ, the vector to the leader / δ if the leader is a successor on the
    graph (and within ``sensing_range``), else zeros, and the 1/0 flag: ``[N, 2k + 3]``."""
    leader = n_agents
    g = task_graph(pos, symmetric)
    out = np.zeros((n_agents, 2 * K + 3))
    for i in range(n_agents):
        out[i, : 2 * K] = ((pos[k_nearest(pos, i)] - pos[i]) / DELTA).reshape(-1)
        vec = pos[leader] - pos[i]
        if g.has_edge(i, leader) and (sensing_range is None or np.linalg.norm(vec) <= sensing_range):
            out[i, 2 * K : 2 * K + 2] = vec / DELTA
            out[i, -1] = 1.0
    return out


def check(env, obs: torch.Tensor, symmetric: bool, sensing_range: float | None = None) -> int:
    """Every env's observation equals the reference; returns how many followers saw the leader."""
    seen = 0
    for b in range(env.num_envs):
        pos = env.state.positions[b].double().numpy()
        want = reference(pos, env.n_agents, symmetric, sensing_range)
        np.testing.assert_allclose(obs[b].double().numpy(), want, atol=1e-4)
        seen += int(want[:, -1].sum())
    return seen


def random_step(env, td: TensorDict, seed: int) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    actions = torch.randint(0, env.task.n_actions, (env.num_envs, env.n_agents), generator=gen)
    td.set(("agents", "action"), actions)
    return env.step(td)["next"]


@pytest.mark.parametrize(("task", "symmetric"), [("leader_linked", True), ("leader", False)])
def test_leader_local_is_the_leaders_direct_neighbours_vectors(task, symmetric):
    env = local_env(task, n_agents=30, num_envs=3, seed=1)
    assert env.obs_size == 2 * K + 3
    td = env.reset()
    seen = check(env, td["agents", "observation"], symmetric)  # right from the reset: rounds_per_step 2
    for t in range(3):
        td = random_step(env, td, seed=t)
        seen += check(env, td["agents", "observation"], symmetric)
    if symmetric:  # the leader's k nearest followers are linked to it, in every env and step
        assert seen >= K * env.num_envs * 4
    assert seen < 30 * env.num_envs * 4 // 2  # only a few see it: the point of the observation


def test_a_sensing_range_keeps_only_the_linked_followers_that_near():
    env = local_env("leader_linked", 30, 4, 2, "observation.sensing_range=0.6")
    assert env.observation.sensing_range == pytest.approx(0.6)
    td = env.reset()
    for t in range(2):
        td = random_step(env, td, seed=t)
    seen = check(env, td["agents", "observation"], symmetric=True, sensing_range=0.6)
    everyone = local_env("leader_linked", 30, 4, 2)
    td_all = everyone.reset()
    for t in range(2):
        td_all = random_step(everyone, td_all, seed=t)
    assert torch.equal(everyone.state.positions, env.state.positions)  # the same worlds, the same moves
    assert 0 < seen < int(td_all["agents", "observation"][..., -1].sum())  # the range drops some, not all


def test_leader_local_shares_leader_scaleds_neighbour_vectors_and_holds_no_gradient():
    cfg = compose_config(["task=leader_linked", "observation=leader_scaled"])
    scaled = build_env(cfg.task, cfg.observation, num_envs=2, seed=3, n_agents=40)
    local = local_env("leader_linked", 40, 2, 3)
    a, b = scaled.reset(), local.reset()
    for t in range(10):  # the same worlds, the same moves; the gradient spreads 4 hops a step
        a, b = random_step(scaled, a, seed=t), random_step(local, b, seed=t)
    assert torch.equal(scaled.state.positions, local.state.positions)
    a, b = a["agents", "observation"], b["agents", "observation"]
    torch.testing.assert_close(a[..., : 2 * K], b[..., : 2 * K])
    blind = b[..., -1] == 0
    assert blind.any() and (b[..., 2 * K : 2 * K + 2][blind] == 0).all()  # the blind know nothing of the leader
    assert (a[..., -2:][blind].norm(dim=-1) > 0).any()  # where the gradient observation does point somewhere


@pytest.mark.parametrize("value", ["-1", "0", "true", "'far'"])
def test_a_bad_sensing_range_fails_at_build(value):
    with pytest.raises(ValueError, match="observation.sensing_range="):
        local_env("leader_linked", 10, 1, 0, f"observation.sensing_range={value}")


def _flat(node, prefix: str = "") -> dict:
    out: dict = {}
    for key, value in node.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def _preset_pair(base: str, preset: str) -> tuple[dict, dict, set]:
    """Both presets' composed configs, flattened, and the keys whose values differ."""
    from omegaconf import OmegaConf

    a, b = (_flat(OmegaConf.to_container(compose_config([f"experiment={p}"]), resolve=True)) for p in (base, preset))
    return a, b, {k for k in a.keys() | b.keys() if a.get(k) != b.get(k)}


def test_the_three_leader_presets_differ_only_in_observation_and_model():
    """leader_ctde_dqn (hand-written gradient), leader_local_dqn (no exchange), leader_comm_dqn (learned messages)."""
    from omegaconf import OmegaConf

    flat = {
        p: _flat(OmegaConf.to_container(compose_config([f"experiment={p}"]), resolve=True))
        for p in ("leader_ctde_dqn", "leader_local_dqn", "leader_comm_dqn")
    }
    hand, local, comm = flat["leader_ctde_dqn"], flat["leader_local_dqn"], flat["leader_comm_dqn"]
    differ = {k for k in hand.keys() | local.keys() | comm.keys() if not hand.get(k) == local.get(k) == comm.get(k)}
    assert differ and all(k.startswith(("observation.", "model.")) for k in differ), sorted(differ)
    assert (hand["observation.name"], local["observation.name"], comm["observation.name"]) == (
        "leader_crowding",
        "leader_local",
        "leader_local",
    )
    assert "model.name" not in local and comm["model.name"] == "comm"
    assert (comm["model.aggregate"], comm["model.rounds"]) == ("attention", 2)
    assert comm["task._target_"].endswith("LinkedFollowTheLeader") and comm["task.train_leader_scale"] == 3.0
    assert comm["algorithm.name"] == "dqn" and comm["mode.name"] == "ctde"
    comm_keys = {k for k, v in comm.items() if k.startswith("model.") and v is not None}  # null: as if absent
    assert {k for k in differ if k.startswith("model.")} == comm_keys - set(local)


def test_leader_memory_dqn_is_leader_comm_dqn_with_a_learned_rep_folded_by_max_over_four_rounds_trained_longer():
    comm, memory, differ = _preset_pair("leader_comm_dqn", "leader_memory_dqn")
    assert differ == {
        "model.memory",
        "model.aggregate",
        "model.rounds",
        "trainer.iterations",
        "algorithm.average_from_iteration",
    }, sorted(differ)
    assert (memory["model.memory"], memory["model.aggregate"], comm["model.memory"]) == (16, "max", 0)
    assert (memory["model.rounds"], comm["model.rounds"]) == (4, 2)  # the hand-written leader program's 4 rounds
    assert (memory["trainer.iterations"], memory["algorithm.average_from_iteration"]) == (200, 150)
    assert (comm["trainer.iterations"], comm["algorithm.average_from_iteration"]) == (120, 90)


def test_leader_gradient_dqn_is_leader_memory_dqn_with_two_learned_gradients_told_the_way_to_the_leader():
    memory, gradient, differ = _preset_pair("leader_memory_dqn", "leader_gradient_dqn")
    assert differ == {"model.gradients", "model.gradient_rounds", "model.predict"}, sorted(differ)
    assert (memory["model.gradients"], gradient["model.gradients"]) == (0, 2)
    assert (memory["model.gradient_rounds"], gradient["model.gradient_rounds"]) == (None, 4)
    assert (memory["model.predict"], gradient["model.predict"]) == ([], ["leader_direction"])
    assert gradient["observation.name"] == "leader_local"  # no hand-written gradient in what the agents sense


def test_leader_hybrid_dqn_is_leader_ctde_dqn_with_learned_messages_beside_the_hand_written_gradient():
    hand, hybrid, differ = _preset_pair("leader_ctde_dqn", "leader_hybrid_dqn")
    assert differ and all(k.startswith("model.") for k in differ), sorted(differ)
    assert hybrid["observation.name"] == "leader_crowding" and hybrid["model.name"] == "comm"
    assert (hybrid["model.aggregate"], hybrid["model.rounds"], hybrid["model.memory"]) == ("max", 2, 0)


def test_leader_predict_dqn_is_leader_memory_dqn_trained_to_predict_the_way_to_the_leader():
    memory, predict, differ = _preset_pair("leader_memory_dqn", "leader_predict_dqn")
    assert differ == {"model.predict"}, sorted(differ)
    assert (memory["model.predict"], predict["model.predict"]) == ([], ["leader_direction"])
    assert predict["observation.name"] == "leader_local"  # what the policy reads is leader_memory_dqn's
