"""Greedy-policy rollouts and the distance metrics of the original's exporter."""

from __future__ import annotations

from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import step_mdp


@torch.no_grad()
def greedy_rollout(
    policy: TensorDictModuleBase | None, env, steps: int, recorder: Any = None
) -> dict[str, torch.Tensor]:
    """Run ``steps`` steps from a fresh reset; return each metric per step ``[steps + 1, B]``.

    ``policy=None`` draws random actions (a baseline). Row 0 is the spawn layout. ``recorder`` (optional)
    gets ``add_step(step, positions, leader_mask, metrics)`` every step.

    Example::

        series = greedy_rollout(algo.policy_for(50), make_env(num_envs=16), steps=100)
        series["nn_dist_mean"][-1].mean()
    """
    series: dict[str, list[torch.Tensor]] = {}

    def observe(step: int, reward: torch.Tensor | None) -> None:
        metrics = env.world_metrics()
        metrics["reward_mean"] = reward.mean(dim=(1, 2)) if reward is not None else torch.full_like(
            metrics["nn_dist_mean"], float("nan"))
        for key, value in metrics.items():
            series.setdefault(key, []).append(value.detach().cpu())
        if recorder is not None:
            leader = env.task.sensors(env.state).get("leader")
            recorder.add_step(step, env.state.positions, leader_mask=leader,
                              metrics={k: float(v.mean()) for k, v in metrics.items()})

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        observe(0, None)
        for t in range(1, steps + 1):
            td = policy(td) if policy is not None else env.rand_action(td)
            td = env.step(td)
            observe(t, td.get(("next", "agents", "reward")))
            td = step_mdp(td)
    return {k: torch.stack(v) for k, v in series.items()}


def final_metrics(series: dict[str, torch.Tensor], prefix: str = "eval_") -> dict[str, float]:
    """Mean over envs of each metric at the last step."""
    return {f"{prefix}{k}": float(v[-1].mean()) for k, v in series.items()}
