"""Evaluate a trained run directory: greedy policy at several N, many seeds, baselines, plots, recordings.

One batched environment per N holds all seeds (``num_envs = seeds``): env ``i`` of the batch is seed ``i``.
Its generator is seeded with ``env_seed`` (fixed), so the same arguments give the same layouts and numbers.
Note that the layouts of one N are drawn for the whole batch at once, so seed ``i``'s layout depends on
``seeds`` too.

Baselines (``baselines=true``):

- ``random``: uniformly random actions (``RandomPolicy`` of :mod:`scarlib.evaluate.rollout`).
- ``heuristic``: the task's scripted policy (``Task.heuristic_actions(observation) -> [B, N] long``), when the
  task has one (the method returns None otherwise, and the baseline is left out with a note); its description
  is the first line of the method's docstring.
- ``stand_still``: every agent takes the task's zero move (an action whose move vector is ``(0, 0)``, e.g.
  the leader task's "stay"). A task without such an action (flocking: 8 moves, no stay) gets it *emulated*
  exactly: the spawn layout is kept unchanged for all steps (which is what standing still would produce;
  scripted devices do not move in such tasks), and the entry says so in its ``note``.

Resilience (``kill_fraction`` + ``kill_step``, ``add_agents`` [+ ``add_step``], ``message_loss``,
``clock_jitter``; :mod:`scarlib.evaluate.resilience`): the policy and the baselines run in the perturbed world, and
``eval.json`` gains

- ``perturbation``: the options that differ from none, ``step`` (the kill's, else the arrival's; null for only
  loss / jitter) and ``main_metric`` (:meth:`Task.main_metric`: ``nn_dist_mean``, leader tasks
  ``leader_distance_mean``);
- with a ``step``, per ``results`` entry (N, seed) ``resilience``: ``{metric, step, before, reconvergence_steps
  (int or null: never back within 10%), quality_after (metric at the end / before)}``, and per N
  ``summary[N]["resilience"]``: ``{metric, reconverged, n_seeds, reconvergence_steps: {mean, std},
  quality_after: {mean, std}}`` (means over the seeds that re-converged / have a quality).

Every argument is checked before any work starts (:func:`validate_args`, then each N against the task and the
mode). Outputs are written into a temporary directory ``<run_dir>/.eval-tmp-<pid>-<random>`` and moved into
place only once the whole evaluation succeeded (:func:`_commit`): a failed or interrupted evaluation leaves the
previous ``eval/`` and ``recordings/eval_n*.mcap`` as they were, consistent with each other.

Example::

    result = evaluate_run("outputs/runs/.../flocking_dqn_ctde", n_agents=[50, 100], seeds=16, steps=100)
    result["summary"]["50"]["nn_dist_mean"]["mean"]
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scarlib.algorithms.base import memory_size
from scarlib.config.build import build_env
from scarlib.evaluate.args import check_n_agents, eval_command, load_run, validate_args
from scarlib.evaluate.output import EvalCommitError, commit, json_float, listify, mean_std_series, write
from scarlib.evaluate.resilience import (
    OPTIONS as PERTURBATIONS,
)
from scarlib.evaluate.resilience import (
    check_perturbation,
    perturbation_step,
    perturbed_configs,
    resilience,
    summarize_resilience,
    unperturbed,
)
from scarlib.evaluate.rollout import (
    baseline_rollouts,
    finals,
    heuristic_of,
    recorded,
    rollout,
    series_to_numpy,
)

__all__ = ["evaluate_run", "load_run", "validate_args", "check_n_agents", "summarize", "EvalCommitError", "DEFAULT_N"]

DEFAULT_N = (50, 100, 200)


def _std(values: np.ndarray) -> float:
    """Sample standard deviation over seeds (0 for a single seed)."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def summarize(last: dict[str, np.ndarray]) -> dict[str, Any]:
    """``{metric: {"mean", "std"}}`` over seeds of each final metric (+ ``n_seeds``)."""
    out: dict[str, Any] = {}
    for key, values in last.items():
        out[key] = {"mean": float(np.mean(values)), "std": _std(values)}
    out["n_seeds"] = int(len(next(iter(last.values())))) if last else 0
    return out


def _run_lock(run_dir: Path, command: str):
    """The run directory's writer lock when the runtime offers one (a no-op context otherwise)."""
    try:
        from scarlib.runs.rundir import RunLock
    except ImportError:  # pragma: no cover - older runtime without run-directory locks
        import contextlib

        return contextlib.nullcontext()
    return RunLock(run_dir, command=command)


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
    live: bool = False,
    live_port: int = 8765,
    live_max_clients: int = 8,
    kill_fraction: float = 0.0,
    kill_step: int | None = None,
    add_agents: int = 0,
    add_step: int | None = None,
    message_loss: float | None = None,
    clock_jitter: int | None = None,
) -> dict[str, Any]:
    """Evaluate the run's greedy policy; write ``eval/eval.json`` + plots (and recordings) when ``write``.

    All arguments are checked first (:class:`EvalError`); outputs replace the previous evaluation only when
    this one succeeded as a whole (see the module docstring). The perturbations (``kill_fraction`` at
    ``kill_step``, ``add_agents`` at ``add_step``, ``message_loss``, ``clock_jitter``;
    :mod:`scarlib.evaluate.resilience`) change the world of the policy and of the baselines alike; with a kill or
    an arrival, each ``results`` entry gets ``resilience`` and each N's summary ``resilience``.

    Example::

        out = evaluate_run(run_dir, n_agents=[50], seeds=8, steps=100, kill_fraction=0.2, kill_step=50)
        out["results"][0]["resilience"]      # {"metric": "nn_dist_mean", "reconvergence_steps": 7, ...}
    """
    perturbation = {
        "kill_fraction": kill_fraction,
        "kill_step": kill_step,
        "add_agents": add_agents,
        "add_step": add_step,
        "message_loss": message_loss,
        "clock_jitter": clock_jitter,
    }
    if isinstance(n_agents, int) and not isinstance(n_agents, bool):
        n_agents = [n_agents]
    validate_args(
        n_agents,
        device,
        seeds=seeds,
        steps=steps,
        render=render,
        record=record,
        baselines=baselines,
        env_seed=env_seed,
        live=live,
        live_port=live_port,
        live_max_clients=live_max_clients,
        **perturbation,
    )
    run_dir = Path(run_dir).resolve()
    cfg, algorithm, state = load_run(run_dir, device)
    notes: list[str] = []
    n_agents = _default_n(cfg, n_agents, notes)
    check_perturbation(perturbation, steps, n_agents)
    policies = check_n_agents(cfg, algorithm, n_agents, device)
    probe = build_env(cfg.task, cfg.observation, 1, seed=0, device=device)
    heuristic = _heuristic(probe, notes) if baselines else None
    options = {"n_agents": n_agents, "seeds": seeds, "steps": steps, "render": render, "record": record}
    options.update({"baselines": baselines, "env_seed": env_seed, "device": device, "perturbation": perturbation})
    changed = {k: v for k, v in perturbation.items() if v != PERTURBATIONS[k]}
    command = eval_command(run_dir, n_agents, seeds, steps, render, record, baselines, env_seed, changed)
    from contextlib import ExitStack

    with ExitStack() as stack:  # the live view (if asked for) serves every rollout below
        view = None
        if live:
            from scarlib.logging.live import LiveView

            view = stack.enter_context(LiveView(live_port, delta=float(cfg.task.delta), max_clients=live_max_clients))
            print(f"live view: in the Foxglove app, Open connection -> {view.url}", file=sys.stderr)

        def run(stage: Path | None) -> dict[str, Any]:
            return _evaluate(run_dir, stage, cfg, state, policies, options, heuristic, notes, command, probe, view)

        return run(None) if not write else _staged(run_dir, command, run)


def _default_n(cfg: Any, n_agents: Sequence[int] | None, notes: list[str]) -> list[int]:
    """The N to evaluate at: those asked, else ``DEFAULT_N`` for a shared policy and the run's own N for dtde."""
    if n_agents is not None:
        return [int(n) for n in n_agents]
    own_n = int(cfg.task.n_agents)
    if bool(cfg.mode.get("share_params", True)):
        return list(DEFAULT_N)
    notes.append(f"mode={cfg.mode.name} (one parameter set per agent): evaluated at its own n_agents={own_n}")
    return [own_n]


def _heuristic(probe: Any, notes: list[str]) -> str | None:
    """The heuristic baseline's description (checked on a first observation, before any work), or None."""
    fn, why = heuristic_of(probe)
    if fn is None:
        notes.append(f"no heuristic baseline: {why}")
        return None
    return why


def _staged(run_dir: Path, command: str, run: Any) -> dict[str, Any]:
    """``run(stage)`` under the run's lock in a fresh staging directory, committed into place as a whole."""
    with _run_lock(run_dir, command):
        stage = Path(tempfile.mkdtemp(prefix=f".eval-tmp-{os.getpid()}-", dir=run_dir))
        keep = False
        try:
            out = run(stage)
            try:
                commit(stage, run_dir, [Path(p).name for p in out["recordings"].values()])
            except EvalCommitError:
                keep = True  # it holds the previous evaluation now
                raise
        finally:
            if not keep:
                shutil.rmtree(stage, ignore_errors=True)  # only the directory this invocation created
    return out


def _evaluate(
    run_dir: Path,
    stage: Path | None,
    cfg,
    state: dict[str, Any],
    policies: dict[int, Any],
    options: dict[str, Any],
    heuristic: str | None,
    notes: list[str],
    command: str,
    probe,
    live=None,
) -> dict[str, Any]:
    """Per N: the policy's rollout (recorded under ``stage``, none if it is None) and the task's baselines; then
    the document of ``eval.json`` and, under ``stage``, its writers (JSON, plots, renders)."""
    seeds, steps, env_seed = options["seeds"], options["steps"], options["env_seed"]
    task_name, delta = str(cfg.task.name), float(cfg.task.delta)
    overrides = dict(probe.task.evaluation_overrides())
    results: list[dict[str, Any]] = []
    summary: dict[str, Any] = {}
    base: dict[str, Any] = {}
    mean_series: dict[str, dict[str, Any]] = {}
    recordings: dict[str, str] = {}

    perturbation = options["perturbation"]
    at = perturbation_step(perturbation)
    directions, main = probe.task.metric_directions(), probe.task.main_metric()

    def world(n: int, pert: dict[str, Any]):  # the evaluation world at N under these perturbation options
        churn, observation_cfg = perturbed_configs(cfg.task, cfg.observation, pert, n)

        def make_env():
            return build_env(
                cfg.task,
                observation_cfg,
                seeds,
                seed=env_seed,
                device=options["device"],
                memory=memory_size(cfg.model),
                n_agents=n,
                **{**overrides, **churn},
            )

        return make_env

    for n in options["n_agents"]:
        make_env = world(n, perturbation)

        rel = Path("recordings") / f"eval_n{n}.mcap"
        path = stage / rel if options["record"] and stage is not None else None
        meta = {"task": task_name, "n_agents": n, "seeds": seeds, "env_seed": env_seed, "steps": steps}
        meta.update({"run_dir": str(run_dir), "iteration": state["iteration"], "kind": "scarlib-eval"})
        with recorded(path, {**meta, "command": command}, delta=delta, steps=steps, live=live) as sink:
            env = make_env()
            series = series_to_numpy(rollout(policies[n], env, steps, sink))
        directions = env.task.metric_directions()  # a perturbed world also reports alive_fraction
        if path is not None:
            recordings[str(n)] = str(rel)
        last = finals(series)
        entries = _per_seed(n, last, series, seeds)
        summary[str(n)] = summarize(last)
        if at is not None:  # re-convergence of the main metric after the kill / the arrival, per seed
            reference = series_to_numpy(rollout(policies[n], world(n, unperturbed(perturbation))(), steps))[main]
            for entry, s in zip(entries, range(seeds), strict=True):
                found = resilience(series[main][:, s], reference[:, s], at)
                entry["resilience"] = {"metric": main, "step": at, **found}
            summary[str(n)]["resilience"] = {"metric": main, **summarize_resilience([e["resilience"] for e in entries])}
        results += entries
        mean_series[str(n)] = {"policy": mean_std_series(series)}
        if options["baselines"]:
            _add_baselines(base, mean_series[str(n)], n, baseline_rollouts(make_env, steps, heuristic, seed=env_seed))

    out: dict[str, Any] = {"task": task_name, "delta": delta, "steps": steps, "results": results, "summary": summary}
    if options["baselines"]:
        out["baselines"] = base
    out.update(_about(cfg, state, directions, results, options, recordings, notes, command))
    changed = {k: v for k, v in perturbation.items() if v != PERTURBATIONS[k]}
    if changed:  # what the evaluation world was put through (resilience; absent: the world as trained)
        out["perturbation"] = {**changed, "step": at, "main_metric": main}
        if at is not None:
            out["perturbation"]["reference"] = "the same policy and layouts without the kill / arrival"
    if stage is not None:
        write(stage, out, mean_series, render=options["render"], record=options["record"])
    return out


def _per_seed(n: int, last: dict[str, Any], series: dict[str, Any], seeds: int) -> list[dict[str, Any]]:
    """One ``results`` entry per seed: its final metrics and its per-step series."""
    entries = []
    for s in range(seeds):
        entry: dict[str, Any] = {"n_agents": n, "seed": s}
        entry.update({k: json_float(v[s]) for k, v in last.items()})
        entry["series"] = {k: listify(v[:, s]) for k, v in series.items()}
        entries.append(entry)
    return entries


def _add_baselines(base: dict[str, Any], mean_series: dict[str, Any], n: int, runs: dict[str, Any]) -> None:
    """The baselines' summaries and mean series at ``n`` into ``base`` (and beside the policy's series)."""
    for name, run in runs.items():
        ser = series_to_numpy(run.series)
        entry = base.setdefault(name, {"summary": {}, "mean_series": {}, "description": run.description})
        if run.note:
            entry["note"] = run.note
        entry["summary"][str(n)] = summarize(finals(ser))
        entry["mean_series"][str(n)] = mean_series[name] = mean_std_series(ser)


def _about(cfg, state, directions, results, options, recordings, notes, command) -> dict[str, Any]:
    """What ``eval.json`` says of the evaluation itself: the run, the metrics and their directions, the command."""
    return {
        "algorithm": str(cfg.algorithm.name),
        "mode": str(cfg.mode.name),
        "observation": str(cfg.observation.name),
        "train_n_agents": int(cfg.task.n_agents),
        "seeds": options["seeds"],
        "env_seed": options["env_seed"],
        "iteration": int(state["iteration"]),
        "k": int(cfg.task.k),
        # the task's metrics in its own order, then the episode's reward; each with its better direction
        "metrics": [k for k in (*directions, "reward_mean", "return") if k in results[0]],
        "metric_directions": {**directions, "reward_mean": 1, "return": 1},
        "recordings": recordings,
        "notes": notes,
        "command": command,
    }
