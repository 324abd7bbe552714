"""Federated (decentralised) training: per-agent parameters mixed with neighbours' by gossip, no central learner.

Each agent learns its own parameter set from its own experience (exactly as in DTDE). Every ``every``
training iterations, each agent replaces its parameters by a Metropolis–Hastings weighted average with its
current neighbours', computed by an aggregate program (:func:`gossip_program`) on the same engine the
observations run on — one exchange of ``nbr`` values per gossip.

Design choices (documented in the README):

- **Parameters, not gradients.** Averaging parameters every K iterations is local SGD / gossip averaging:
  agents train independently between exchanges and communicate ``K`` times less than per-step gradient
  gossip would, which is the point of decentralised learning on a swarm's radio budget.
- **The gossip graph.** Parameters are per agent, shared by that agent's copies in all ``B`` environments of a
  batch, so one graph is needed: the neighbour graph of **environment 0** (the swarm's "real" world; the other
  environments are parallel experience), closed under reversal (``knn(..., symmetric=True)``) so that the
  Metropolis weights are symmetric and doubly stochastic. On a connected graph repeated gossip converges to the
  network average; on a disconnected one each component converges to its own average.
- **One common initial model** (``common_init``, as FedAvg): every agent starts from agent 0's parameters;
  averaging independently initialised networks mixes hidden units that do not correspond.
- ``every=0`` with ``common_init=false`` never communicates: training is then exactly DTDE (bit-identical).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from scarlib.aggregate import AggregateEngine, Topology, knn, nbr, sense, sum_hood
from scarlib.train.callbacks import TrainerCallback

__all__ = ["Gossip", "gossip_program", "gossip_once", "consensus_distance"]


def gossip_program(mixing: float):
    """An aggregate program: ``p_i + mixing · Σ_j w_ij (p_j − p_i)`` with Metropolis weights
    ``w_ij = 1 / (1 + max(deg_i, deg_j))`` over the current neighbours (sensor ``params``: ``[B, N, D]``).

    Neighbours' values come from their previous round (field-calculus ``nbr``), so one exchange takes three
    rounds on the same sensors: the first exports presence, the second degrees, the third mixes.
    """

    def program() -> Tensor:
        p = sense("params")
        degree = sum_hood(nbr(torch.ones_like(p[..., 0])))  # in p's dtype: the weights are exact
        their = nbr(degree)
        larger = (their + degree + abs(their - degree)) * 0.5  # max(deg_j, deg_i), elementwise
        weight = (1.0 / (1.0 + larger)).map(lambda w: w.unsqueeze(-1))
        return p + mixing * sum_hood(weight * (nbr(p) - p))  # no neighbours: the sum is 0, p stays

    return program


def gossip_once(params: Tensor, topology: Topology, mixing: float) -> Tensor:
    """One gossip exchange of a ``[B, N, D]`` field over ``topology`` (a fresh engine: no state carried over).

    Example::

        topo = knn(positions, k=5, symmetric=True)
        mixed = gossip_once(params, topo, mixing=0.5)
    """
    b, n = params.shape[:2]
    engine = AggregateEngine(gossip_program(mixing), num_envs=b, n=n, device=params.device)
    return engine.step(topology, {"params": params}, rounds=3)


def consensus_distance(params: list[Tensor]) -> float:
    """Mean over agents of the squared distance of its parameter vector to the agents' average."""
    flat = torch.cat([p.detach().reshape(p.shape[0], -1) for p in params], dim=1)
    return float(((flat - flat.mean(0, keepdim=True)) ** 2).sum(1).mean())


class Gossip(TrainerCallback):
    """Trainer callback of ``mode=federated``: mixes the algorithm's per-agent parameters every ``every`` iterations.

    Reports per iteration ``consensus_distance`` (after mixing) and ``gossip_bytes_per_agent_step``: the bytes
    each agent broadcasts per environment step (its parameters as float32, plus its degree, once per gossip).

    Example::

        trainer = Trainer(compose_config(["mode=federated", "mode.gossip.every=2"]), run_dir)
    """

    columns = ("consensus_distance", "gossip_bytes_per_agent_step")

    def __init__(self, every: int, mixing: float, k: int | None, common_init: bool) -> None:  # conf/mode/federated.yaml
        self.every = int(every)
        self.common_init = bool(common_init)
        self.mixing = float(mixing)
        self.k = k
        self.exchanges = 0

    def on_train_start(self, trainer: Any, start: int) -> None:
        if self.common_init and start == 0:  # a resumed run has its own (mixed) parameters already
            trainer.algorithm.start_from_one_model()

    def on_iteration_end(self, trainer: Any, row: dict[str, Any]) -> None:
        params = trainer.algorithm.agent_parameters()
        if not params:
            raise ValueError("mode=federated needs per-agent parameters (mode.share_params=false)")
        gossiped = self.every > 0 and trainer.iteration % self.every == 0
        if gossiped:
            env = trainer.env
            topology = knn(env.state.positions[:1, : env.n_agents], k=self.k or env.task.k, symmetric=True)
            flat = torch.cat([p.detach().reshape(p.shape[0], -1) for p in params], dim=1)
            mixed = gossip_once(flat.unsqueeze(0), topology, self.mixing)[0]
            with torch.no_grad():
                start = 0
                for p in params:
                    size = p[0].numel()
                    p.copy_(mixed[:, start : start + size].reshape(p.shape))
                    start += size
            self.exchanges += 1
        steps_per_iteration = trainer.cfg.trainer.frames_per_batch // trainer.cfg.trainer.num_envs
        sent = (sum(p[0].numel() for p in params) + 1) * 4 if self.every > 0 else 0
        row["consensus_distance"] = consensus_distance(params)
        row["gossip_bytes_per_agent_step"] = sent / (max(self.every, 1) * steps_per_iteration) if sent else 0.0

    def state_dict(self) -> dict[str, Any]:
        return {"exchanges": self.exchanges}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.exchanges = int(state["exchanges"])
