"""VDN's neighbourhood mixer (``algorithm=vdn``, the default mixer): mutual neighbours from the observation, the
mixed value and the loss against hand computations."""

from __future__ import annotations

import pytest
import torch
from _cli import tiny_config
from torch.nn import functional as F  # noqa: N812

from scarlib.algorithms.base import ACTION, AGENTS, OBS
from scarlib.algorithms.vdn import NEIGHBOURS, mutual_neighbours, neighbourhood_sum
from scarlib.config.build import build_algorithm, build_env, compose_config, validate_config


def test_mutual_neighbours_by_hand():
    # 2-NN on a line 0, 1, 3, 7: 0→{1,2}, 1→{0,2}, 2→{1,0}, 3→{2,1}; mutual pairs: 0-1, 0-2, 1-2
    pos = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [7.0, 0.0]])
    nbrs = [[1, 2], [0, 2], [1, 0], [2, 1]]
    obs = torch.stack([torch.cat([pos[j] - pos[i] for j in row]) for i, row in enumerate(nbrs)])
    assert mutual_neighbours(obs).tolist() == [[1, 2], [0, 2], [1, 0], [-1, -1]]
    # batch dims pass through; zero (padding) slots are never matched
    padded = torch.cat([obs[:, :2], torch.zeros(4, 2)], dim=-1).expand(3, 4, 4)
    assert mutual_neighbours(padded).tolist() == [[[1, -1], [0, -1], [-1, -1], [-1, -1]]] * 3


def test_ambiguous_vectors_are_left_out():
    # two pairs with the same relative vector: nobody can tell which agent it is
    pos = torch.tensor([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [11.0, 0.0]])
    obs = torch.stack([pos[1] - pos[0], pos[0] - pos[1], pos[3] - pos[2], pos[2] - pos[3]])
    assert mutual_neighbours(obs).tolist() == [[-1], [-1], [-1], [-1]]


def test_neighbourhood_sum_by_hand():
    values = torch.tensor([[1.0, 10.0, 100.0, 1000.0]])
    nbrs = torch.tensor([[[1, 2], [0, -1], [-1, -1], [2, 2]]])
    expected = [[[111.0], [11.0], [100.0], [1200.0]]]
    assert neighbourhood_sum(values, nbrs).tolist() == expected
    assert neighbourhood_sum(values.unsqueeze(-1), nbrs).tolist() == expected  # [*B, N, 1] values too


def test_local_loss_is_the_neighbourhood_td_loss():
    cfg = tiny_config("algorithm=vdn", "algorithm.loss_function=l2", "algorithm.minibatch_size=16", record_eval=False)
    assert cfg.algorithm.mixer == "neighbourhood"
    assert tiny_config("algorithm=vdn", "algorithm.mixer=team", record_eval=False).algorithm.mixer == "team"
    torch.manual_seed(0)
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0)
    algo = build_algorithm(cfg, env)
    batch = env.rollout(5, algo.collection_policy, break_when_any_done=False)
    algo.process(batch)
    n = env.n_agents
    # the recovered neighbours are true k-nearest neighbours (of the last state the env saw)
    last = mutual_neighbours(batch[:, -1].get(("next", *OBS)))
    true = env.topology.idx[:, :n, : last.shape[-1]]
    found = last >= 0
    assert found.float().mean() > 0.5 and (last == true)[found].all()

    sample = algo.buffer.sample()
    b = cfg.algorithm.minibatch_size
    nb = sample.get(NEIGHBOURS)
    torch.testing.assert_close(sample.get(("next", *NEIGHBOURS)), nb)
    with torch.no_grad():
        q = algo.value_net(sample.clone()).get((AGENTS, "action_value"))
        chosen = q.gather(-1, sample.get(ACTION).unsqueeze(-1)).squeeze(-1)  # [b, N]
        with algo.loss.target_local_value_network_params.to_module(algo.value_net):
            q_next = algo.value_net(sample.get("next").clone()).get((AGENTS, "action_value")).max(-1).values
        # hand-computed neighbourhood sums, agent by agent
        pred = torch.zeros(b, n)
        boot = torch.zeros(b, n)
        for f in range(b):
            for i in range(n):
                members = [i, *[j for j in nb[f, i].tolist() if j >= 0]]
                pred[f, i] = chosen[f, members].sum()
                boot[f, i] = q_next[f, members].sum()
        reward = sample.get(("next", "reward")).squeeze(-1)
        assert reward.shape == (b, n)
        not_term = (~sample.get(("next", AGENTS, "terminated"))).float().squeeze(-1)
        expected = F.mse_loss(pred, reward + cfg.algorithm.gamma * not_term * boot)
        torch.testing.assert_close(algo.loss(sample.clone())["loss"], expected)


def test_unknown_mixer_is_refused():
    with pytest.raises(ValueError, match="algorithm.mixer"):
        validate_config(tiny_config("algorithm=vdn", "algorithm.mixer=qmix", record_eval=False))


def test_flocking_preset_uses_the_neighbourhood_mixer():
    cfg = compose_config(["experiment=flocking_ctde_vdn"])
    assert (cfg.algorithm.name, cfg.algorithm.mixer, cfg.algorithm.double_dqn) == ("vdn", "neighbourhood", False)
    assert compose_config(["experiment=flocking_ctde_vdn", "algorithm.mixer=team"]).algorithm.mixer == "team"
