"""The resilience benchmark of ``scarlib-eval``: perturb the evaluation world (kill a share of the swarm at a step,
add agents, a lossy channel, clock jitter) and measure how the task's main metric recovers.

A perturbation maps onto the task's churn keys and the observation's runtime keys (the same code paths training
with churn uses): ``kill_fraction`` at ``kill_step`` -> ``task.fail_at_step`` / ``task.fail_fraction``;
``add_agents`` at ``add_step`` -> ``task.join_at_step`` / ``task.join_count`` (the slots come from the kill, or are
left empty at spawn when there is none); ``message_loss`` and ``clock_jitter`` -> the observation's keys.

Re-convergence (per N and seed, on the main metric ``m`` of :meth:`Task.main_metric`, row ``t`` of the series =
the state after step ``t``, ``p`` = the perturbation step) is measured against ``r``, the same policy on the same
layouts without the kill / arrival (a swarm still converging at ``p`` keeps converging, so its own level at ``p``
is no target): ``reconvergence_steps`` = the least ``τ >= 0`` such that ``m`` stays within ``tolerance`` (10%) of
``r`` at every row from ``p + τ`` to the end, ``None`` if the last row is outside; ``quality_after`` =
``m[end] / r[end]`` (1: as if nothing happened); ``before`` = the mean of ``m`` over the (up to) 5 rows before ``p``.

Example::

    resilience(np.array([1.0, 1.0, 2.0, 1.5, 1.05, 0.9]), np.array([1.0, 1.0, 1.0, 1.0, 1.0, 0.9]), step=2)
    # {'before': 1.0, 'reconvergence_steps': 2, 'quality_after': 1.0}
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from scarlib.envs.task import Churn
from scarlib.evaluate.rollout import EvalError

#: rows before the perturbation averaged into its ``before`` level
BEFORE_WINDOW = 5
#: how close (relative) the metric must come back to its level before the perturbation
TOLERANCE = 0.10
#: the ``scarlib-eval`` options of this module and their "no perturbation" values
OPTIONS: dict[str, Any] = {
    "kill_fraction": 0.0,
    "kill_step": None,
    "add_agents": 0,
    "add_step": None,
    "message_loss": None,
    "clock_jitter": None,
}


#: the task's churn keys of a closed population (:class:`Churn`'s defaults): an evaluation world has only the churn
#: its options ask for
CLOSED: dict[str, Any] = dataclasses.asdict(Churn())


def unperturbed(options: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` without the kill and the arrival (loss and jitter kept): the reference world of re-convergence."""
    return {**options, "kill_fraction": 0.0, "kill_step": None, "add_agents": 0, "add_step": None}


def perturbation_step(options: Mapping[str, Any]) -> int | None:
    """The step the swarm is perturbed at (the kill, else the arrival), or None (none, or only loss / jitter)."""
    if options.get("kill_fraction", 0.0) > 0:
        return int(options["kill_step"])
    if options.get("add_agents", 0) > 0:
        return int(options["add_step"] if options.get("add_step") is not None else options["kill_step"])
    return None


def check_perturbation(options: Mapping[str, Any], steps: int, n_agents: Sequence[int] | None = None) -> None:
    """Raise :class:`EvalError` (one line naming the option and what is allowed) for a perturbation that cannot run.

    Example::

        check_perturbation({"kill_fraction": 0.2, "kill_step": None}, steps=100)
        # EvalError: kill_fraction=0.2 needs kill_step: the step at which to kill (1..steps=100)
    """
    o = {**OPTIONS, **options}
    kill, kill_step, add, add_step = o["kill_fraction"], o["kill_step"], o["add_agents"], o["add_step"]
    if kill > 0 and kill_step is None:
        raise EvalError(f"kill_fraction={kill} needs kill_step: the step at which to kill (1..steps={steps})")
    if kill_step is not None and kill == 0 and add == 0:
        raise EvalError(f"kill_step={kill_step} perturbs nothing; set kill_fraction in (0, 1) or add_agents >= 1")
    if add > 0 and add_step is None and kill_step is None:
        raise EvalError(f"add_agents={add} needs add_step (or kill_step): the step at which they join (1..{steps})")
    if add_step is not None and add == 0:
        raise EvalError(f"add_step={add_step} adds nobody; set add_agents >= 1")
    if add > 0 and kill > 0 and (add_step is None or add_step <= kill_step):
        raise EvalError(
            f"add_agents={add} with kill_fraction={kill}: the killed slots rejoin, so add_step must be > "
            f"kill_step={kill_step} (got {add_step})"
        )
    for key in ("kill_step", "add_step"):
        if o[key] is not None and o[key] > steps:
            raise EvalError(f"{key}={o[key]} is after the episode's end; allowed values: 1..steps={steps}")
    if add > 0 and kill == 0 and n_agents is not None and any(add >= n for n in n_agents):
        raise EvalError(
            f"add_agents={add}: the swarm starts with that many of its n_agents slots empty; allowed values: "
            f"< min(n_agents)={min(n_agents)}"
        )


def perturbed_configs(
    task_cfg: DictConfig, observation_cfg: DictConfig, options: Mapping[str, Any], n_agents: int
) -> tuple[dict[str, Any], DictConfig]:
    """``(task overrides, observation config)`` of the evaluation world at ``n_agents``: a closed population (the
    run's training churn does not carry over) plus the options' kill / arrival; the channel and clocks as trained
    unless ``message_loss`` / ``clock_jitter`` are given.

    Example::

        overrides, obs_cfg = perturbed_configs(cfg.task, cfg.observation, {"kill_fraction": 0.2, "kill_step": 50}, 100)
        overrides      # {**CLOSED, 'fail_at_step': 50, 'fail_fraction': 0.2}
    """
    o = {**OPTIONS, **options}
    task: dict[str, Any] = dict(CLOSED)  # the training run's own churn does not carry over
    if o["kill_fraction"] > 0:
        task.update(fail_at_step=int(o["kill_step"]), fail_fraction=float(o["kill_fraction"]))
    if o["add_agents"] > 0:
        step = o["add_step"] if o["add_step"] is not None else o["kill_step"]
        task.update(join_at_step=int(step), join_count=int(o["add_agents"]))
        if o["kill_fraction"] == 0:  # room for them: slots empty from the start
            task["initial_alive_fraction"] = (n_agents - o["add_agents"]) / n_agents
    obs = observation_cfg
    changes = {k: o[k] for k in ("message_loss", "clock_jitter") if o[k] is not None}
    if changes:
        merged = OmegaConf.merge(observation_cfg, changes)
        assert isinstance(merged, DictConfig)  # a mapping merged into a mapping
        obs = merged
    return task, obs


def resilience(series: np.ndarray, reference: np.ndarray, step: int, tolerance: float = TOLERANCE) -> dict[str, Any]:
    """Re-convergence of one metric series ``[steps + 1]`` perturbed at ``step`` against its unperturbed
    ``reference`` (same length; module docstring).

    Example::

        resilience(np.array([2.0, 2.0, 4.0, 2.1]), np.full(4, 2.0), step=2)["reconvergence_steps"]   # 1
    """
    m, r = np.asarray(series, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if m.shape != r.shape:
        raise ValueError(f"series {m.shape} and reference {r.shape} differ in length")
    before = float(np.mean(m[max(0, step - BEFORE_WINDOW) : step]))
    band = np.abs(m[step:] - r[step:]) <= tolerance * np.abs(r[step:])
    outside = np.flatnonzero(~band)
    if not band[-1]:
        steps_back: int | None = None
    else:
        steps_back = int(outside[-1] + 1) if len(outside) else 0
    quality = float(m[-1] / r[-1]) if r[-1] != 0 else None
    return {"before": before, "reconvergence_steps": steps_back, "quality_after": quality}


def summarize_resilience(entries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Over seeds: how many re-converged, the mean/std of their re-convergence steps, the mean/std of the quality."""
    back = [e["reconvergence_steps"] for e in entries if e["reconvergence_steps"] is not None]
    quality = [e["quality_after"] for e in entries if e["quality_after"] is not None]

    def stats(values: Sequence[float]) -> dict[str, float | None]:
        if not values:
            return {"mean": None, "std": None}
        return {"mean": float(np.mean(values)), "std": float(np.std(values, ddof=1)) if len(values) > 1 else 0.0}

    return {
        "reconverged": len(back),
        "n_seeds": len(entries),
        "reconvergence_steps": stats(back),
        "quality_after": stats(quality),
    }
