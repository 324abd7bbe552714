"""Evaluation rollouts (greedy under :class:`~torchrl.envs.ExplorationType.DETERMINISTIC`) and their metrics."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import step_mdp


class RandomPolicy:
    """Uniformly random actions from the env's action spec (the ``random`` baseline).

    Example::

        series = rollout(RandomPolicy(env), env, steps=100)
    """

    def __init__(self, env) -> None:
        self.env = env

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        return self.env.rand_action(td)


@torch.no_grad()
def rollout(
    policy: TensorDictModuleBase | Callable[[TensorDictBase], TensorDictBase],
    env,
    steps: int,
    recorder: Any = None,
) -> dict[str, torch.Tensor]:
    """Run ``policy`` (its greedy action: deterministic exploration) for ``steps`` steps from a fresh reset; return
    each metric per step ``[steps + 1, B]``. Row 0 is the spawn layout. ``recorder`` (optional) gets
    ``add_step(step, positions, leader_mask, metrics)`` every step, the task's markers as the mask.

    Example::

        series = rollout(algo.policy_for(50), make_env(num_envs=16), steps=100)
        series["nn_dist_mean"][-1].mean()
    """
    series: dict[str, list[torch.Tensor]] = {}

    def observe(step: int, reward: torch.Tensor | None) -> None:
        metrics = env.world_metrics()
        metrics["reward_mean"] = (
            reward.mean(dim=(1, 2)) if reward is not None else torch.full_like(metrics["nn_dist_mean"], float("nan"))
        )
        for key, value in metrics.items():
            series.setdefault(key, []).append(value.detach().cpu())
        if recorder is not None:
            recorder.add_step(
                step,
                env.state.positions,
                leader_mask=env.task.markers(env.state),
                metrics={k: float(v.mean()) for k, v in metrics.items()},
            )

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        observe(0, None)
        for t in range(1, steps + 1):
            td = policy(td)
            td = env.step(td)
            observe(t, td.get(("next", "agents", "reward")))
            td = step_mdp(td)
    return {k: torch.stack(v) for k, v in series.items()}


def final_metrics(series: dict[str, torch.Tensor], prefix: str = "eval_") -> dict[str, float]:
    """Mean over envs of each metric at the last step."""
    return {f"{prefix}{k}": float(v[-1].mean()) for k, v in series.items()}
