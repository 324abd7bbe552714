"""Built-in tasks and observations by name, from Python, with the values their YAML gives.

The values live in one place, the packaged config groups (``conf/task/<name>.yaml`` over ``conf/task_common.yaml``,
``conf/observation/<name>.yaml``); :func:`make_task` and :func:`make_observation` compose that group option with
Hydra exactly as ``scarlib-train task=<name>`` does, apply the keyword overrides, check them against the schema
(the same messages as on the command line) and build the object.

Example::

    from scarlib import make_observation, make_task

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
    from scarlib.config.build import compose_config

    if name not in option_names(group):
        raise ValueError(f"{group}={name!r} is not a built-in {group}; choose one of: {', '.join(option_names(group))}")
    node = compose_config([f"{group}={name}"])[group]
    OmegaConf.set_readonly(node, True)
    return node


def _configured(group: str, name: str, overrides: dict[str, Any]) -> DictConfig:
    """The composed node of ``group=<name>`` with ``overrides`` merged in and checked against its schema."""
    from scarlib.config.build import check_constructor_keys
    from scarlib.config.schema import check_domains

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
    from scarlib.config.build import build_task

    return build_task(_configured("task", name, overrides))


def make_observation(name: str, **overrides: Any) -> Observation:
    """The built-in observation ``name`` with the values of ``conf/observation/<name>.yaml``, ``overrides`` on top.

    Example::

        obs = make_observation("leader", rounds_per_step=1)
        env = SwarmEnv(make_task("leader"), obs, num_envs=4)
    """
    from hydra.utils import instantiate

    return instantiate(_configured("observation", name, overrides))


def _overrides(task: str, observation: str | None, n_agents: int | None, overrides: dict[str, Any]) -> list[str]:
    out = [f"task={task}"]
    if observation is not None:
        out.append(f"observation={observation}")
    if n_agents is not None:
        out.append(f"task.n_agents={n_agents}")
    out += [f"task.{key}={value}" for key, value in overrides.items()]
    return out


def make_env(
    task: str = "flocking",
    observation: str | None = None,
    num_envs: int = 1,
    n_agents: int | None = None,
    seed: int = 0,
    device: str = "cpu",
    **overrides: Any,
):
    """A batched swarm env (TorchRL ``EnvBase``) from the packaged task/observation configs.

    ``overrides`` set task keys (``delta=0.3``, ``episode_length=50``, ...).

    Example::

        env = make_env("leader", num_envs=8, n_agents=100)
        td = env.rollout(10)
    """
    from scarlib.config.build import build_env, compose_config
    from scarlib.fields import check_domains

    cfg = compose_config(_overrides(task, observation, n_agents, overrides))
    check_domains(cfg)  # checked once, here at load: the constructors trust their values
    return build_env(cfg.task, cfg.observation, num_envs=num_envs, seed=seed, device=device)


def make_pettingzoo_env(
    task: str = "flocking",
    observation: str | None = None,
    n_agents: int | None = None,
    seed: int | None = None,
    **overrides: Any,
):
    """The same world as a ``pettingzoo.ParallelEnv`` (one env, agents named ``agent_0`` …).

    Example::

        penv = make_pettingzoo_env("flocking", n_agents=10)
        obs, infos = penv.reset(seed=0)
    """
    from scarlib.envs.pettingzoo_env import SwarmParallelEnv

    env = make_env(task, observation, num_envs=1, n_agents=n_agents, seed=seed or 0, **overrides)
    return SwarmParallelEnv(env)
