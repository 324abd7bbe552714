"""Cohesion and collision (thesis 6.1): agents learn to keep their 5 nearest neighbours at about δ."""

from __future__ import annotations

import torch

from scarlib.aggregate import Topology
from scarlib.envs.task import MOVES, Task, WorldState


class Flocking(Task):
    """Reward = cohesion + collision from each agent's k nearest neighbour distances (next state).

    Example::

        task = make_task("flocking", delta=0.2)     # scarlib.make_task: the YAML's values
        state = task.spawn(2, torch.Generator().manual_seed(0))
        r = task.rewards(state, task.topology(state))   # {"cohesion": [2, 50], "collision": [2, 50]}
    """

    name = "flocking"
    n_actions = 8
    reward_components = ("cohesion", "collision")

    def __init__(self, cohesion_weight: float, collision_weight: float, **kwargs) -> None:
        self.cohesion_weight = cohesion_weight
        self.collision_weight = collision_weight
        super().__init__(**kwargs)

    def heuristic_actions(self, observation: torch.Tensor) -> torch.Tensor:
        """Scripted flocker: away from the nearest neighbour if closer than δ, else toward the neighbours' mean.

        Reads the k sorted neighbour vectors (the first ``2k`` numbers, zero-padded); the move is the one
        that best matches the wanted direction. With a stay move (tasks that have one) an agent whose
        farthest neighbour is within δ stays; flocking has none, so it keeps moving toward the mean.
        """
        vec = observation[..., : 2 * self.k].unflatten(-1, (self.k, 2))  # [B, N, k, 2]
        dist = vec.norm(dim=-1)
        valid = dist > 0
        count = valid.sum(-1, keepdim=True).clamp_min(1)
        mean = vec.sum(-2) / count  # zero rows add nothing
        too_close = valid[..., 0] & (dist[..., 0] < self.delta)
        too_far = dist.max(-1).values > self.delta
        has_stay = bool((MOVES[: self.n_actions].abs().sum(-1) == 0).any())
        wanted = torch.where((too_far | (not has_stay)).unsqueeze(-1), mean, torch.zeros_like(mean))
        wanted = torch.where(too_close.unsqueeze(-1), -vec[..., 0, :], wanted)
        return self.move_toward(wanted)

    def rewards(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        return {
            "cohesion": self.cohesion_weight * self.cohesion(self.farthest_distance(state, topo)),
            "collision": self.collision_weight * self.collision(self.nearest_distance(state, topo)),
        }
