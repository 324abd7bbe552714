"""Observations as aggregate programs: what each device computes from its neighbours every env step."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from scarlib.aggregate import sense
from scarlib.aggregate.lib import direction_to, sorted_neighbour_vectors


def neighbour_vectors() -> torch.Tensor:
    """Relative positions of the k nearest neighbours, sorted by distance, zero-padded: ``[B, D, 2k]``."""
    return sorted_neighbour_vectors()


def neighbour_vectors_and_leader() -> torch.Tensor:
    """The k neighbour vectors plus the direction toward the leader along the aggregate gradient."""
    return torch.cat([sorted_neighbour_vectors(), direction_to(sense("leader"))], dim=-1)


class Observation:
    """An observation module: an aggregate program plus how many rounds it runs per env step.

    Example::

        obs = Observation(program="scarlib.envs.observation.neighbour_vectors")
        obs.program()          # called inside an AggregateEngine round
    """

    def __init__(
        self,
        program: str | Callable[[], torch.Tensor],
        rounds_per_step: int = 1,
        requires: Sequence[str] = (),
        name: str = "custom",
    ) -> None:
        if isinstance(program, str):
            from hydra.utils import get_method

            program = get_method(program)
        if rounds_per_step < 1:
            raise ValueError(f"observation.rounds_per_step must be >= 1 (got {rounds_per_step})")
        self.program = program
        self.rounds_per_step = rounds_per_step
        self.requires = tuple(requires)
        self.name = name

    def check_task(self, task_name: str, provided: Sequence[str]) -> None:
        """Fail early when the program needs a sensor the task does not provide."""
        missing = [s for s in self.requires if s not in provided]
        if missing:
            raise ValueError(
                f"observation '{self.name}' needs sensor(s) {missing} that task '{task_name}' does not "
                f"provide (it provides: {list(provided) or 'no sensors'}); choose an observation for this task"
            )
