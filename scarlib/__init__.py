"""scarlib: swarms that learn — vectorized aggregate computing + many-agent RL on TorchRL.

The public Python API is what this module exports (``__all__``); internal modules may move, these names stay.
The envs' building blocks are :mod:`scarlib.envs` and the field calculus :mod:`scarlib.aggregate`.

Example::

    import scarlib
    env = scarlib.make_env("flocking", num_envs=64)         # TorchRL EnvBase, batch [64], agents [64, 50]
    penv = scarlib.make_pettingzoo_env("leader")            # pettingzoo.ParallelEnv
    task = scarlib.make_task("flocking", n_agents=6)        # a Task with its YAML's values
"""

from __future__ import annotations

import importlib
from typing import Any

from scarlib.config.registry import make_env, make_observation, make_pettingzoo_env, make_task, option_names

__version__ = "0.1.0"

#: Names imported on first use (they pull in torch, TorchRL and Hydra's composition).
_LAZY = {
    "compose_config": "scarlib.config.build",
    "Trainer": "scarlib.train.trainer",
    "TrainerCallback": "scarlib.train.trainer",
    "evaluate_run": "scarlib.evaluate.run",
    "load_run": "scarlib.evaluate.run",
    "rollout": "scarlib.evaluate.rollout",
    "RandomPolicy": "scarlib.evaluate.rollout",
    "export_policy": "scarlib.runs.export",
    "load_policy": "scarlib.runs.export",
    "build_report": "scarlib.report.write",
}

__all__ = [
    "make_env",
    "make_pettingzoo_env",
    "make_task",
    "make_observation",
    "option_names",
    *_LAZY,
    "__version__",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'scarlib' has no attribute {name!r}")
