"""The task interface: world rules, rewards and metrics of a batched swarm, as pure tensor functions.

A task never loops over agents or environments: every method works on ``[B, N, ...]`` tensors. The
observation is not part of the task: it is an aggregate program (see :mod:`scarlib.envs.observation`)
that reads the task's sensors over the neighbour graph.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from scarlib.aggregate import Topology, knn

#: Unit move vectors: N, S, E, W, NE, NW, SE, SW (each axis moves by ``step_size``), then "stay".
MOVES = torch.tensor(
    [[0, 1], [0, -1], [1, 0], [-1, 0], [1, 1], [-1, 1], [1, -1], [-1, -1], [0, 0]], dtype=torch.float32
)


@dataclass
class WorldState:
    """Everything that changes in a batch of worlds: device positions and per-env step counters.

    ``positions`` holds all devices ``[B, D, 2]`` (learning agents first, then scripted devices such as a
    leader); ``extras`` holds task-specific tensors with a leading ``B`` dimension. ``topology`` is the neighbour
    graph of ``positions`` where the task built it with them (a task whose world rules run on the graph, in
    :meth:`Task.spawn` / :meth:`Task.move`), so the env reuses it instead of building it again; ``None``: not
    built. Assigning ``positions`` clears it; code that writes ``positions`` in place sets it to ``None``.

    Example::

        state = WorldState(torch.rand(2, 50, 2), torch.zeros(2, dtype=torch.long))
        state.topology                       # None: Task.topology(state) builds the graph from the positions
    """

    positions: torch.Tensor
    step: torch.Tensor
    extras: dict[str, torch.Tensor] = field(default_factory=dict)
    topology: Topology | None = field(default=None, repr=False, compare=False)

    def __setattr__(self, name: str, value: object) -> None:
        if name == "positions":  # new positions: a graph built for the old ones no longer belongs to the state
            object.__setattr__(self, "topology", None)
        object.__setattr__(self, name, value)


#: The metrics every task reports (the original's exporter, :meth:`Task.metrics`) and their better direction.
COMMON_METRICS = {"nn_dist_mean": 0, "nn_dist_min": 0, "min_pair_distance": 0, "collision_fraction": -1}


class Task:
    """Base class of a swarm task. Subclasses set ``name``, ``n_actions`` and the reward terms.

    Example::

        task = make_task("flocking", n_agents=50)   # conf/task/flocking.yaml's values; or make_env("flocking")
        state = task.spawn(4, torch.Generator().manual_seed(0))
        topo = task.topology(state)            # 5-NN graph of every env
    """

    name: str = "task"
    n_actions: int = 8
    reward_components: tuple[str, ...] = ()
    #: Sensors the task offers to observation programs (besides positions).
    sensors_provided: tuple[str, ...] = ()
    #: Link i and j when either is among the other's k nearest (the k nearest stay the first k slots).
    symmetric_links: bool = False

    def __init__(
        self,
        n_agents: int,
        k: int,
        delta: float,
        step_size: float,
        spawn_half_side: float,
        spawn_reference_n: int,
        episode_length: int,
        collision_floor: float,
        contact_penalty: float = 0.0,
        name: str | None = None,
    ) -> None:
        if name is not None and name != self.name:
            raise ValueError(f"task.name={name!r} does not match the task class {type(self).__name__} ({self.name!r})")
        self.n_agents = n_agents
        self.k = k
        self.delta = delta
        self.step_size = step_size
        self.spawn_half_side = spawn_half_side
        self.spawn_reference_n = spawn_reference_n
        self.episode_length = episode_length
        self.collision_floor = collision_floor
        self.contact_penalty = contact_penalty
        self.validate()

    # -- configuration checks -------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the key and the allowed values for an impossible setting."""
        checks = [
            ("n_agents", self.n_agents > self.k, f"must be > k={self.k} (got {self.n_agents})"),
        ]
        for key, ok, msg in checks:
            if not ok:
                raise ValueError(f"task.{key} {msg}")

    # -- world rules ----------------------------------------------------------------------------
    @property
    def n_devices(self) -> int:
        """Devices in the aggregate network: the learning agents plus any scripted device."""
        return self.n_agents

    @property
    def spawn_extent(self) -> float:
        """Half side of the spawn square; grows with sqrt(N) to keep the density of the reference N."""
        return self.spawn_half_side * math.sqrt(self.n_agents / self.spawn_reference_n)

    def spawn(self, num_envs: int, generator: torch.Generator, device: str | torch.device = "cpu") -> WorldState:
        """Fresh worlds: devices uniform in the spawn square."""
        s = self.spawn_extent
        pos = (torch.rand(num_envs, self.n_devices, 2, generator=generator) * 2 - 1) * s
        return WorldState(pos.to(device), torch.zeros(num_envs, dtype=torch.long, device=device))

    def move(self, state: WorldState, actions: torch.Tensor, generator: torch.Generator) -> WorldState:
        """Apply each agent's discrete move (``actions``: long ``[B, N]``); no bounds."""
        delta = MOVES.to(actions.device)[actions] * self.step_size
        pos = state.positions.clone()
        pos[:, : self.n_agents] += delta
        return WorldState(pos, state.step + 1, dict(state.extras))

    def topology(self, state: WorldState) -> Topology:
        """The neighbour graph of ``state.positions``, built from them on every call (never a cached one).

        Directed k-nearest by default; with ``symmetric_links`` its closure under reversal (more slots, but
        the first ``k`` slots of every device are still its ``k`` nearest: neighbours are sorted by distance).
        """
        return knn(state.positions, k=self.k, symmetric=self.symmetric_links)

    def sensors(self, state: WorldState) -> dict[str, torch.Tensor]:
        """Sensor fields ``[B, D, ...]`` for the observation program."""
        return {}

    def evaluation_overrides(self) -> dict[str, object]:
        """Config changes that turn the training world into the evaluation world (none by default)."""
        return {}

    # -- scripted baseline ----------------------------------------------------------------------
    def heuristic_actions(self, observation: torch.Tensor) -> torch.Tensor | None:
        """No scripted heuristic for this task.

        Subclasses return long action indices ``[B, N]`` computed from the observation ``[B, N, obs_dim]``
        the env gives the policy (the task's default observation layout), vectorized over agents and
        envs; the first line of the override's docstring describes the heuristic (``scarlib-eval`` shows it).
        """
        return None

    def stay_action(self) -> int | None:
        """The action that does not move (its move vector is (0, 0)), or None when the task has none (flocking).

        The stand-still baseline of ``scarlib-eval`` takes it; a task without one gets standing still emulated.
        """
        zero = (MOVES[: self.n_actions].abs().sum(-1) == 0).nonzero().flatten()
        return int(zero[0]) if len(zero) else None

    def move_toward(self, direction: torch.Tensor, stay_when_zero: bool = True) -> torch.Tensor:
        """The action among this task's moves whose direction best matches ``direction`` ``[..., 2]``.

        Best match = largest cosine; a zero ``direction`` gives the stay move when the task has one (and
        ``stay_when_zero``), else the first move. Ties go to the lowest action index.
        """
        moves = MOVES[: self.n_actions].to(direction.device, direction.dtype)
        norms = moves.norm(dim=-1)
        unit = moves / norms.clamp_min(1e-12).unsqueeze(-1)
        score = direction @ unit.T  # [..., A]; the stay move scores 0
        best = score.argmax(-1)
        stay = self.stay_action()
        if stay_when_zero and stay is not None:
            best = torch.where((direction == 0).all(-1), stay, best)
        return best

    # -- rewards and metrics --------------------------------------------------------------------
    def collision(self, d_min: torch.Tensor) -> torch.Tensor:
        """2·ln(d_min/δ) when closer than δ, else 0; floored so it never reaches -inf. With ``contact_penalty``
        > 0, that much less while closer than δ/2: the event ``collision_fraction`` counts, so the collisions the
        bar measures carry a fixed price cohesion cannot buy back (the log term is only -1.39 at δ/2)."""
        ratio = (d_min / self.delta).clamp_min(1e-12)
        term = torch.where(d_min < self.delta, 2 * torch.log(ratio), 0.0).clamp_min(self.collision_floor)
        if self.contact_penalty:
            term = term - self.contact_penalty * (d_min < self.delta / 2).to(term.dtype)
        return term

    def cohesion(self, d_max: torch.Tensor) -> torch.Tensor:
        """-(d_max - δ) when the farthest of the k neighbours is beyond δ, else 0."""
        return torch.where(d_max > self.delta, -(d_max - self.delta), 0.0)

    def rewards(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        """Per-agent reward components ``[B, N]``; the reward is their sum."""
        raise NotImplementedError

    def metric_directions(self) -> dict[str, int]:
        """Every metric :meth:`metrics` reports, in order, and which way is better: +1 higher, -1 lower, 0 neither
        (a shape measure). The one place a metric is named; evaluation, reports and plots read it from here
        (through ``eval.json``). A task adding metrics extends the dict of its base."""
        return dict(COMMON_METRICS)

    def metric_names(self) -> tuple[str, ...]:
        return tuple(self.metric_directions())

    def markers(self, state: WorldState) -> torch.Tensor | None:
        """Devices to draw apart in recordings and renders, ``[B, D]`` bool (e.g. leaders), or None."""
        return None

    def metrics(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        """Per-env distance metrics ``[B]`` as the original's exporter defines them."""
        dist = topo.dist[:, : self.n_agents, : self.k]  # the k nearest, whatever extra links the graph has
        mask = topo.mask[:, : self.n_agents, : self.k]
        d_i = (dist * mask).sum(-1) / mask.sum(-1).clamp_min(1)
        nearest = dist[..., 0]
        return {
            "nn_dist_mean": d_i.mean(-1),
            "nn_dist_min": d_i.min(-1).values,
            "min_pair_distance": nearest.min(-1).values,
            "collision_fraction": (nearest < self.delta / 2).float().mean(-1),
        }
