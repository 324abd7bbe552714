"""``make_task`` / ``make_observation``: a built-in task or observation from Python has the values its YAML gives.

The reference is the config Hydra composes from the packaged ``scarlib.conf`` with its own compose API (not
``make_task``'s path), the option names are the YAML files of the groups.
"""

from __future__ import annotations

from importlib.resources import files

import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import get_class, get_method
from omegaconf import DictConfig

import scarlib
from scarlib import make_observation, make_task
from scarlib.config.schema import register_configs
from scarlib.envs import SwarmEnv


def yaml_options(group: str) -> list[str]:
    return sorted(
        p.name.removesuffix(".yaml") for p in (files("scarlib.conf") / group).iterdir() if p.name.endswith(".yaml")
    )


@pytest.fixture(scope="module")
def hydra_compose():
    """Hydra's compose API on the packaged configs, initialised once for the module."""
    register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="scarlib.conf", version_base=None):
        yield lambda *overrides: compose(config_name="config", overrides=list(overrides))
    GlobalHydra.instance().clear()


def test_every_task_and_observation_of_the_groups_is_covered():
    assert {"flocking", "leader", "leader_linked", "teams", "coverage"} <= set(yaml_options("task"))
    assert {"flocking", "leader", "teams", "coverage"} <= set(yaml_options("observation"))


@pytest.mark.parametrize("name", yaml_options("task"))
def test_make_task_has_the_values_of_the_hydra_composed_task(name, hydra_compose):
    node: DictConfig = hydra_compose(f"task={name}", "task.n_agents=6").task
    task = make_task(name, n_agents=6)
    assert type(task) is get_class(node._target_)
    keys = [k for k in node if k != "_target_"]
    assert len(keys) > 8  # the common keys and the task's own
    for key in keys:
        assert getattr(task, str(key)) == node[key], key


@pytest.mark.parametrize("name", yaml_options("observation"))
def test_make_observation_has_the_values_of_the_hydra_composed_observation(name, hydra_compose):
    node: DictConfig = hydra_compose(f"observation={name}").observation
    obs = make_observation(name)
    assert obs.program is get_method(node.program)
    assert obs.rounds_per_step == node.rounds_per_step
    assert obs.requires == tuple(node.requires)
    assert obs.name == node.name


def test_the_issue_call_gets_the_yaml_weights_and_the_given_values():
    task = make_task("flocking", n_agents=6, k=5, delta=0.25)
    assert (task.n_agents, task.k, task.delta) == (6, 5, 0.25)
    assert (task.cohesion_weight, task.collision_weight) == (1.0, 1.0)  # conf/task/flocking.yaml
    assert (task.step_size, task.episode_length) == (0.05, 100)  # conf/task_common.yaml
    assert make_observation("leader", rounds_per_step=1).rounds_per_step == 1


def test_overrides_do_not_leak_into_the_next_call():
    assert make_task("teams", n_agents=6, grain=3.0).grain == 3.0
    assert make_task("teams", n_agents=6).grain == 2.0  # conf/task/teams.yaml


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: make_task("flocking", cohesion_wieght=1.0), "task.cohesion_wieght"),
        (lambda: make_task("flocking", delta=-1.0), "task.delta=-1.0 is not valid; allowed range: (0, inf)"),
        (lambda: make_task("flocking", n_agents="many"), "task.n_agents"),
        (lambda: make_task("flock"), "task='flock' is not a built-in task; choose one of: coverage, flocking"),
        (lambda: make_observation("leader", rounds_per_step=0), "observation.rounds_per_step=0 is not valid"),
        (lambda: make_observation("leader", round_per_step=2), "observation.round_per_step is not a key"),
    ],
)
def test_a_bad_name_key_or_value_is_named(call, message):
    with pytest.raises(ValueError) as err:
        call()
    assert message in str(err.value)


def test_an_env_of_made_parts_is_the_packaged_env():
    env = SwarmEnv(make_task("leader", n_agents=8), make_observation("leader"), num_envs=2, seed=3)
    packaged = scarlib.make_env("leader", num_envs=2, n_agents=8, seed=3)
    assert torch.equal(env.reset()["agents", "observation"], packaged.reset()["agents", "observation"])
