"""scarlib: swarms that learn — vectorized aggregate computing + many-agent RL on TorchRL.

Example::

    import scarlib
    env = scarlib.make_env("flocking", num_envs=64)         # TorchRL EnvBase, batch [64], agents [64, 50]
    penv = scarlib.make_pettingzoo_env("leader")            # pettingzoo.ParallelEnv
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = ["make_env", "make_pettingzoo_env", "__version__"]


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
    from scarlib.runtime.config import build_env, compose_config

    cfg = compose_config(_overrides(task, observation, n_agents, overrides))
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
