"""``collision_fraction`` is one definition for every task: the share of agents whose nearest other body is closer
than δ/2, where a body is any device that moves in the world (agents, and a task's leader), not a fixed base
station. Every preset's results (scripts/results.py) read this metric, so the bar's collision figure means the
same thing for all of them. Reference: all-pairs numpy distances."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scarlib import make_task, option_names

#: Devices beyond the agents that are bodies one can collide with (the coverage base is a fixed station).
EXTRA_BODIES = {"coverage": 0}


def reference(pos: np.ndarray, n_agents: int, delta: float) -> np.ndarray:
    d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
    d[:, np.arange(pos.shape[1]), np.arange(pos.shape[1])] = np.inf
    return (d[:, :n_agents].min(-1) < delta / 2).mean(-1)


@pytest.mark.parametrize("name", option_names("task"))
def test_collision_fraction_is_the_share_of_agents_closer_than_half_delta_to_a_body(name):
    task = make_task(name, n_agents=24)
    state = task.spawn(4, torch.Generator().manual_seed(1))
    gen = torch.Generator().manual_seed(2)
    # a dense layout: about a third of the agents have a body within δ/2
    pos = torch.rand(state.positions.shape, generator=gen) * 0.9
    state.positions = pos
    bodies = task.n_agents + EXTRA_BODIES.get(name, task.n_devices - task.n_agents)
    want = reference(pos[:, :bodies].double().numpy(), task.n_agents, task.delta)
    assert 0.1 < want.mean() < 0.9  # the layout has collisions and non-collisions to tell apart
    got = task.metrics(state, task.topology(state))["collision_fraction"]
    np.testing.assert_allclose(got.numpy(), want, atol=1e-6)


def test_every_task_reports_it_under_the_same_name_and_direction():
    for name in option_names("task"):
        assert make_task(name, n_agents=8).metric_directions()["collision_fraction"] == -1
