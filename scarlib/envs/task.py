"""The task interface: world rules, rewards and metrics of a batched swarm, as pure tensor functions.

A task never loops over agents or environments: every method works on ``[B, N, ...]`` tensors. The
observation is not part of the task: it is an aggregate program (see :mod:`scarlib.envs.observation`)
that reads the task's sensors over the neighbour graph.
"""

from __future__ import annotations

import dataclasses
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
    leader); ``extras`` holds task-specific tensors with a leading ``B`` dimension. ``alive`` (bool ``[B, N]``,
    the learning agents; scripted devices never die) is the open population's mask: ``None`` in a closed
    population (everyone alive, and nothing pays for the mask). ``topology`` is the neighbour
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
    alive: torch.Tensor | None = None
    topology: Topology | None = field(default=None, repr=False, compare=False)

    def __setattr__(self, name: str, value: object) -> None:
        if name == "positions":  # new positions: a graph built for the old ones no longer belongs to the state
            object.__setattr__(self, "topology", None)
        object.__setattr__(self, name, value)


#: The metrics every task reports (the original's exporter, :meth:`Task.metrics`) and their better direction.
COMMON_METRICS = {"nn_dist_mean": 0, "nn_dist_min": 0, "min_pair_distance": 0, "collision_fraction": -1}
#: Added to the common metrics where the population is open (:attr:`Task.open_population`): share of agents alive.
ALIVE_METRIC = {"alive_fraction": 0}


@dataclass(frozen=True)
class Churn:
    """How agents fail and join within an episode (the ``task.*`` churn keys); all zero: a closed population.

    ``n_agents`` is the maximum population: every agent is a preallocated slot, a dead one is ``alive=False``.
    At step ``fail_at_step`` ``round(fail_fraction x alive)`` of the alive agents of each world die (uniformly
    chosen); every step each alive agent dies with probability ``fail_rate`` and each dead slot comes back with
    probability ``join_rate``; at ``join_at_step`` ``join_count`` dead slots come back. A returning agent appears
    within ``δ`` (per axis) of a random alive agent. Failures never take the last alive agent of a world.
    ``initial_alive_fraction`` < 1 starts ``N - round(fraction x N)`` slots dead.

    Example::

        Churn(fail_at_step=50, fail_fraction=0.2).enabled     # True
    """

    initial_alive_fraction: float = 1.0
    fail_at_step: int | None = None
    fail_fraction: float = 0.0
    fail_rate: float = 0.0
    join_rate: float = 0.0
    join_at_step: int | None = None
    join_count: int = 0

    @property
    def enabled(self) -> bool:
        """Whether any agent can ever be dead (else the world runs the closed-population path)."""
        return (
            self.initial_alive_fraction < 1.0
            or (self.fail_at_step is not None and self.fail_fraction > 0)
            or self.fail_rate > 0
            or self.join_rate > 0
            or (self.join_at_step is not None and self.join_count > 0)
        )


class Task:
    """Base class of a swarm task. Subclasses set ``name``, ``n_actions`` and the reward terms.

    Example::

        task = make_task("flocking", n_agents=50)   # conf/task/flocking.yaml's values; or make_env("flocking")
        state = task.spawn(4, torch.Generator().manual_seed(0))
        topo = task.topology(state)            # 5-NN graph of every env
    """

    name: str = "task"
    n_actions: int = 8
    #: Whether the task's world rules honour an open population (churn); a task whose rules run their own
    #: aggregate structure on the graph (teams, coverage) refuses churn keys until they do.
    supports_churn: bool = True
    reward_components: tuple[str, ...] = ()
    #: Sensors the task offers to observation programs (besides positions).
    sensors_provided: tuple[str, ...] = ()
    #: What the task knows of each agent that the agent does not sense (:meth:`privileged`): training may learn
    #: to predict it (``model.predict``, centralised training), no policy reads it.
    privileged_provided: tuple[str, ...] = ()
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
        contact_penalty: float,
        initial_alive_fraction: float,
        fail_at_step: int | None,
        fail_fraction: float,
        fail_rate: float,
        join_rate: float,
        join_at_step: int | None,
        join_count: int,
        name: str | None = None,
    ) -> None:  # every value comes from conf/task_common.yaml (make_task, the CLI): none is written here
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
        self.churn = Churn(
            initial_alive_fraction, fail_at_step, fail_fraction, fail_rate, join_rate, join_at_step, join_count
        )
        for key in dataclasses.asdict(self.churn):  # every config key is an attribute of the task, as the others
            setattr(self, key, getattr(self.churn, key))
        self.validate()

    # -- configuration checks -------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ``ValueError`` naming the key and the allowed values for an impossible setting."""
        checks = [
            ("n_agents", self.n_agents > self.k, f"must be > k={self.k} (got {self.n_agents})"),
        ]
        c = self.churn
        checks += [
            (
                "fail_fraction",
                c.fail_at_step is None or c.fail_fraction > 0,
                f"must be in (0, 1) when task.fail_at_step is set (got {c.fail_fraction})",
            ),
            (
                "fail_at_step",
                c.fail_at_step is not None or c.fail_fraction == 0,
                f"must be a step >= 1 when task.fail_fraction > 0 (got null; fail_fraction={c.fail_fraction})",
            ),
            (
                "join_count",
                c.join_at_step is None or c.join_count > 0,
                f"must be >= 1 when task.join_at_step is set (got {c.join_count})",
            ),
            (
                "join_at_step",
                c.join_at_step is not None or c.join_count == 0,
                f"must be a step >= 1 when task.join_count > 0 (got null; join_count={c.join_count})",
            ),
        ]
        if not self.supports_churn and c.enabled:
            checks.append(
                (
                    "fail_rate",
                    False,
                    f"and the other churn keys: task '{self.name}' runs a closed "
                    "population only; allowed: initial_alive_fraction=1, fail_at_step=null, fail_rate=0, "
                    "join_rate=0, join_at_step=null",
                )
            )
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

    @property
    def open_population(self) -> bool:
        """Whether agents can die and join in this task's worlds (any churn key set): ``WorldState.alive`` is then
        a tensor, and metrics report ``alive_fraction``."""
        return self.churn.enabled

    def spawn(self, num_envs: int, generator: torch.Generator, device: str | torch.device = "cpu") -> WorldState:
        """Fresh worlds: devices uniform in the spawn square; with churn, ``initial_alive_fraction`` of the slots
        alive (uniformly chosen)."""
        s = self.spawn_extent
        pos = (torch.rand(num_envs, self.n_devices, 2, generator=generator) * 2 - 1) * s
        state = WorldState(pos.to(device), torch.zeros(num_envs, dtype=torch.long, device=device))
        if self.open_population:
            alive = torch.ones(num_envs, self.n_agents, dtype=torch.bool, device=device)
            if self.churn.initial_alive_fraction < 1.0:
                dead = self.n_agents - max(1, round(self.churn.initial_alive_fraction * self.n_agents))
                alive &= ~_pick(alive, torch.full((num_envs,), dead, device=device), generator)
            state.alive = alive
        return state

    def move(self, state: WorldState, actions: torch.Tensor, generator: torch.Generator) -> WorldState:
        """Apply each agent's discrete move (``actions``: long ``[B, N]``); no bounds. Dead agents stay put."""
        delta = MOVES.to(actions.device)[actions] * self.step_size
        if state.alive is not None:
            delta = torch.where(state.alive[..., None], delta, 0.0)
        pos = state.positions.clone()
        pos[:, : self.n_agents] += delta
        return WorldState(pos, state.step + 1, dict(state.extras), alive=state.alive)

    def apply_churn(self, state: WorldState, generator: torch.Generator) -> WorldState:
        """Deaths and arrivals of this step (after :meth:`move`, at the step it reached), drawn from ``generator``.

        Order: the scheduled failure (``fail_at_step``), the per-step failures (``fail_rate``), then the arrivals
        (``join_rate``, ``join_at_step``) among the slots dead before this step. Every draw is made every step
        whatever the state (reproducible); a world never loses its last alive agent. A closed population is
        returned as it is.

        Example::

            task = make_task("flocking", fail_at_step=1, fail_fraction=0.5)
            state = task.move(task.spawn(2, gen), torch.zeros(2, 50, dtype=torch.long), gen)
            task.apply_churn(state, gen).alive.sum(-1)       # tensor([25, 25])
        """
        if state.alive is None:
            return state
        c, alive = self.churn, state.alive
        was_dead = ~alive
        if c.fail_at_step is not None and c.fail_fraction > 0:
            count = (alive.sum(-1) * c.fail_fraction).round().long()
            count = torch.where(state.step == c.fail_at_step, count, 0)
            alive = alive & ~_pick(alive, count, generator, keep_one=True)
        if c.fail_rate > 0:
            u = torch.rand(alive.shape, generator=generator).to(alive.device)
            alive = alive & ~_spare_one(alive, alive & (u < c.fail_rate), u)
        join = torch.zeros_like(alive)
        if c.join_rate > 0:
            join |= was_dead & (torch.rand(alive.shape, generator=generator).to(alive.device) < c.join_rate)
        if c.join_at_step is not None and c.join_count > 0:
            count = torch.where(state.step == c.join_at_step, c.join_count, 0)
            join |= _pick(was_dead & ~join, count, generator)
        positions = state.positions
        if c.join_rate > 0 or c.join_at_step is not None:
            positions = self._respawn(positions, alive, join, generator)
        return WorldState(positions, state.step, state.extras, alive=alive | join)

    def _respawn(
        self, positions: torch.Tensor, alive: torch.Tensor, join: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """``positions`` with the ``join`` agents moved next to a random alive agent (within δ per axis)."""
        b, n = alive.shape
        weight = alive.float() + 1e-12  # a world with no alive agent picks any slot
        host = torch.multinomial(weight.cpu(), n, replacement=True, generator=generator).to(alive.device)  # [B, N]
        offset = (torch.rand(b, n, 2, generator=generator).to(positions.device) * 2 - 1) * self.delta
        agents = positions[:, :n]
        near = agents.gather(1, host[..., None].expand(b, n, 2)) + offset
        pos = positions.clone()
        pos[:, :n] = torch.where(join[..., None], near, agents)
        return pos

    def device_alive(self, state: WorldState) -> torch.Tensor | None:
        """Alive mask of every device ``[B, D]`` (scripted devices always alive), or None in a closed population.

        Example::

            task = make_task("leader", fail_rate=0.1)
            task.device_alive(task.spawn(2, gen)).shape     # torch.Size([2, 51]): 50 followers + the leader
        """
        if state.alive is None:
            return None
        b, d = state.positions.shape[:2]
        if d == self.n_agents:
            return state.alive
        rest = torch.ones(b, d - self.n_agents, dtype=torch.bool, device=state.alive.device)
        return torch.cat([state.alive, rest], dim=1)

    def topology(self, state: WorldState) -> Topology:
        """The neighbour graph of ``state.positions``, built from them on every call (never a cached one).

        Directed k-nearest by default; with ``symmetric_links`` its closure under reversal (more slots, but
        the first ``k`` slots of every device are still its ``k`` nearest: neighbours are sorted by distance).
        Dead devices (an open population) are no one's neighbours and have none.
        """
        return knn(state.positions, k=self.k, symmetric=self.symmetric_links, alive=self.device_alive(state))

    def sensors(self, state: WorldState) -> dict[str, torch.Tensor]:
        """Sensor fields ``[B, D, ...]`` for the observation program."""
        return {}

    def privileged(self, state: WorldState) -> dict[str, torch.Tensor]:
        """:attr:`privileged_provided`'s fields ``[B, N, D]`` of ``state`` (the env writes each under
        ``("agents", "privileged", name)``); none by default."""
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
        (through ``eval.json``). A task adding metrics extends the dict of its base. ``alive_fraction`` only where
        the population is open (a closed one keeps the columns it always had)."""
        return {**COMMON_METRICS, **(ALIVE_METRIC if self.open_population else {})}

    def main_metric(self) -> str:
        """The metric that says whether the task is done well, the one a resilience evaluation follows back to
        its level before a perturbation (``nn_dist_mean``: the flock's spacing). A task overrides it.

        Example::

            make_task("leader").main_metric()      # 'leader_distance_mean'
        """
        return "nn_dist_mean"

    def metric_names(self) -> tuple[str, ...]:
        return tuple(self.metric_directions())

    def markers(self, state: WorldState) -> torch.Tensor | None:
        """Devices to draw apart in recordings and renders, ``[B, D]`` bool (e.g. leaders), or None."""
        return None

    def nearest_distance(self, state: WorldState, topo: Topology) -> torch.Tensor:
        """Each agent's distance to its nearest neighbour ``[B, N]`` (slot 0); ``inf`` for an agent without one
        (only in an open population: a dead agent, or a world down to one device)."""
        nearest = topo.dist[:, : self.n_agents, 0]
        if state.alive is None:
            return nearest
        return torch.where(topo.mask[:, : self.n_agents, 0], nearest, torch.inf)

    def farthest_distance(self, state: WorldState, topo: Topology) -> torch.Tensor:
        """Each agent's distance to the farthest of its (up to) k nearest ``[B, N]``; 0 without neighbours."""
        if state.alive is None:
            return topo.dist[:, : self.n_agents, self.k - 1]
        return (topo.dist[:, : self.n_agents, : self.k] * topo.mask[:, : self.n_agents, : self.k]).amax(-1)

    def alive_mean(self, state: WorldState, values: torch.Tensor) -> torch.Tensor:
        """Mean over each world's alive agents of ``values`` ``[B, N]`` -> ``[B]`` (all agents when closed)."""
        if state.alive is None:
            return values.mean(-1)
        alive = state.alive
        return torch.where(alive, values, 0.0).sum(-1) / alive.sum(-1).clamp_min(1)

    def alive_rewards(self, state: WorldState, components: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``components`` with 0 for the dead agents (their absorbing state); unchanged when closed."""
        if state.alive is None:
            return components
        return {k: torch.where(state.alive, v, 0.0) for k, v in components.items()}

    def metrics(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        """Per-env distance metrics ``[B]`` as the original's exporter defines them; in an open population over
        the alive agents only (their alive neighbours), plus ``alive_fraction``."""
        if state.alive is not None:
            return self._alive_metrics(state, topo)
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

    def _alive_metrics(self, state: WorldState, topo: Topology) -> dict[str, torch.Tensor]:
        assert state.alive is not None
        alive = state.alive
        dist = topo.dist[:, : self.n_agents, : self.k]
        mask = topo.mask[:, : self.n_agents, : self.k]
        d_i = (dist * mask).sum(-1) / mask.sum(-1).clamp_min(1)
        nearest = self.nearest_distance(state, topo)
        inf = torch.tensor(torch.inf, device=alive.device)
        return {
            "nn_dist_mean": self.alive_mean(state, d_i),
            "nn_dist_min": torch.where(alive, d_i, inf).min(-1).values,
            "min_pair_distance": torch.where(alive, nearest, inf).min(-1).values,
            "collision_fraction": self.alive_mean(state, (nearest < self.delta / 2).float()),
            "alive_fraction": alive.float().mean(-1),
        }


def _pick(candidates: torch.Tensor, count: torch.Tensor, generator: torch.Generator, keep_one: bool = False):
    """Bool ``[B, N]``: ``count[b]`` of world ``b``'s ``candidates`` chosen uniformly (all of them if fewer; with
    ``keep_one`` at most all but one). One ``torch.rand([B, N])`` from ``generator`` whatever the counts."""
    u = torch.rand(candidates.shape, generator=generator).to(candidates.device)
    u = torch.where(candidates, u, 2.0)  # non-candidates sort last
    rank = u.argsort(-1).argsort(-1)
    limit = candidates.sum(-1) - (1 if keep_one else 0)
    count = torch.minimum(count.to(limit.dtype), limit.clamp_min(0))
    return candidates & (rank < count[:, None])


def _spare_one(alive: torch.Tensor, kill: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``kill`` without the alive agent of largest ``u`` in worlds where it would take every alive agent."""
    wiped = alive.any(-1) & ~(alive & ~kill).any(-1)
    spare = torch.where(alive, u, -1.0).argmax(-1)
    keep = wiped[:, None] & (torch.arange(alive.shape[1], device=alive.device) == spare[:, None])
    return kill & ~keep
