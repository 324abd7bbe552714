"""Federated mode: gossip averaging on the engine against a numpy reference, K=0 is DTDE, resume is exact."""

from __future__ import annotations

import csv
import shutil

import networkx as nx
import numpy as np
import pytest
import torch
from _cli import tiny_config

from scarlib.aggregate import knn
from scarlib.train.federated import Gossip, consensus_distance, gossip_once
from scarlib.train.trainer import Trainer


def metropolis_matrix(topology, n: int) -> np.ndarray:
    """The gossip matrix built independently: networkx graph of the topology, Metropolis–Hastings weights."""
    graph = nx.Graph()
    graph.add_nodes_from(range(n))
    idx, mask = topology.idx[0].numpy(), topology.mask[0].numpy()
    graph.add_edges_from((i, int(idx[i, s])) for i in range(n) for s in range(idx.shape[1]) if mask[i, s])
    w = np.zeros((n, n))
    for i, j in graph.edges:
        w[i, j] = w[j, i] = 1.0 / (1 + max(graph.degree[i], graph.degree[j]))
    return w, graph


def test_one_exchange_matches_the_metropolis_update():
    torch.manual_seed(0)
    n, mixing = 25, 0.3
    topology = knn(torch.rand(1, n, 2), k=3, symmetric=True)
    w, _ = metropolis_matrix(topology, n)
    x = torch.randn(1, n, 6, dtype=torch.float64)
    expected = x[0].numpy() + mixing * (w @ x[0].numpy() - w.sum(1, keepdims=True) * x[0].numpy())
    np.testing.assert_allclose(gossip_once(x, topology, mixing)[0].numpy(), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("layout", ["connected", "two_islands"])
def test_repeated_gossip_reaches_each_components_average(layout):
    torch.manual_seed(1)
    n = 24
    pos = torch.rand(1, n, 2)
    if layout == "two_islands":
        pos[0, n // 2 :] += 50.0  # no k-NN edge can join the halves (k=5 < 12)
    topology = knn(pos, k=5, symmetric=True)
    _, graph = metropolis_matrix(topology, n)
    components = list(nx.connected_components(graph))
    assert len(components) == (1 if layout == "connected" else 2)
    x0 = torch.randn(1, n, 3, dtype=torch.float64)
    x = x0
    for _ in range(400):
        x = gossip_once(x, topology, 0.5)
    for comp in components:
        c = sorted(comp)
        np.testing.assert_allclose(x[0, c].numpy(), np.broadcast_to(x0[0, c].numpy().mean(0), (len(c), 3)), atol=1e-6)


def test_consensus_distance_against_numpy():
    a, b = torch.randn(5, 3, 2), torch.randn(5, 4)
    flat = np.concatenate([a.reshape(5, -1).numpy(), b.numpy()], axis=1)
    expected = ((flat - flat.mean(0)) ** 2).sum(1).mean()
    assert consensus_distance([a, b]) == pytest.approx(expected, rel=1e-6)


def _rows(path):
    return list(csv.DictReader(path.open()))


def test_never_gossiping_is_exactly_dtde(tmp_path):
    Trainer(tiny_config("mode=dtde"), tmp_path / "dtde").run()
    Trainer(
        tiny_config("mode=federated", "mode.gossip.every=0", "mode.gossip.common_init=false"), tmp_path / "fed"
    ).run()
    dtde, fed = _rows(tmp_path / "dtde" / "metrics.csv"), _rows(tmp_path / "fed" / "metrics.csv")
    assert [{k: r[k] for k in d} for d, r in zip(dtde, fed, strict=True)] == dtde
    assert all(float(r["gossip_bytes_per_agent_step"]) == 0.0 for r in fed)


def test_gossip_shrinks_the_consensus_distance(tmp_path):
    separate = "mode.gossip.common_init=false"
    Trainer(tiny_config("mode=federated", "mode.gossip.every=0", separate), tmp_path / "never").run()
    Trainer(tiny_config("mode=federated", "mode.gossip.mixing=1.0", separate), tmp_path / "every").run()
    never, every = _rows(tmp_path / "never" / "metrics.csv"), _rows(tmp_path / "every" / "metrics.csv")
    assert float(every[-1]["consensus_distance"]) < float(never[-1]["consensus_distance"])
    # each agent broadcasts its parameters (MLP 10-64-64-8, float32) and its degree once per iteration
    params = (10 * 64 + 64) + (64 * 64 + 64) + (64 * 8 + 8)
    steps = 20 // 2  # frames_per_batch / num_envs
    assert float(every[0]["gossip_bytes_per_agent_step"]) == pytest.approx((params + 1) * 4 / steps)


@pytest.mark.parametrize("algorithm", ["dqn", "ppo"])
def test_federated_training_starts_from_one_common_model(tmp_path, algorithm):
    trainer = Trainer(tiny_config("mode=federated", f"algorithm={algorithm}"), tmp_path / algorithm)
    algo = trainer.algorithm
    params = algo.agent_parameters()
    assert consensus_distance(params) > 0  # independently initialised, one parameter set per agent
    Gossip(every=1, mixing=0.5, k=None, common_init=True).on_train_start(trainer, 0)
    for p in params:
        assert torch.equal(p, p[:1].expand_as(p))
    if algorithm == "dqn":  # the target network starts from the same model
        online = algo.loss.value_network_params.flatten_keys()
        target = algo.loss.target_value_network_params.flatten_keys()
        assert all(torch.equal(target[k], online[k]) for k in online.keys())
    before = [p.clone() for p in params]  # a resumed run (start 3) keeps its own parameters
    Gossip(every=1, mixing=0.5, k=None, common_init=True).on_train_start(trainer, 3)
    assert all(torch.equal(a, b) for a, b in zip(before, params, strict=True))


def test_a_federated_run_starts_from_one_model_unless_told_otherwise(tmp_path):
    # lr 1e-12: the parameters stay at their initial values, so the consensus distance shows the start
    still = ["mode=federated", "mode.gossip.every=0", "algorithm.optimizer=sgd", "algorithm.lr=1e-12"]
    Trainer(tiny_config(*still, "trainer.iterations=1"), tmp_path / "common").run()
    Trainer(tiny_config(*still, "trainer.iterations=1", "mode.gossip.common_init=false"), tmp_path / "own").run()
    common = float(_rows(tmp_path / "common" / "metrics.csv")[0]["consensus_distance"])
    own = float(_rows(tmp_path / "own" / "metrics.csv")[0]["consensus_distance"])
    assert common < 1e-9 < 1.0 < own


def test_federated_checkpoints_resume_byte_identically(tmp_path):
    Trainer(
        tiny_config("mode=federated", "trainer.iterations=4", "trainer.checkpoint_every=2"), tmp_path / "full"
    ).run()
    shutil.copytree(tmp_path / "full", tmp_path / "cut")
    Trainer.from_checkpoint(tmp_path / "cut" / "checkpoints" / "iter_000002.pt").run()
    assert (tmp_path / "cut" / "metrics.csv").read_bytes() == (tmp_path / "full" / "metrics.csv").read_bytes()


def test_vdn_refuses_the_federated_mode(tmp_path):
    with pytest.raises(ValueError, match=r"algorithm=vdn does not support mode=federated"):
        Trainer(tiny_config("algorithm=vdn", "mode=federated"), tmp_path)
