"""The one evaluation path of training (``Trainer.evaluate``) and ``scarlib-eval``: greedy rollouts (under
:class:`~torchrl.envs.ExplorationType.DETERMINISTIC`), recorded or not, their metrics, and the baselines each
task supplies (random, its stand-still move, its scripted heuristic).

Example::

    with recorded(run_dir / "recordings" / "eval.mcap", meta, delta=0.2, steps=100) as sink:
        series = rollout(algo.policy_for(50), env, steps=100, recorder=sink)
    runs = baseline_rollouts(lambda: make_env(num_envs=16), steps=100, heuristic=True)
"""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import step_mdp

from scarlib.stopping import stop_point, stops_deferred


class EvalError(ValueError):
    """An evaluation request that cannot be honoured (bad argument, N not supported by the policy, a task's
    heuristic that returns malformed actions, ...)."""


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
        if reward is None:
            metrics["reward_mean"] = torch.full_like(metrics["nn_dist_mean"], float("nan"))
        else:
            metrics["reward_mean"] = env.task.alive_mean(env.state, reward[..., 0])  # as training's reward_mean
        for key, value in metrics.items():
            series.setdefault(key, []).append(value.detach().cpu())
        if recorder is not None:
            recorder.add_step(
                step,
                env.state.positions,
                leader_mask=env.task.markers(env.state),
                metrics={k: float(v.mean()) for k, v in metrics.items()},
                **({"alive": env.task.device_alive(env.state)} if env.state.alive is not None else {}),
            )

    with set_exploration_type(ExplorationType.DETERMINISTIC), stops_deferred():
        td = env.reset()
        observe(0, None)
        for t in range(1, steps + 1):
            stop_point()
            td = policy(td)
            td = env.step(td)
            observe(t, td.get(("next", "agents", "reward")))
            td = step_mdp(td)
    return {k: torch.stack(v) for k, v in series.items()}


def series_to_numpy(series: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """:func:`rollout`'s series as float64 numpy arrays ``[steps + 1, B]``."""
    return {k: v.double().numpy() for k, v in series.items()}


def finals(series: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Final value of each metric per env (seed), plus ``return`` (sum over steps of the agents' mean reward)."""
    out = {k: v[-1] for k, v in series.items()}
    if "reward_mean" in series:
        out["return"] = np.nansum(series["reward_mean"][1:], axis=0)
    return out


def final_metrics(series: dict[str, torch.Tensor], prefix: str = "eval_") -> dict[str, float]:
    """Mean over envs of each metric at the last step."""
    return {f"{prefix}{k}": float(v[-1].mean()) for k, v in series.items()}


@contextlib.contextmanager
def recorded(
    path: Path | None,
    metadata: Mapping[str, Any],
    *,
    delta: float,
    steps: int,
    live: Any = None,
) -> Iterator[Any]:
    """The ``recorder`` argument of :func:`rollout`: an MCAP recording of the episode at ``path`` (None: none, only
    the ``live`` view if any), closed afterwards, as incomplete when the rollout raised."""
    if path is None:
        yield live
        return
    from scarlib.logging.mcap_recorder import McapRecorder

    path.parent.mkdir(parents=True, exist_ok=True)
    recorder = McapRecorder(path, dict(metadata), delta=delta, expected_steps=steps + 1, live=live)
    try:
        yield recorder
    finally:
        recorder.close()


class HeuristicPolicy:
    """The task's scripted policy: ``actions = task.heuristic_actions(observation)`` (the heuristic baseline)."""

    def __init__(self, task) -> None:
        self.task = task

    def __call__(self, td):
        td = td.clone(False)
        obs = td.get(("agents", "observation"))
        actions = checked_heuristic(self.task, self.task.heuristic_actions(obs), obs)
        td.set(("agents", "action"), actions)
        return td


def checked_heuristic(task, actions: Any, obs: torch.Tensor) -> torch.Tensor:
    """``actions`` as long ``[B, N]`` in ``0..n_actions-1``, or :class:`EvalError` naming what is wrong."""
    where = f"task={task.name}: heuristic_actions"
    if not isinstance(actions, torch.Tensor):
        raise EvalError(f"{where} returned {type(actions).__name__}; expected a long tensor [B, N]")
    if tuple(actions.shape) != tuple(obs.shape[:2]):
        raise EvalError(f"{where} returned shape {tuple(actions.shape)}; expected [B, N] = {tuple(obs.shape[:2])}")
    if actions.is_floating_point() or actions.is_complex() or actions.dtype == torch.bool:
        raise EvalError(f"{where} returned dtype {actions.dtype}; expected integer actions")
    if actions.numel() and (int(actions.min()) < 0 or int(actions.max()) >= task.n_actions):
        raise EvalError(f"{where} returned actions outside 0..{task.n_actions - 1}")
    return actions.to(torch.long)


def heuristic_of(env) -> tuple[Callable | None, str]:
    """``(heuristic_actions, description)`` of the env's task, or ``(None, why not)``.

    The task has a heuristic when it defines ``heuristic_actions`` and that returns actions (not None) on the
    env's first observation; the description is the first line of the method's docstring.
    """
    task = env.task
    fn = getattr(task, "heuristic_actions", None)
    if not callable(fn):
        return None, f"task={task.name} defines no heuristic_actions"
    obs = env.reset().get(("agents", "observation"))
    actions = fn(obs)
    if actions is None:
        return None, f"task={task.name} has no scripted heuristic (heuristic_actions returns None)"
    checked_heuristic(task, actions, obs)
    doc = inspect.getdoc(fn) or ""
    first = doc.strip().splitlines()[0].strip() if doc.strip() else ""
    return fn, first or f"the scripted heuristic of task={task.name} ({type(task).__name__}.heuristic_actions)"


class ConstantPolicy:
    """Every agent takes the same action (the stand-still baseline)."""

    def __init__(self, action: int) -> None:
        self.action = action

    def __call__(self, td):
        td = td.clone(False)
        n = td.get(("agents", "observation")).shape[:2]
        td.set(("agents", "action"), torch.full(n, self.action, dtype=torch.long, device=td.device))
        return td


@torch.no_grad()
def frozen_rollout(env, steps: int) -> dict[str, torch.Tensor]:
    """The spawn layout unchanged for ``steps`` steps: metrics (and rewards) of a world that never moves."""
    env.reset()
    metrics = env.world_metrics()
    rewards = sum(env.task.alive_rewards(env.state, env.task.rewards(env.state, env.topology)).values())
    out = {k: v.detach().cpu()[None].expand(steps + 1, -1).clone() for k, v in metrics.items()}
    reward = env.task.alive_mean(env.state, rewards).detach().cpu()[None].expand(steps + 1, -1).clone()
    reward[0] = float("nan")
    out["reward_mean"] = reward
    return out


class Baseline(NamedTuple):
    """A baseline's per-step metrics (as :func:`rollout` returns them) and what it is."""

    series: dict[str, torch.Tensor]
    description: str
    note: str | None = None


def baseline_rollouts(
    make_env: Callable[[], Any], steps: int, heuristic: str | None, seed: int = 0
) -> dict[str, Baseline]:
    """The baselines of the task of ``make_env()`` (a fresh env each, same layouts as the policy's): ``random``,
    ``stand_still`` (the task's zero move, or, without one, the spawn layout kept unchanged) and, given its
    description (see :func:`heuristic_of`), ``heuristic``: the task's scripted policy. ``seed`` seeds the random
    actions, so the same arguments give the same ``random`` figures in any process."""
    env = make_env()
    device = torch.device(env.device)
    # the action spec draws from torch's global generator, seeded afresh by each process: seed a fork of it
    with torch.random.fork_rng(devices=[device.index or 0] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        random_series = rollout(RandomPolicy(env), env, steps)
    out = {"random": Baseline(random_series, "uniformly random actions (same layouts as the policy: same env_seed)")}
    env = make_env()
    stay = env.task.stay_action()
    if stay is not None:
        out["stand_still"] = Baseline(
            rollout(ConstantPolicy(stay), env, steps), f"every agent takes the task's zero-move action {stay}"
        )
    else:
        out["stand_still"] = Baseline(
            frozen_rollout(env, steps),
            "spawn layout kept unchanged for all steps (emulated)",
            f"task={env.task.name} has no stay action ({env.task.n_actions} moves): standing still is "
            "emulated by evaluating the metrics of the unchanged spawn layout at every step",
        )
    if heuristic:
        env = make_env()
        out["heuristic"] = Baseline(rollout(HeuristicPolicy(env.task), env, steps), heuristic)
    return out
