"""Coverage: a swarm spreads out around a base station while staying connected to it; C counts the network.

Devices talk over a radius graph (``comm_range`` r). A static base station (a scripted device, index ``N``, at
the origin) is the root. Every env step, after the agents move, the task runs a structure program over that
graph (its ``rep`` state carried in ``WorldState.extras``, as for ``task=teams``):

* **G** — :func:`hops_to` the base: a BFS tree rooted at the base (hop counts, bounded by ``max_hops``, so a
  part that is cut off from the base learns it within ``max_hops`` rounds);
* **C** — :func:`~scarlib.aggregate.lib.collect` of 1 down that tree: the number of devices connected to the
  base, exact at the base;
* **G** — :func:`spread_from` the base along the tree: every connected device reads that count, a cut-off
  device reads 0.

The observation (``conf/observation/coverage.yaml``) is the k nearest in-range neighbours' vectors plus the
connected fraction of the swarm read by C (0 where the device is cut off). Reward per agent: ``spread`` =
min(d₁, r) − r (d₁: distance to the nearest device in range, the base included; 0 when none is in range) and
``connectivity`` = c/N − 1, where c is the number of agents connected to the base when the agent is one of them,
else 0 (a cut-off agent gets −1; the connected ones pay for the fraction that is cut off).
"""

from __future__ import annotations

import math

import torch

from scarlib.aggregate import (
    Topology,
    argmin_hood,
    knn,
    min_hood,
    mux,
    nbr,
    nbr_vector,
    radius,
    reify_hood,
    sense,
    share,
)
from scarlib.aggregate.lib import collect
from scarlib.envs.task import Task, WorldState
from scarlib.tasks.teams import AGG_PREFIX, StructureProgram

INF = math.inf


def hops_to(source: torch.Tensor, max_hops: float) -> torch.Tensor:
    """G, bounded: hops to the nearest ``source`` (+inf beyond ``max_hops`` and where none is reachable).

    Written with ``share`` (the neighbours' results of the previous round), so it advances one hop per round.
    Self-stabilising: a value no source supports grows by at least one each round, so it is gone (+inf) within
    ``max_hops`` rounds.
    """

    def step(nd) -> torch.Tensor:
        via = min_hood(nd) + 1.0
        return mux(source, 0.0, mux(via <= max_hops, via, INF))

    return share(INF, step)


def spread_from(source: torch.Tensor, value: torch.Tensor, potential: torch.Tensor) -> torch.Tensor:
    """G: ``value`` of the source, passed down the ``potential`` (each device copies its neighbour of smallest
    potential, one hop per round); 0 where the potential is +inf (no source reachable)."""
    parent = argmin_hood(nbr(potential))

    def step(nv) -> torch.Tensor:
        return mux(source, value, mux(torch.isfinite(potential), nv[parent], 0.0))

    return share(0.0, step)


def connected_count(max_hops: float) -> torch.Tensor:
    """G, C, G: the number of agents connected to the base (the ``base`` sensor), read by every device connected
    to it, 0 elsewhere ``[B, D]``."""
    base = sense("base")
    tree = hops_to(base, max_hops)
    count = collect(tree, 1.0, "sum") - 1.0  # the base counts itself: agents only
    return spread_from(base, count, tree)


def coverage_observation() -> torch.Tensor:
    """The k nearest in-range neighbours' vectors (2k, zero-padded) and the connected fraction read by C (1)."""
    k_field = sense("k_nearest")
    k = int(k_field.reshape(-1)[0]) if k_field.numel() else 0
    vec = reify_hood(nbr_vector()).flatten(2)[..., : 2 * k]
    vec = torch.nn.functional.pad(vec, (0, 2 * k - vec.shape[-1]))
    fraction = sense("connected_count") / sense("swarm_size")
    return torch.cat([vec, fraction.to(vec.dtype).unsqueeze(-1)], dim=-1)


class Coverage(Task):
    """Spread out to the communication range around a static base without losing the link to it.

    Example::

        task = make_task("coverage", comm_range=0.6)   # scarlib.make_task: the YAML's values
        state = task.spawn(2, torch.Generator().manual_seed(0))
        state.extras["connected_count"]        # [2, 51]: 50.0 on every device while all are linked to the base
    """

    supports_churn = False  # the structure program runs on the whole graph (no alive mask yet)
    name = "coverage"
    n_actions = 9
    reward_components = ("spread", "connectivity")
    sensors_provided = ("base", "connected_count", "swarm_size", "k_nearest")

    def __init__(
        self,
        comm_range: float,
        max_hops: int,
        structure_rounds: int,
        spawn_rounds: int,
        spread_weight: float,
        connectivity_weight: float,
        **kwargs,
    ) -> None:
        kwargs.setdefault("spawn_half_side", 1.0)
        self.comm_range = comm_range
        self.max_hops = max_hops
        self.structure_rounds = structure_rounds
        self.spawn_rounds = spawn_rounds
        self.spread_weight = spread_weight
        self.connectivity_weight = connectivity_weight
        super().__init__(**kwargs)
        self.structure = StructureProgram(self._structure_program)

    def _structure_program(self) -> torch.Tensor:
        return connected_count(self.max_hops)

    # -- world rules ----------------------------------------------------------------------------
    @property
    def n_devices(self) -> int:
        return self.n_agents + 1  # the base station, last

    def topology(self, state: WorldState) -> Topology:
        """The communication graph: every other device within ``comm_range`` (symmetric), nearest first."""
        return radius(state.positions, self.comm_range)

    def _update_structure(self, state: WorldState, rounds: int, fresh: bool) -> WorldState:
        """``rounds`` rounds of G, C, G on the graph of ``state``'s positions, which then travels with the state
        (``state.topology``)."""
        extras = {} if fresh else state.extras
        topo = self.topology(state)
        count, agg = self.structure.run(topo, self._base_sensor(state), extras, rounds)
        new_extras = {k: v for k, v in state.extras.items() if not k.startswith(AGG_PREFIX)}
        new_extras.update(agg)
        new_extras["connected_count"] = count.to(torch.float32)
        state.extras = new_extras
        state.topology = topo
        return state

    def spawn(self, num_envs: int, generator: torch.Generator, device: str | torch.device = "cpu") -> WorldState:
        """Agents uniform in a compact square (half side ``spawn_half_side`` at 50 agents, growing with √N) around
        the base at the origin, then ``spawn_rounds`` rounds of the structure program from a fresh state."""
        state = super().spawn(num_envs, generator, device)
        state.positions[:, self.n_agents] = 0.0
        return self._update_structure(state, self.spawn_rounds, fresh=True)

    def move(self, state: WorldState, actions: torch.Tensor, generator: torch.Generator) -> WorldState:
        """Agents move (the base stays), then ``structure_rounds`` rounds of G, C, G on the new graph."""
        new = super().move(state, actions, generator)
        return self._update_structure(new, self.structure_rounds, fresh=False)

    def _base_sensor(self, state: WorldState) -> dict[str, torch.Tensor]:
        b, d = state.positions.shape[:2]
        base = torch.zeros(b, d, dtype=torch.bool, device=state.positions.device)
        base[:, self.n_agents] = True
        return {"base": base}

    def sensors(self, state: WorldState) -> dict[str, torch.Tensor]:
        b, d = state.positions.shape[:2]
        dev = state.positions.device
        return {
            **self._base_sensor(state),
            "connected_count": state.extras["connected_count"],
            "swarm_size": torch.full((b, d), float(self.n_agents), device=dev),
            "k_nearest": torch.full((b, d), self.k, dtype=torch.long, device=dev),
        }

    # -- ground truth (the simulator's view, not the agents') ------------------------------------
    def components(self, topo: Topology) -> torch.Tensor:
        """Connected-component label of each device ``[B, D]`` (the smallest index in it), by min-label
        propagation with pointer jumping over the communication graph."""
        b, n = topo.idx.shape[:2]
        label = torch.arange(n, device=topo.idx.device).expand(b, n).clone()
        if topo.k == 0:
            return label
        while True:
            nb = label.gather(1, topo.idx.reshape(b, -1)).view(topo.idx.shape)
            nb = torch.where(topo.mask, nb, torch.full_like(nb, n))
            new = torch.minimum(label, nb.amin(-1))
            new = new.gather(1, new)
            if torch.equal(new, label):
                return label
            label = new

    def connected_to_base(self, topo: Topology) -> torch.Tensor:
        """Whether each agent has a path to the base ``[B, N]`` (ground truth)."""
        label = self.components(topo)
        return label[:, : self.n_agents] == label[:, self.n_agents : self.n_agents + 1]

    # -- rewards, baseline, metrics -------------------------------------------------------------
    def nearest_in_range(self, topo: Topology) -> torch.Tensor:
        """Distance to the nearest device within range ``[B, N]`` (the base included); ``comm_range`` where none
        is."""
        b = topo.idx.shape[0]
        if topo.k == 0:
            return torch.full((b, self.n_agents), self.comm_range, device=topo.idx.device)
        d = topo.dist[:, : self.n_agents, 0]
        has = topo.mask[:, : self.n_agents, 0]
        return torch.where(has, d.clamp(max=self.comm_range), torch.full_like(d, self.comm_range))

    def rewards(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        linked = self.connected_to_base(topo)
        count = linked.sum(-1, keepdim=True).float()
        c = torch.where(linked, count, torch.zeros_like(count))
        return {
            "spread": self.spread_weight * (self.nearest_in_range(topo) - self.comm_range),
            "connectivity": self.connectivity_weight * (c / self.n_agents - 1),
        }

    def heuristic_actions(self, observation: torch.Tensor) -> torch.Tensor:
        """Scripted disperser: step away from the nearest neighbour while it is closer than 0.8 r, else stay; a
        device that C says is cut off from the base (connected fraction 0) steps toward its in-range
        neighbours' centroid instead.

        Reads the observation of ``conf/observation/coverage.yaml``: the k neighbour vectors (first 2k numbers,
        zero-padded) and the connected fraction (the last number).
        """
        vec = observation[..., : 2 * self.k].unflatten(-1, (self.k, 2))
        dist = vec.norm(dim=-1)
        valid = dist > 0
        centroid = vec.sum(-2) / valid.sum(-1, keepdim=True).clamp_min(1)
        nearest = vec[..., 0, :]
        close = valid[..., 0] & (dist[..., 0] < 0.8 * self.comm_range)
        wanted = torch.where(close.unsqueeze(-1), -nearest, torch.zeros_like(nearest))
        cut_off = observation[..., -1] <= 0
        wanted = torch.where(cut_off.unsqueeze(-1), centroid, wanted)
        return self.move_toward(wanted)

    def metric_directions(self) -> dict[str, int]:
        return {**super().metric_directions(), "connected_fraction": 1, "n_components": -1, "covered_area": 1}

    def covered_area(self, positions: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """Area ``[B]`` of the union of the discs of radius r/2 around the ``keep`` agents (their sensing
        footprint), on a grid of cell side r/8 (a cell counts when its centre lies in a disc)."""
        b, n, _ = positions.shape
        h = self.comm_range / 8
        rad = self.comm_range / 2
        reach = int(math.ceil(rad / h)) + 1
        off = torch.arange(-reach, reach + 1, device=positions.device)
        grid = torch.stack(torch.meshgrid(off, off, indexing="ij"), -1).reshape(-1, 2)  # [O, 2]
        base = torch.floor(positions / h).long()  # [B, N, 2]
        cells = base.unsqueeze(2) + grid  # [B, N, O, 2]
        centres = (cells.to(positions.dtype) + 0.5) * h
        inside = ((centres - positions.unsqueeze(2)).norm(dim=-1) <= rad) & keep.unsqueeze(-1)
        shift = 1 << 20
        env = torch.arange(b, device=positions.device).view(b, 1, 1).expand_as(inside)
        ids = (env * (1 << 21) + cells[..., 0] + shift) * (1 << 21) + cells[..., 1] + shift
        uniq = torch.unique(ids[inside])
        counts = torch.bincount(uniq // (1 << 42), minlength=b).to(positions.dtype)
        return counts * h * h

    def metrics(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        """The core distance metrics over the k nearest agents (whatever the range), plus ``connected_fraction``
        (agents with a path to the base), ``n_components`` (of the agents' and base's graph) and
        ``covered_area`` (union of r/2 discs of the agents connected to the base)."""
        agents = state.positions[:, : self.n_agents]
        out = super().metrics(WorldState(agents, state.step), knn(agents, k=self.k))
        label = self.components(topo)
        b, n = label.shape
        sizes = torch.zeros(b, n, device=label.device).scatter_add_(1, label, torch.ones(b, n, device=label.device))
        linked = label[:, : self.n_agents] == label[:, self.n_agents : self.n_agents + 1]
        out["connected_fraction"] = linked.float().mean(-1)
        out["n_components"] = (sizes > 0).sum(-1).float()
        out["covered_area"] = self.covered_area(agents, linked)
        return out
