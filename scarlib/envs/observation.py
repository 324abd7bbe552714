"""Observations as aggregate programs: what each device computes from its neighbours every env step."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, cast

import torch

from scarlib.aggregate import NbrIndex, any_hood, argmin_hood, mux, nbr, nbr_range, nbr_vector, sense
from scarlib.aggregate.engine import current
from scarlib.aggregate.lib import direction_to, distance_to, sorted_neighbour_vectors


def neighbour_vectors() -> torch.Tensor:
    """Relative positions of the k nearest neighbours, sorted by distance, zero-padded: ``[B, D, 2k]``."""
    return sorted_neighbour_vectors()


def k_nearest_vectors() -> torch.Tensor:
    """Vectors to the k nearest neighbours, nearest first, zero-padded: ``[B, D, 2k]``.

    All neighbour slots, unless the task offers the ``k_nearest`` sensor (a graph with extra links, e.g.
    symmetric k-nearest): then its first ``k`` slots, which hold the k nearest (slots are sorted by distance).
    """
    vec = sorted_neighbour_vectors()
    sensors = current().sensors
    if "k_nearest" not in sensors:
        return vec
    k = int(sensors["k_nearest"].flatten()[0]) if sensors["k_nearest"].numel() else 0
    vec = vec[..., : 2 * k]
    return torch.nn.functional.pad(vec, (0, 2 * k - vec.shape[-1]))


def neighbour_vectors_and_leader() -> torch.Tensor:
    """The k neighbour vectors plus the direction toward the leader along the aggregate gradient."""
    return torch.cat([k_nearest_vectors(), direction_to(sense("leader"))], dim=-1)


def scaled_neighbour_vectors_and_leader() -> torch.Tensor:
    """The k neighbour vectors and a vector toward the leader that says how far it is, in units of the task's δ.

    Neighbour vectors divided by δ (a collision is a length below 0.5, the target spacing 1); the leader
    vector points as in :func:`neighbour_vectors_and_leader` (toward the neighbour with the smallest gradient
    value) and is ``ln(1 + g/δ)`` long (``g``: the device's gradient distance to the leader), so near the leader
    a step changes it visibly and far away it stays O(1) at any N; zeros where no route to the leader is known
    yet (gradient still +inf) or no neighbour exists. Needs the task's ``delta`` sensor. 2k + 2 numbers.
    """
    delta = sense("delta").unsqueeze(-1)
    g = distance_to(sense("leader"))
    hop = nbr_vector()[argmin_hood(nbr(g))]
    length = hop.norm(dim=-1, keepdim=True)
    known = torch.isfinite(g).unsqueeze(-1) & (length > 0)
    size = torch.log1p(g.unsqueeze(-1).clamp_max(1e6) / delta)
    leader = torch.where(known, hop / length.clamp_min(1e-12) * size, torch.zeros_like(hop))
    return torch.cat([k_nearest_vectors() / delta, leader], dim=-1)


def scaled_neighbour_vectors_and_local_leader(sensing_range: float | None = None) -> torch.Tensor:
    """The k neighbour vectors and the leader as only its direct neighbours sense it, in units of the task's δ.

    Neighbour vectors / δ (as :func:`scaled_neighbour_vectors_and_leader`), then the vector to the leader / δ
    where the leader is a direct neighbour on the task's graph (in any of the device's topology slots, so with
    symmetric links also where the device is among the leader's k nearest) and, with ``sensing_range``, at most
    that far (world units); zeros elsewhere. Last, a flag: 1 where the device sees the leader, 0 elsewhere. No
    gradient: whoever is not next to the leader knows nothing of it, so what it learns of the leader must come
    from its neighbours (``model=comm``). Needs the task's ``leader`` and ``delta`` sensors; the leader's flag
    is read through ``nbr``, so it holds from a step's second round on (``rounds_per_step: 2``). 2k + 3 numbers.
    """
    delta = sense("delta").unsqueeze(-1)
    seen = nbr(sense("leader"))
    if sensing_range is not None:
        seen = seen & (nbr_range() <= sensing_range)
    sees = any_hood(seen)
    nearest = argmin_hood(mux(seen, nbr_range(), math.inf))
    leader = nbr_vector()[NbrIndex(nearest.slot, nearest.valid & sees)]
    return torch.cat([k_nearest_vectors() / delta, leader / delta, sees.unsqueeze(-1).to(leader.dtype)], dim=-1)


def scaled_neighbour_vectors_crowding_and_leader() -> torch.Tensor:
    """:func:`scaled_neighbour_vectors_and_leader` with a crowding vector inserted before the leader vector.

    Crowding = the sum over the k nearest of the unit vector *away* from each neighbour times
    ``clamp(ln(δ/d), 0, 5)`` (d: its distance): zero when no neighbour is closer than δ, large when one nearly
    overlaps, i.e. the direction in which the collision term 2·ln(d/δ) rises. Neighbour vectors / δ shrink toward
    zero (the padding value) exactly when a collision gets worse; this one grows. The leader vector stays the
    last two numbers (the heuristic reads them). 2k + 4 numbers.
    """
    delta = sense("delta").unsqueeze(-1)
    vec = k_nearest_vectors()
    pairs = vec.unflatten(-1, (-1, 2))  # [B, D, k, 2]
    dist = pairs.norm(dim=-1, keepdim=True)
    weight = torch.where(dist > 0, torch.log(delta.unsqueeze(-1) / dist.clamp_min(1e-12)).clamp(0, 5), 0.0)
    crowding = -(pairs / dist.clamp_min(1e-12) * weight).sum(-2)
    scaled = scaled_neighbour_vectors_and_leader()
    return torch.cat([scaled[..., :-2], crowding, scaled[..., -2:]], dim=-1)


class Observation:
    """An observation module: an aggregate program, how many rounds it runs per env step, and how the engine runs
    it (docs/asynchrony.md): per-device clocks (``clock_period`` rounds between firings, ``clock_jitter``,
    ``fire_prob``) and the channel ``nbr`` values travel through (``message_loss``, ``message_delay``,
    ``message_max_age``). The defaults are the lock-step engine over a perfect channel.

    Example::

        obs = Observation(program="scarlib.envs.observation.neighbour_vectors")
        obs.program()          # called inside an AggregateEngine round
        Observation(program=obs.program, clock_period=2, message_loss=0.2).asynchronous   # True
    """

    def __init__(
        self,
        program: str | Callable[[], torch.Tensor],
        rounds_per_step: int = 1,
        requires: Sequence[str] = (),
        name: str = "custom",
        clock_period: int = 1,
        clock_jitter: int = 0,
        fire_prob: float = 1.0,
        message_loss: float = 0.0,
        message_delay: int = 0,
        message_max_age: int | None = None,
    ) -> None:
        if isinstance(program, str):
            from hydra.utils import get_method

            program = get_method(program)
        self.program = program
        self.rounds_per_step = rounds_per_step
        self.requires = tuple(requires)
        self.name = name
        self.clock_period, self.clock_jitter, self.fire_prob = int(clock_period), int(clock_jitter), float(fire_prob)
        self.message_loss, self.message_delay = float(message_loss), int(message_delay)
        self.message_max_age = None if message_max_age is None else int(message_max_age)

    @property
    def asynchronous(self) -> bool:
        """Whether devices fire out of step (a clock other than every round for everyone)."""
        return self.clock_period != 1 or self.clock_jitter != 0 or self.fire_prob < 1.0

    @property
    def lossy(self) -> bool:
        """Whether ``nbr`` values go through an imperfect channel (loss, delay or a staleness limit)."""
        return self.message_loss > 0 or self.message_delay > 0 or self.message_max_age is not None

    def check_task(self, task_name: str, provided: Sequence[str]) -> None:
        """Fail early when the program needs a sensor the task does not provide."""
        missing = [s for s in self.requires if s not in provided]
        if missing:
            raise ValueError(
                f"observation '{self.name}' needs sensor(s) {missing} that task '{task_name}' does not "
                f"provide (it provides: {list(provided) or 'no sensors'}); choose an observation for this task"
            )


class LeaderLocalObservation(Observation):
    """``observation=leader_local``: an :class:`Observation` whose program takes a ``sensing_range`` (world units;
    ``None``: every direct neighbour of the leader senses it), as
    :func:`scaled_neighbour_vectors_and_local_leader` does.

    Example::

        obs = LeaderLocalObservation(
            program="scarlib.envs.observation.scaled_neighbour_vectors_and_local_leader",
            rounds_per_step=2, requires=["leader", "delta"], sensing_range=0.5,
        )
    """

    def __init__(self, sensing_range: float | None = None, **kwargs: Any) -> None:
        if sensing_range is not None and (
            isinstance(sensing_range, bool) or not isinstance(sensing_range, (int, float)) or not sensing_range > 0
        ):
            raise ValueError(
                f"observation.sensing_range={sensing_range!r} is not valid; allowed values: null or a number > 0"
            )
        super().__init__(**kwargs)
        self.sensing_range = None if sensing_range is None else float(sensing_range)
        if self.sensing_range is not None:  # the program's default is None: bound only when set (picklable)
            program = cast(Callable[..., torch.Tensor], self.program)
            self.program = functools.partial(program, sensing_range=self.sensing_range)
