"""Built-in tasks and observations by name, from Python, with the values their YAML gives.

The values live in one place, the packaged config groups (``conf/task/<name>.yaml`` over ``conf/task_common.yaml``,
``conf/observation/<name>.yaml``); :func:`make_task` and :func:`make_observation` compose that group option with
Hydra exactly as ``scarlib-train task=<name>`` does, apply the keyword overrides, check them against the schema
(the same messages as on the command line) and build the object.

Example::

    from scarlib.envs import make_observation, make_task

    task = make_task("flocking", n_agents=6, delta=0.25)   # cohesion_weight, collision_weight, ...: the YAML's
    obs = make_observation("flocking")
    env = SwarmEnv(task, obs, num_envs=4)
"""

from __future__ import annotations

import functools
from importlib.resources import files
from typing import TYPE_CHECKING, Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

if TYPE_CHECKING:
    from scarlib.envs.observation import Observation
    from scarlib.envs.task import Task


def option_names(group: str) -> tuple[str, ...]:
    """The options of a packaged config group (``"task"`` or ``"observation"``), sorted.

    Example::

        option_names("task")      # ('coverage', 'flocking', 'leader', 'leader_linked', ...)
    """
    folder = files("scarlib.conf") / group
    return tuple(sorted(p.name.removesuffix(".yaml") for p in folder.iterdir() if p.name.endswith(".yaml")))


@functools.cache
def _default_node(group: str, name: str) -> DictConfig:
    """``group=<name>`` as the packaged config composes it (cached: composing takes a fraction of a second)."""
    from scarlib.runtime.config import compose_config

    if name not in option_names(group):
        raise ValueError(f"{group}={name!r} is not a built-in {group}; choose one of: {', '.join(option_names(group))}")
    node = compose_config([f"{group}={name}"])[group]
    OmegaConf.set_readonly(node, True)
    return node


def _configured(group: str, name: str, overrides: dict[str, Any]) -> DictConfig:
    """The composed node of ``group=<name>`` with ``overrides`` merged in and checked against its schema."""
    from scarlib.runtime.config import check_constructor_keys
    from scarlib.runtime.schema import check_domains

    node = _default_node(group, name)
    try:
        merged = OmegaConf.merge(node, overrides)
    except OmegaConfBaseException as err:  # a key the schema lacks, a value of the wrong type
        key = err.full_key or f"{group}.{err.key}"
        raise ValueError(f"{key}: {str(err).splitlines()[0]} (in {group}={name})") from None
    assert isinstance(merged, DictConfig)
    OmegaConf.set_readonly(merged, False)
    check_domains(OmegaConf.create({group: merged}))
    check_constructor_keys(merged, group)
    return merged


def make_task(name: str, **overrides: Any) -> Task:
    """The built-in task ``name`` with the values of ``conf/task/<name>.yaml``, ``overrides`` on top.

    The same task as ``scarlib-train task=<name> task.<key>=<value> ...`` builds; an unknown key or a value out of
    its range raises ``ValueError`` naming it, as on the command line.

    Example::

        task = make_task("flocking", n_agents=6, delta=0.25)
        task.cohesion_weight                  # 1.0, from conf/task/flocking.yaml
        state = task.spawn(2, torch.Generator().manual_seed(0))
    """
    from scarlib.runtime.config import build_task

    return build_task(_configured("task", name, overrides))


def make_observation(name: str, **overrides: Any) -> Observation:
    """The built-in observation ``name`` with the values of ``conf/observation/<name>.yaml``, ``overrides`` on top.

    Example::

        obs = make_observation("leader", rounds_per_step=1)
        env = SwarmEnv(make_task("leader"), obs, num_envs=4)
    """
    from hydra.utils import instantiate

    return instantiate(_configured("observation", name, overrides))
