"""Cohesion and collision (thesis 6.1): agents learn to keep their 5 nearest neighbours at about δ."""

from __future__ import annotations

import torch

from scarlib.aggregate import Topology
from scarlib.envs.task import Task, WorldState


class Flocking(Task):
    """Reward = cohesion + collision from each agent's k nearest neighbour distances (next state).

    Example::

        task = Flocking(n_agents=50, delta=0.2)
        state = task.spawn(2, torch.Generator().manual_seed(0))
        r = task.rewards(state, task.topology(state))   # {"cohesion": [2, 50], "collision": [2, 50]}
    """

    name = "flocking"
    n_actions = 8
    reward_components = ("cohesion", "collision")

    def __init__(self, cohesion_weight: float = 1.0, collision_weight: float = 1.0, **kwargs) -> None:
        self.cohesion_weight = cohesion_weight
        self.collision_weight = collision_weight
        super().__init__(**kwargs)

    def rewards(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        dist = topo.dist[:, : self.n_agents, : self.k]
        return {
            "cohesion": self.cohesion_weight * self.cohesion(dist[..., -1]),
            "collision": self.collision_weight * self.collision(dist[..., 0]),
        }
