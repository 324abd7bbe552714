"""Teams: the swarm's structure is an aggregate computation, re-run every step; agents gather with their team.

Every env step, after the agents move, the devices run a structure program over the current neighbour graph
(symmetric k-nearest links):

* **S** — :func:`~scarlib.aggregate.lib.elect_leaders` with grain ``g`` elects leaders (no scripted device:
  leaders are learning agents like the others);
* **G** — :func:`~scarlib.aggregate.lib.broadcast` of the leader's id along the gradient from the leaders: each
  device joins the team (partition) of the leader nearest to it by shortest-path distance.

The program's ``rep`` state lives in the world state (``WorldState.extras``), so it carries over from step to
step (elections are stable while the swarm moves slowly), survives checkpoints and is restarted with the
world on a reset. The observation program (``conf/observation/teams.yaml``) reads the result as sensors
(``leader``, ``team``) and computes, with its own gradient restricted to the device's team, the vector toward
the team's leader. Reward = collision (as flocking) − distance to the own team's leader.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch

from scarlib.aggregate import (
    AggregateEngine,
    Topology,
    argmin_hood,
    knn,
    mid,
    mux,
    nbr,
    nbr_range,
    nbr_vector,
    reify_hood,
    sense,
)
from scarlib.aggregate.engine import KEY_SCHEME, STATE_FORMAT
from scarlib.aggregate.lib import broadcast, distance_to, elect_leaders
from scarlib.envs.task import Task, WorldState

INF = math.inf
#: Leaders a device's S front may hold. The block's guarantee needs every device to hear of at most this many
#: non-dominated leaders; with the default 4 some layouts never settle (a 24-device symmetric 5-NN layout at
#: grain 3.5 alternates between 2 and 8 leaders for hundreds of rounds), with 8 they reach the greedy set.
ELECTION_CAPACITY = 8
#: prefix of the ``WorldState.extras`` entries that hold a structure program's aggregate state
AGG_PREFIX = "agg|"


# -- structure programs (run by the task) ------------------------------------------------------------------
def team_structure(grain: float) -> tuple[torch.Tensor, torch.Tensor]:
    """S then G: ``(leader [B, N] bool, team [B, N] long)``; ``team`` is the id of the device's leader, -1
    where no leader is reachable yet (only transiently: at convergence every device has a leader)."""
    leader = elect_leaders(grain, capacity=ELECTION_CAPACITY)
    team = broadcast(leader, mid() + 1) - 1
    return leader, team


class StructureProgram:
    """An aggregate program the *task* runs each step, its ``rep`` state kept in ``WorldState.extras``.

    The engine's state (``AggregateEngine.state_dict``: flat ``[B*D, ...]`` values per call site) is stored as
    ``extras["agg|<site>|<i>"]`` of shape ``[B, D, ...]`` (plus ``"agg|<site>|present"``), so env resets (which
    merge a fresh spawn's extras per env), checkpoints and batch sizes all work with no state in the task.

    Example::

        prog = StructureProgram(lambda: team_structure(2.0))
        out, extras = prog.run(topology, {}, previous_extras, rounds=2)
    """

    def __init__(self, program: Callable[[], Any]) -> None:
        self.program = program

    def run(
        self, topology: Topology, sensors: dict[str, torch.Tensor], extras: dict[str, torch.Tensor], rounds: int
    ) -> tuple[Any, dict[str, torch.Tensor]]:
        """Run ``rounds`` rounds from the state held in ``extras``; return the output and the new state."""
        b, d = topology.num_envs, topology.n
        device = topology.idx.device
        engine = AggregateEngine(self.program, b, d, device=device)
        state = self._load(extras, b, d)
        if state:
            engine.load_state_dict(
                {
                    "format": STATE_FORMAT,
                    "key_scheme": KEY_SCHEME,
                    "round_count": 0,
                    "num_envs": b,
                    "n": d,
                    "state": state,
                }
            )
        out = engine.step(topology, sensors, rounds=rounds)
        return out, self._dump(engine.state_dict()["state"], b, d, device)

    @staticmethod
    def _load(extras: dict[str, torch.Tensor], b: int, d: int) -> dict[str, Any]:
        state: dict[str, dict[str, Any]] = {}
        for name, value in extras.items():
            if not name.startswith(AGG_PREFIX):
                continue
            site, part = name[len(AGG_PREFIX) :].rsplit("|", 1)
            entry = state.setdefault(site, {"values": {}})
            flat = value.reshape(b * d, *value.shape[2:])
            if part == "present":
                entry["present"] = flat
            else:
                entry["values"][int(part)] = flat
        for entry in state.values():
            entry["values"] = [entry["values"][i] for i in sorted(entry["values"])]
        return state

    @staticmethod
    def _dump(state: dict[str, Any], b: int, d: int, device: torch.device) -> dict[str, torch.Tensor]:
        out = {}
        for site, entry in state.items():
            for i, v in enumerate(entry["values"]):
                out[f"{AGG_PREFIX}{site}|{i}"] = v.view(b, d, *v.shape[1:])
            present = entry.get("present")
            out[f"{AGG_PREFIX}{site}|present"] = (
                torch.ones(b, d, dtype=torch.bool, device=device) if present is None else present.view(b, d)
            )
        return out


# -- observation programs (run by the env, conf/observation/teams.yaml) -------------------------------------
def first_k_vectors() -> torch.Tensor:
    """Vectors to the ``k`` nearest neighbours (``k`` = the ``k_nearest`` sensor), nearest first, zero-padded to
    ``[B, D, 2k]`` (the graph may hold more links than ``k``: its slots are sorted by distance)."""
    k_field = sense("k_nearest")
    k = int(k_field.reshape(-1)[0]) if k_field.numel() else 0
    vec = reify_hood(nbr_vector()).flatten(2)[..., : 2 * k]
    return torch.nn.functional.pad(vec, (0, 2 * k - vec.shape[-1]))


def same_team_range():
    """Edge length within a team, +inf between teams: gradients over this metric stay inside a partition."""
    team = sense("team")
    return mux(nbr(team) == team, nbr_range(), INF)


def vector_to_team_leader() -> torch.Tensor:
    """Toward the own team's leader: the vector to the next device on the shortest route inside the team,
    rescaled to the route's length (the gradient's distance); zeros at the leader and where no route is known.
    ``[B, D, 2]``."""
    g = distance_to(sense("leader"), metric=same_team_range)
    route = nbr(g) + same_team_range()
    ix = argmin_hood(route)
    hop = nbr_vector()[ix]
    length = hop.norm(dim=-1, keepdim=True)
    known = (ix.valid & (route[ix] < INF) & torch.isfinite(g) & (g > 0)).unsqueeze(-1) & (length > 0)
    scale = torch.where(known, g.unsqueeze(-1) / length.clamp_min(1e-12), torch.zeros_like(length))
    return hop * scale


def teams_observation() -> torch.Tensor:
    """k neighbour vectors (2k), the vector toward the own team's leader (2), whether the device leads (1)."""
    return torch.cat(
        [first_k_vectors(), vector_to_team_leader(), sense("leader").to(torch.float32).unsqueeze(-1)], dim=-1
    )


# -- the task --------------------------------------------------------------------------------------------------
class Teams(Task):
    """Leaders elected by S every step, partitions by G; reward = collision − distance to the own leader.

    Example::

        task = make_task("teams", grain=2.0)         # scarlib.make_task: the YAML's values
        state = task.spawn(4, torch.Generator().manual_seed(0))
        task.sensors(state)["leader"].sum(-1)      # number of teams in each env
        task.own_leader(state)                     # [4, 50] id of each device's leader
    """

    supports_churn = False  # the structure program runs on the whole graph (no alive mask yet)
    name = "teams"
    n_actions = 9
    reward_components = ("collision", "distance_to_leader")
    sensors_provided = ("leader", "team", "k_nearest")

    def __init__(
        self,
        grain: float,
        structure_rounds: int,
        spawn_rounds: int,
        collision_weight: float,
        leader_distance_weight: float,
        **kwargs,
    ) -> None:
        self.grain = grain
        self.structure_rounds = structure_rounds
        self.spawn_rounds = spawn_rounds
        self.collision_weight = collision_weight
        self.leader_distance_weight = leader_distance_weight
        super().__init__(**kwargs)
        self.structure = StructureProgram(self._structure_program)

    def _structure_program(self):
        return team_structure(self.grain)

    # -- world rules ----------------------------------------------------------------------------
    def topology(self, state: WorldState) -> Topology:
        """Symmetric k-nearest links (the first k slots are each device's k nearest)."""
        return knn(state.positions, k=self.k, symmetric=True)

    def _update_structure(self, state: WorldState, rounds: int, fresh: bool) -> WorldState:
        """``rounds`` rounds of the structure program on the graph of ``state``'s positions, which then travels
        with the state (``state.topology``)."""
        extras = {} if fresh else state.extras
        topo = self.topology(state)
        (leader, team), agg = self.structure.run(topo, {}, extras, rounds)
        old_leader = None if fresh else state.extras["leader"]
        new_extras = {k: v for k, v in state.extras.items() if not k.startswith(AGG_PREFIX)}
        new_extras.update(agg)
        new_extras["leader"] = leader
        new_extras["team"] = team
        churn = torch.zeros(leader.shape[0], device=leader.device) if fresh else state.extras["churn"]
        if old_leader is not None:
            churn = churn + (leader != old_leader).float().sum(-1) / self.n_agents
        new_extras["churn"] = churn
        state.extras = new_extras
        state.topology = topo
        return state

    def spawn(self, num_envs: int, generator: torch.Generator, device: str | torch.device = "cpu") -> WorldState:
        """Uniform spawn, then ``spawn_rounds`` rounds of the structure program from a fresh state."""
        state = super().spawn(num_envs, generator, device)
        return self._update_structure(state, self.spawn_rounds, fresh=True)

    def move(self, state: WorldState, actions: torch.Tensor, generator: torch.Generator) -> WorldState:
        """Moves, then ``structure_rounds`` rounds of elections and partitions on the new neighbour graph."""
        new = super().move(state, actions, generator)
        return self._update_structure(new, self.structure_rounds, fresh=False)

    def sensors(self, state: WorldState) -> dict[str, torch.Tensor]:
        b, d = state.positions.shape[:2]
        k_nearest = torch.full((b, d), self.k, dtype=torch.long, device=state.positions.device)
        return {"leader": state.extras["leader"], "team": state.extras["team"], "k_nearest": k_nearest}

    def markers(self, state: WorldState) -> torch.Tensor:
        """The elected leaders (drawn apart in recordings and renders)."""
        return state.extras["leader"]

    # -- structure read-outs --------------------------------------------------------------------
    def own_leader(self, state: WorldState) -> torch.Tensor:
        """Id of each device's leader ``[B, N]``; a device whose leader is not known yet counts as its own."""
        team = state.extras["team"]
        own = torch.arange(team.shape[1], device=team.device).expand_as(team)
        return torch.where(team >= 0, team, own)

    def leader_distance(self, state: WorldState) -> torch.Tensor:
        """Euclidean distance of each device to its own team's leader ``[B, N]`` (0 for leaders)."""
        pos = state.positions
        lead = self.own_leader(state)
        lead_pos = pos.gather(1, lead.unsqueeze(-1).expand(-1, -1, 2))
        return (pos - lead_pos).norm(dim=-1)

    def team_sizes(self, state: WorldState) -> torch.Tensor:
        """Members of each device's team counted at its leader's index ``[B, N]`` (0 at non-leaders)."""
        lead = self.own_leader(state)
        sizes = torch.zeros(lead.shape, device=lead.device)
        return sizes.scatter_add_(1, lead, torch.ones_like(sizes))

    # -- rewards, baseline, metrics -------------------------------------------------------------
    def rewards(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        d_min = topo.dist[:, : self.n_agents, 0]
        return {
            "collision": self.collision_weight * self.collision(d_min),
            "distance_to_leader": -self.leader_distance_weight * self.leader_distance(state),
        }

    def heuristic_actions(self, observation: torch.Tensor) -> torch.Tensor:
        """Scripted team member: step away from a neighbour closer than δ; else, unless leading, toward the
        observed vector to the own leader while it is longer than 1.5 δ; else stay.

        Reads the observation of ``conf/observation/teams.yaml``: the nearest neighbour's vector (first two
        numbers), the vector toward the team's leader (numbers 2k, 2k+1) and the leader flag (the last). The
        thresholds were the best of a small grid (stop at 1, 1.25, 1.5, 2 δ; avoid below 0.5, 0.75, 1 δ) on the
        episode reward at N=50, g=2.
        """
        nearest = observation[..., :2]
        to_leader = observation[..., 2 * self.k : 2 * self.k + 2]
        is_leader = observation[..., -1] > 0.5
        far = (to_leader.norm(dim=-1) > 1.5 * self.delta) & ~is_leader
        wanted = torch.where(far.unsqueeze(-1), to_leader, torch.zeros_like(to_leader))
        d_near = nearest.norm(dim=-1)
        crowded = (d_near < self.delta) & (d_near > 0)
        wanted = torch.where(crowded.unsqueeze(-1), -nearest, wanted)
        return self.move_toward(wanted)

    def main_metric(self) -> str:
        """``leader_distance_mean``: how close the agents are to their own team's leader."""
        return "leader_distance_mean"

    def metric_directions(self) -> dict[str, int]:
        return {
            **super().metric_directions(),
            "n_teams": 0,
            "leader_distance_mean": -1,
            "team_size_std": 0,
            "leader_churn": -1,
        }

    def metrics(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        """Adds: ``n_teams`` (leaders per env), ``leader_distance_mean`` (mean distance to the own leader),
        ``team_size_std`` (std over the teams of their member counts), ``leader_churn`` (leader flags flipped
        since the spawn, per device: the episode's churn at its last step)."""
        out = super().metrics(state, topo)
        leader = state.extras["leader"]
        sizes = self.team_sizes(state)
        n_teams = leader.sum(-1).float()
        counted = sizes > 0  # devices some team is counted at (the leaders, plus unknown-leader devices)
        m = counted.sum(-1).clamp_min(1)
        mean = (sizes * counted).sum(-1) / m
        var = (((sizes - mean.unsqueeze(-1)) ** 2) * counted).sum(-1) / m
        out["n_teams"] = n_teams
        out["leader_distance_mean"] = self.leader_distance(state).mean(-1)
        out["team_size_std"] = var.sqrt()
        out["leader_churn"] = state.extras["churn"]
        return out
