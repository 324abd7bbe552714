"""Evaluate a trained run directory: greedy policy at several N, many seeds, baselines, plots, recordings.

One batched environment per N holds all seeds (``num_envs = seeds``): env ``i`` of the batch is seed ``i``.
Its generator is seeded with ``env_seed`` (fixed), so the same arguments give the same layouts and numbers.
Note that the layouts of one N are drawn for the whole batch at once, so seed ``i``'s layout depends on
``seeds`` too.

Baselines (``baselines=true``):

- ``random``: uniformly random actions (``policy=None`` of :func:`greedy_rollout`).
- ``stand_still``: every agent takes the task's zero move (an action whose move vector is ``(0, 0)``, e.g.
  the leader task's "stay"). A task without such an action (flocking: 8 moves, no stay) gets it *emulated*
  exactly: the spawn layout is kept unchanged for all steps (which is what standing still would produce;
  scripted devices do not move in such tasks), and the entry says so in its ``note``.

Example::

    result = evaluate_run("outputs/runs/.../flocking_dqn_ctde", n_agents=[50, 100], seeds=16, steps=100)
    result["summary"]["50"]["nn_dist_mean"]["mean"]
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

from scarlib.runtime.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint
from scarlib.runtime.config import build_algorithm, build_env
from scarlib.runtime.evaluation import greedy_rollout

#: Metrics every task reports (the original's exporter); tasks may add more (``leader_distance_mean``).
CORE_METRICS = ("nn_dist_mean", "nn_dist_min", "min_pair_distance", "collision_fraction")
DEFAULTS: dict[str, Any] = {
    "run_dir": None,
    "n_agents": None,  # None: [50, 100, 200] for a shared (ctde) policy, the run's own N for dtde
    "seeds": 16,
    "steps": 100,
    "render": False,
    "record": True,
    "baselines": True,
    "env_seed": 0,
    "device": "cpu",
}
DEFAULT_N = (50, 100, 200)


class EvalError(ValueError):
    """An evaluation request that cannot be honoured (bad argument, N not supported by the policy, ...)."""


def _std(values: np.ndarray) -> float:
    """Sample standard deviation over seeds (0 for a single seed)."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def summarize(finals: dict[str, np.ndarray]) -> dict[str, Any]:
    """``{metric: {"mean", "std"}}`` over seeds of each final metric (+ ``n_seeds``)."""
    out: dict[str, Any] = {}
    for key, values in finals.items():
        out[key] = {"mean": float(np.mean(values)), "std": _std(values)}
    out["n_seeds"] = int(len(next(iter(finals.values())))) if finals else 0
    return out


def _series_to_numpy(series: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.double().numpy() for k, v in series.items()}


def _finals(series: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Final value of each metric per seed, plus ``return`` (sum over steps of the agents' mean reward)."""
    out = {k: v[-1] for k, v in series.items()}
    if "reward_mean" in series:
        out["return"] = np.nansum(series["reward_mean"][1:], axis=0)
    return out


def _json_float(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


def _listify(values: np.ndarray) -> list[float | None]:
    return [_json_float(v) for v in values.tolist()]


def stay_action(task) -> int | None:
    """The task's zero-move action (its move vector is (0, 0)), or None if it has none."""
    from scarlib.envs.task import MOVES

    for a in range(min(task.n_actions, len(MOVES))):
        if float(MOVES[a].abs().sum()) == 0.0:
            return a
    return None


class _ConstantPolicy:
    """Every agent takes the same action (the stand-still baseline)."""

    def __init__(self, action: int) -> None:
        self.action = action

    def __call__(self, td):
        td = td.clone(False)
        n = td.get(("agents", "observation")).shape[:2]
        td.set(("agents", "action"), torch.full(n, self.action, dtype=torch.long, device=td.device))
        return td


@torch.no_grad()
def _frozen_rollout(env, steps: int) -> dict[str, torch.Tensor]:
    """The spawn layout unchanged for ``steps`` steps: metrics (and rewards) of a world that never moves."""
    env.reset()
    metrics = env.world_metrics()
    rewards = sum(env.task.rewards(env.state, env.topology).values())
    out = {k: v.detach().cpu()[None].expand(steps + 1, -1).clone() for k, v in metrics.items()}
    reward = rewards.mean(-1).detach().cpu()[None].expand(steps + 1, -1).clone()
    reward[0] = float("nan")
    out["reward_mean"] = reward
    return out


def load_run(run_dir: str | Path, device: str = "cpu"):
    """``(config, algorithm, checkpoint state)`` of a run directory; raises :class:`CheckpointError`."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise CheckpointError(f"run_dir={run_dir} does not exist")
    try:
        resolve_checkpoint(run_dir)
    except CheckpointError as err:
        raise CheckpointError(
            f"run_dir={run_dir} has no checkpoint (expected {run_dir / 'checkpoints' / 'last.pt'}); "
            "train it first with scarlib-train, or point run_dir at a run directory"
        ) from err
    state = load_checkpoint(run_dir)
    cfg = OmegaConf.create(state["config"])
    cfg.device = device
    env = build_env(cfg.task, cfg.observation, 1, seed=0, device=device)
    algorithm = build_algorithm(cfg, env)
    algorithm.load_state_dict(state["algorithm"])
    return cfg, algorithm, state


def eval_command(
    run_dir: Path,
    n_agents: Sequence[int],
    seeds: int,
    steps: int,
    render: bool,
    record: bool,
    baselines: bool,
    env_seed: int,
) -> str:
    args = [
        f"run_dir={run_dir}",
        f"n_agents=[{','.join(str(n) for n in n_agents)}]",
        f"seeds={seeds}",
        f"steps={steps}",
        f"render={str(render).lower()}",
        f"record={str(record).lower()}",
        f"baselines={str(baselines).lower()}",
        f"env_seed={env_seed}",
    ]
    return " ".join(["scarlib-eval", *(shlex.quote(a) for a in args)])


def evaluate_run(
    run_dir: str | Path,
    n_agents: Sequence[int] | None = None,
    seeds: int = 16,
    steps: int = 100,
    render: bool = False,
    record: bool = True,
    baselines: bool = True,
    env_seed: int = 0,
    device: str = "cpu",
    write: bool = True,
) -> dict[str, Any]:
    """Evaluate the run's greedy policy; write ``eval/eval.json`` + plots (and recordings) when ``write``."""
    run_dir = Path(run_dir).resolve()
    if seeds <= 0:
        raise EvalError(f"seeds must be > 0 (got {seeds})")
    if steps <= 0:
        raise EvalError(f"steps must be > 0 (got {steps})")
    cfg, algorithm, state = load_run(run_dir, device)
    own_n = int(cfg.task.n_agents)
    shared = bool(cfg.mode.get("share_params", True))
    notes: list[str] = []
    if n_agents is None:
        n_agents = list(DEFAULT_N) if shared else [own_n]
        if not shared:
            notes.append(
                f"mode={cfg.mode.name} (one parameter set per agent): evaluated at its own n_agents={own_n}"
            )
    n_agents = [int(n) for n in n_agents]
    if not n_agents:
        raise EvalError("n_agents must list at least one value")
    policies = {}
    for n in n_agents:
        try:
            policies[n] = algorithm.policy_for(n)
        except ValueError as err:
            raise EvalError(f"cannot evaluate at n_agents={n}: {err}; use n_agents=[{own_n}]") from err

    overrides = {}
    probe = build_env(cfg.task, cfg.observation, 1, seed=0, device=device)
    overrides.update(probe.task.evaluation_overrides())
    task_name, delta = str(cfg.task.name), float(cfg.task.delta)
    stay = stay_action(probe.task)

    results: list[dict[str, Any]] = []
    summary: dict[str, Any] = {}
    base: dict[str, Any] = {}
    mean_series: dict[str, dict[str, Any]] = {}
    recordings: dict[str, str] = {}
    renders: dict[str, dict[str, str]] = {}
    eval_dir = run_dir / "eval"

    def make_env(n: int):
        return build_env(
            cfg.task, cfg.observation, seeds, seed=env_seed, device=device, n_agents=n, **overrides
        )

    for n in n_agents:
        env = make_env(n)
        recorder = None
        if record and write:
            from scarlib.logging.mcap_recorder import McapRecorder

            path = run_dir / "recordings" / f"eval_n{n}.mcap"
            meta = {
                "task": task_name,
                "n_agents": n,
                "seeds": seeds,
                "env_seed": env_seed,
                "steps": steps,
                "run_dir": str(run_dir),
                "iteration": state["iteration"],
                "kind": "scarlib-eval",
            }
            recorder = McapRecorder(path, meta, delta=delta)
            recordings[str(n)] = str(path.relative_to(run_dir))
        try:
            series = _series_to_numpy(greedy_rollout(policies[n], env, steps, recorder))
        finally:
            if recorder is not None:
                recorder.close()
        finals = _finals(series)
        for s in range(seeds):
            entry: dict[str, Any] = {"n_agents": n, "seed": s}
            entry.update({k: _json_float(v[s]) for k, v in finals.items()})
            entry["series"] = {k: _listify(v[:, s]) for k, v in series.items()}
            results.append(entry)
        summary[str(n)] = summarize(finals)
        mean_series[str(n)] = {"policy": _mean_std_series(series)}

        if baselines:
            rand = _series_to_numpy(greedy_rollout(None, make_env(n), steps))
            if stay is not None:
                still = _series_to_numpy(greedy_rollout(_ConstantPolicy(stay), make_env(n), steps))
            else:
                still = _series_to_numpy(_frozen_rollout(make_env(n), steps))
            for name, ser in (("random", rand), ("stand_still", still)):
                entry = base.setdefault(name, {"summary": {}, "mean_series": {}})
                entry["summary"][str(n)] = summarize(_finals(ser))
                entry["mean_series"][str(n)] = _mean_std_series(ser)
                mean_series[str(n)][name] = entry["mean_series"][str(n)]
    if baselines:
        base["random"]["description"] = "uniformly random actions (same layouts as the policy: same env_seed)"
        if stay is not None:
            base["stand_still"]["description"] = f"every agent takes the task's zero-move action {stay}"
        else:
            base["stand_still"]["description"] = "spawn layout kept unchanged for all steps (emulated)"
            base["stand_still"]["note"] = (
                f"task={task_name} has no stay action ({probe.task.n_actions} moves): standing still is "
                "emulated by evaluating the metrics of the unchanged spawn layout at every step"
            )

    out: dict[str, Any] = {
        "task": task_name,
        "delta": delta,
        "steps": steps,
        "results": results,
        "summary": summary,
    }
    if baselines:
        out["baselines"] = base
    out.update(
        {
            "algorithm": str(cfg.algorithm.name),
            "mode": str(cfg.mode.name),
            "observation": str(cfg.observation.name),
            "train_n_agents": own_n,
            "seeds": seeds,
            "env_seed": env_seed,
            "iteration": int(state["iteration"]),
            "k": int(cfg.task.k),
            "metrics": sorted(k for k in results[0] if k not in ("n_agents", "seed", "series")),
            "recordings": recordings,
            "notes": notes,
            "command": eval_command(run_dir, n_agents, seeds, steps, render, record, baselines, env_seed),
        }
    )
    if write:
        eval_dir.mkdir(parents=True, exist_ok=True)
        from scarlib.report.plots import plot_eval

        out["plots"] = [str(p.relative_to(run_dir)) for p in plot_eval(out, mean_series, eval_dir)]
        if render and record:
            from scarlib.logging.render import render_recording

            for n, rel in recordings.items():
                paths = render_recording(run_dir / rel, eval_dir, env=0)
                renders[n] = {k: str(Path(p).relative_to(run_dir)) for k, p in paths.items()}
            out["renders"] = renders
        elif render:
            out["notes"].append(
                "render=true needs record=true (renders are made from the recordings); skipped"
            )
        (eval_dir / "eval.json").write_text(json.dumps(out, indent=1, allow_nan=False))
    return out


def _mean_std_series(series: dict[str, np.ndarray]) -> dict[str, dict[str, list[float | None]]]:
    """Per metric: mean and std over seeds of each step (for plots)."""
    out = {}
    for k, v in series.items():
        std = np.std(v, axis=1, ddof=1) if v.shape[1] > 1 else np.zeros(v.shape[0])
        out[k] = {"mean": _listify(np.mean(v, axis=1)), "std": _listify(std)}
    return out
