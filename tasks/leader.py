"""Follow the leader (thesis 6.2): agents learn to approach a scripted leader they only know by gradient."""

from __future__ import annotations

import torch

from scarlib.aggregate import Topology
from scarlib.envs.task import MOVES, Task, WorldState


class FollowTheLeader(Task):
    """A scripted leader device (index ``N``, after the learners) and N followers.

    The leader is still while training; with ``leader_moves=True`` (evaluation) it picks one of the 8
    moves at random every ``change_every`` (h) steps. Reward = collision − distance to the leader.

    Example::

        task = make_task("leader")               # scarlib.make_task: the YAML's values
        state = task.spawn(1, torch.Generator().manual_seed(0))
        task.sensors(state)["leader"].sum()      # tensor(1): only the leader device senses it
    """

    name = "leader"
    n_actions = 9
    reward_components = ("collision", "distance_to_leader")
    sensors_provided = ("leader", "k_nearest", "delta")
    privileged_provided = ("leader_direction",)

    def __init__(
        self,
        leader_moves: bool,
        change_every: int,
        leader_step_size: float | None,
        collision_weight: float,
        leader_distance_weight: float,
        train_spawn_scale: float,
        train_leader_scale: float,
        **kwargs,
    ) -> None:
        self.leader_moves = leader_moves
        self.train_spawn_scale = train_spawn_scale
        self.train_leader_scale = train_leader_scale
        self.change_every = change_every
        self.leader_step_size = leader_step_size
        self.collision_weight = collision_weight
        self.leader_distance_weight = leader_distance_weight
        super().__init__(**kwargs)

    @property
    def n_devices(self) -> int:
        return self.n_agents + 1

    def spawn(self, num_envs: int, generator: torch.Generator, device: str | torch.device = "cpu") -> WorldState:
        state = super().spawn(num_envs, generator, device)
        if self.train_spawn_scale > 1:  # each world's square scaled by a factor uniform in [1, train_spawn_scale]
            f = 1 + torch.rand(num_envs, 1, 1, generator=generator) * (self.train_spawn_scale - 1)
            state.positions = state.positions * f.to(state.positions.device)
        if self.train_leader_scale > 1:  # half the worlds: the leader's position scaled by [1, train_leader_scale]
            u = torch.rand(num_envs, 1, generator=generator)
            f = 1 + (2 * u - 1).clamp_min(0) * (self.train_leader_scale - 1)
            state.positions[:, self.n_agents] = state.positions[:, self.n_agents] * f.to(state.positions.device)
        state.extras["heading"] = torch.zeros(num_envs, dtype=torch.long, device=device)
        return state

    def move(self, state: WorldState, actions: torch.Tensor, generator: torch.Generator) -> WorldState:
        new = super().move(state, actions, generator)
        if self.leader_moves:
            heading = state.extras["heading"]
            draw = torch.randint(0, 8, heading.shape, generator=generator).to(heading.device)
            heading = torch.where(state.step % self.change_every == 0, draw, heading)
            step = self.step_size if self.leader_step_size is None else self.leader_step_size
            new.positions[:, self.n_agents] += MOVES.to(heading.device)[heading] * step
            new.extras["heading"] = heading
        return new

    def sensors(self, state: WorldState) -> dict[str, torch.Tensor]:
        b, d = state.positions.shape[:2]
        leader = torch.zeros(b, d, dtype=torch.bool, device=state.positions.device)
        leader[:, self.n_agents] = True
        # how many of each device's (distance-sorted) neighbour slots are its k nearest
        k_nearest = torch.full((b, d), self.k, dtype=torch.long, device=state.positions.device)
        delta = torch.full((b, d), self.delta, device=state.positions.device)
        return {"leader": leader, "k_nearest": k_nearest, "delta": delta}

    def leader_distance(self, state: WorldState) -> torch.Tensor:
        """Euclidean distance of each follower to the leader ``[B, N]``."""
        pos = state.positions
        return (pos[:, : self.n_agents] - pos[:, self.n_agents : self.n_agents + 1]).norm(dim=-1)

    def privileged(self, state: WorldState) -> dict[str, torch.Tensor]:
        """``leader_direction``: the unit vector from each follower to the leader ``[B, N, 2]`` (0 on it)."""
        pos = state.positions
        way = pos[:, self.n_agents : self.n_agents + 1] - pos[:, : self.n_agents]
        return {"leader_direction": way / way.norm(dim=-1, keepdim=True).clamp_min(1e-9)}

    def rewards(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        return {
            "collision": self.collision_weight * self.collision(self.nearest_distance(state, topo)),
            "distance_to_leader": -self.leader_distance_weight * self.leader_distance(state),
        }

    def heuristic_actions(self, observation: torch.Tensor) -> torch.Tensor:
        """Scripted follower: the move that best matches the observed direction to the leader (stay if none).

        The direction is the last two numbers of the observation (the vector to the neighbour that is
        closest to the leader along the aggregate gradient); collisions are ignored.
        """
        return self.move_toward(observation[..., -2:])

    def evaluation_overrides(self) -> dict[str, object]:
        # still while training, moving in evaluation (as the original); evaluation spawns in the plain square
        return {"leader_moves": True, "train_spawn_scale": 1.0, "train_leader_scale": 1.0}

    def metric_directions(self) -> dict[str, int]:
        return {**super().metric_directions(), "leader_distance_mean": -1}

    def markers(self, state: WorldState) -> torch.Tensor:
        """The scripted leader (drawn apart in recordings and renders)."""
        return self.sensors(state)["leader"]

    def metrics(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        out = super().metrics(state, topo)
        out["leader_distance_mean"] = self.alive_mean(state, self.leader_distance(state))
        return out

    def main_metric(self) -> str:
        """``leader_distance_mean``: how close the (alive) followers are to the leader."""
        return "leader_distance_mean"


class LinkedFollowTheLeader(FollowTheLeader):
    """Follow the leader over symmetric k-nearest links (``task=leader_linked``); otherwise the same task.

    On the original's directed k-nearest graph a clump of more than k followers holds only links to itself,
    loses every route to the leader and (with the original's observation) then points at its nearest
    neighbour. Here i and j are linked when either is among the other's k nearest; observation, reward and
    metrics still read the k nearest (the first k slots).
    """

    symmetric_links = True
