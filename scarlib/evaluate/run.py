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

Every argument is checked before any work starts (:func:`validate_args`, then each N against the task and the
mode). Outputs are written into a temporary directory ``<run_dir>/.eval-tmp-<pid>-<random>`` and moved into
place only once the whole evaluation succeeded (:func:`_commit`): a failed or interrupted evaluation leaves the
previous ``eval/`` and ``recordings/eval_n*.mcap`` as they were, consistent with each other.

Example::

    result = evaluate_run("outputs/runs/.../flocking_dqn_ctde", n_agents=[50, 100], seeds=16, steps=100)
    result["summary"]["50"]["nn_dist_mean"]["mean"]
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

from scarlib.config.build import build_algorithm, build_env
from scarlib.evaluate.rollout import (
    EvalError,
    baseline_rollouts,
    finals,
    heuristic_of,
    recorded,
    rollout,
    series_to_numpy,
)
from scarlib.runs.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint

DEFAULT_N = (50, 100, 200)


class EvalCommitError(OSError):
    """Moving a finished evaluation into place failed and could not be fully undone; the message says where
    the previous evaluation's files are."""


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


def _json_float(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


def _listify(values: np.ndarray) -> list[float | None]:
    return [_json_float(v) for v in values.tolist()]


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


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _list_text(values: Any) -> str:
    if isinstance(values, (list, tuple)):
        return "[" + ",".join(str(v) for v in values) + "]"
    return repr(values)


def validate_args(n_agents: Any = None, device: Any = "cpu", **options: Any) -> None:
    """Raise :class:`EvalError` (one line: the key, what it got, the allowed values) for the first bad argument.

    ``options`` (seeds, steps, ...) are checked against :class:`~scarlib.config.schema.EvalConfig`'s types and
    domains, as on the command line. Task- and mode-dependent checks of ``n_agents`` (``N > k``, a dtde policy's
    own N) come after the run is loaded, still before any work (:func:`check_n_agents`).
    """
    from scarlib.config.schema import EvalConfig, check_domains

    schema = OmegaConf.structured(EvalConfig)
    for key, value in options.items():
        if key not in schema:
            raise EvalError(f"{key} is not an evaluation option; allowed: {', '.join(schema)}")
        try:
            schema[key] = value
        except Exception:  # noqa: BLE001 - OmegaConf's validation errors have several types
            kind = OmegaConf.get_type(schema, key)
            allowed = "true, false" if kind is bool else f"a {getattr(kind, '__name__', kind)}"
            raise EvalError(f"{key}={value!r} is not valid; allowed values: {allowed}") from None
        if isinstance(value, bool) and OmegaConf.get_type(schema, key) is not bool:
            raise EvalError(f"{key}={value!r} is not valid; allowed values: an integer")
    try:
        check_domains(schema)
    except ValueError as err:
        raise EvalError(str(err)) from None
    if n_agents is not None:
        values = list(n_agents) if isinstance(n_agents, (list, tuple)) else None
        if not values or not all(_is_int(n) and n >= 1 for n in values):
            raise EvalError(
                f"n_agents={_list_text(n_agents)} is not valid; allowed values: a positive integer or a "
                "non-empty list of them, e.g. n_agents=[50,100,200]"
            )
        twice = sorted({n for n in values if values.count(n) > 1})
        if twice:
            raise EvalError(
                f"n_agents={_list_text(n_agents)} lists {', '.join(map(str, twice))} more than once; "
                "allowed values: distinct positive integers"
            )
    if not isinstance(device, str) or not (
        device == "cpu" or device == "cuda" or (device.startswith("cuda:") and device[5:].isdigit())
    ):
        raise EvalError(f"device={device!r} is not valid; allowed values: cpu, cuda, cuda:<index>")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise EvalError(f"device={device} is not available on this machine (no CUDA); allowed values: cpu")
        index = int(device[5:]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            raise EvalError(
                f"device={device} is not available: this machine has {torch.cuda.device_count()} CUDA "
                f"device(s); allowed values: cpu, cuda, cuda:0..cuda:{torch.cuda.device_count() - 1}"
            )


def check_n_agents(cfg, algorithm, n_agents: Sequence[int], device: str = "cpu") -> dict[int, Any]:
    """Each N against the task (``N > k`` and the task's own checks) and the mode (a dtde policy runs only at
    its own N), all before any work; returns the policy per N. Raises :class:`EvalError` (one line)."""
    own_n, k = int(cfg.task.n_agents), int(cfg.task.k)
    given = _list_text(list(n_agents))
    shared = bool(cfg.mode.get("share_params", True))
    policies = {}
    for n in n_agents:
        if not shared and n != own_n:
            raise EvalError(
                f"n_agents={given}: cannot evaluate at n_agents={n}: a mode={cfg.mode.name} policy has one "
                f"parameter set per agent and runs only at its own n_agents={own_n}; allowed values: [{own_n}]"
            )
        try:
            build_env(cfg.task, cfg.observation, 1, seed=0, device=device, n_agents=n)  # the task's own checks
        except ValueError as err:
            if n <= k:  # the usual reason: each agent needs k neighbours
                raise EvalError(
                    f"n_agents={given}: {n} is not valid for task={cfg.task.name} with k={k} neighbours per "
                    f"agent ({err}); allowed values: integers > {k}"
                ) from err
            raise EvalError(f"n_agents={given}: {n} is not valid for task={cfg.task.name}: {err}") from err
        try:
            policies[n] = algorithm.policy_for(n)
        except ValueError as err:
            raise EvalError(
                f"n_agents={given}: cannot evaluate at n_agents={n}: {err}; allowed values: [{own_n}]"
            ) from err
    return policies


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
) -> dict[str, Any]:
    """Evaluate the run's greedy policy; write ``eval/eval.json`` + plots (and recordings) when ``write``.

    All arguments are checked first (:class:`EvalError`); outputs replace the previous evaluation only when
    this one succeeded as a whole (see the module docstring).
    """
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
    )
    run_dir = Path(run_dir).resolve()
    cfg, algorithm, state = load_run(run_dir, device)
    own_n = int(cfg.task.n_agents)
    shared = bool(cfg.mode.get("share_params", True))
    notes: list[str] = []
    if n_agents is None:
        n_agents = list(DEFAULT_N) if shared else [own_n]
        if not shared:
            notes.append(f"mode={cfg.mode.name} (one parameter set per agent): evaluated at its own n_agents={own_n}")
    n_agents = [int(n) for n in n_agents]
    policies = check_n_agents(cfg, algorithm, n_agents, device)

    probe = build_env(cfg.task, cfg.observation, 1, seed=0, device=device)
    heuristic = None  # the heuristic baseline's description; None: no heuristic baseline
    if baselines:
        fn, why = heuristic_of(probe)  # checked on a first observation, before any work starts
        if fn is None:
            notes.append(f"no heuristic baseline: {why}")
        else:
            heuristic = why
    options = {"n_agents": n_agents, "seeds": seeds, "steps": steps, "render": render, "record": record}
    options.update({"baselines": baselines, "env_seed": env_seed, "device": device})
    command = eval_command(run_dir, n_agents, seeds, steps, render, record, baselines, env_seed)
    from contextlib import ExitStack

    with ExitStack() as stack:  # the live view (if asked for) serves every rollout below
        view = None
        if live:
            from scarlib.logging.live import LiveView

            view = stack.enter_context(LiveView(live_port, delta=float(cfg.task.delta), max_clients=live_max_clients))
            print(f"live view: in the Foxglove app, Open connection -> {view.url}", file=sys.stderr)

        def run(stage: Path | None) -> dict[str, Any]:
            return _evaluate(run_dir, stage, cfg, state, policies, options, heuristic, notes, command, probe, view)

        if not write:
            return run(None)
        with _run_lock(run_dir, command):
            stage = Path(tempfile.mkdtemp(prefix=f".eval-tmp-{os.getpid()}-", dir=run_dir))
            keep = False
            try:
                out = run(stage)
                try:
                    _commit(stage, run_dir, [Path(p).name for p in out["recordings"].values()])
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

    for n in options["n_agents"]:

        def make_env(n: int = n):
            return build_env(
                cfg.task, cfg.observation, seeds, seed=env_seed, device=options["device"], n_agents=n, **overrides
            )

        rel = Path("recordings") / f"eval_n{n}.mcap"
        path = stage / rel if options["record"] and stage is not None else None
        meta = {"task": task_name, "n_agents": n, "seeds": seeds, "env_seed": env_seed, "steps": steps}
        meta.update({"run_dir": str(run_dir), "iteration": state["iteration"], "kind": "scarlib-eval"})
        with recorded(path, {**meta, "command": command}, delta=delta, steps=steps, live=live) as sink:
            series = series_to_numpy(rollout(policies[n], make_env(), steps, sink))
        if path is not None:
            recordings[str(n)] = str(rel)
        last = finals(series)
        for s in range(seeds):
            entry: dict[str, Any] = {"n_agents": n, "seed": s}
            entry.update({k: _json_float(v[s]) for k, v in last.items()})
            entry["series"] = {k: _listify(v[:, s]) for k, v in series.items()}
            results.append(entry)
        summary[str(n)] = summarize(last)
        mean_series[str(n)] = {"policy": _mean_std_series(series)}
        if options["baselines"]:
            for name, run in baseline_rollouts(make_env, steps, heuristic).items():
                ser = series_to_numpy(run.series)
                entry = base.setdefault(name, {"summary": {}, "mean_series": {}, "description": run.description})
                if run.note:
                    entry["note"] = run.note
                entry["summary"][str(n)] = summarize(finals(ser))
                entry["mean_series"][str(n)] = mean_series[str(n)][name] = _mean_std_series(ser)

    out: dict[str, Any] = {"task": task_name, "delta": delta, "steps": steps, "results": results, "summary": summary}
    if options["baselines"]:
        out["baselines"] = base
    directions = probe.task.metric_directions()
    out.update(
        {
            "algorithm": str(cfg.algorithm.name),
            "mode": str(cfg.mode.name),
            "observation": str(cfg.observation.name),
            "train_n_agents": int(cfg.task.n_agents),
            "seeds": seeds,
            "env_seed": env_seed,
            "iteration": int(state["iteration"]),
            "k": int(cfg.task.k),
            # the task's metrics in its own order, then the episode's reward; each with its better direction
            "metrics": [k for k in (*directions, "reward_mean", "return") if k in results[0]],
            "metric_directions": {**directions, "reward_mean": 1, "return": 1},
            "recordings": recordings,
            "notes": notes,
            "command": command,
        }
    )
    if stage is not None:
        _write(stage, out, mean_series, render=options["render"], record=options["record"])
    return out


def _write(stage: Path, out: dict[str, Any], mean_series: dict[str, Any], render: bool, record: bool) -> None:
    """The writers of an evaluation, under ``stage``: per-N plots, renders of the recordings, ``eval.json``."""
    from scarlib.report.plots import plot_eval

    eval_dir = stage / "eval"
    eval_dir.mkdir(parents=True, exist_ok=True)
    out["plots"] = [str(p.relative_to(stage)) for p in plot_eval(out, mean_series, eval_dir)]
    if render and record:
        from scarlib.logging.render import render_recording

        out["renders"] = {}
        for n_key, rec in out["recordings"].items():
            paths = render_recording(stage / rec, eval_dir, env=0)
            out["renders"][n_key] = {k: str(Path(p).relative_to(stage)) for k, p in paths.items()}
    elif render:
        out["notes"].append("render=true needs record=true (renders are made from the recordings); skipped")
    (eval_dir / "eval.json").write_text(json.dumps(out, indent=1, allow_nan=False))


def _commit(stage: Path, run_dir: Path, recording_names: Sequence[str]) -> None:
    """Move a finished evaluation from ``stage`` into ``run_dir``, keeping the previous one until then.

    The previous ``eval/`` and the recordings about to be replaced are first moved into ``stage/previous``;
    then the new recordings and the new ``eval/`` are renamed into place (renames within one file system).
    If any step fails, every move is undone. Only a kill in the middle of these few renames can leave
    ``eval/`` missing, and then the previous evaluation is still whole in ``stage/previous``.
    """
    backup = stage / "previous"
    (backup / "recordings").mkdir(parents=True)
    recordings = run_dir / "recordings"
    made_recordings = False
    moves: list[tuple[Path, Path]] = []

    def move(src: Path, dst: Path) -> None:
        os.rename(src, dst)
        moves.append((src, dst))

    try:
        if recording_names and not recordings.is_dir():
            recordings.mkdir()
            made_recordings = True
        if (run_dir / "eval").exists():
            move(run_dir / "eval", backup / "eval")
        for name in recording_names:
            if (recordings / name).exists():
                move(recordings / name, backup / "recordings" / name)
            move(stage / "recordings" / name, recordings / name)
        move(stage / "eval", run_dir / "eval")
    except BaseException as err:
        stuck = []
        for src, dst in reversed(moves):
            try:
                os.rename(dst, src)
            except OSError:
                stuck.append(f"{dst} (belongs at {src})")
        if made_recordings:
            try:
                recordings.rmdir()
            except OSError:
                pass
        if stuck:
            raise EvalCommitError(
                f"writing the evaluation failed ({err}) and could not be fully undone; nothing was deleted: "
                f"move back by hand {'; '.join(stuck)}"
            ) from err
        raise


def _mean_std_series(series: dict[str, np.ndarray]) -> dict[str, dict[str, list[float | None]]]:
    """Per metric: mean and std over seeds of each step (for plots)."""
    out = {}
    for k, v in series.items():
        std = np.std(v, axis=1, ddof=1) if v.shape[1] > 1 else np.zeros(v.shape[0])
        out[k] = {"mean": _listify(np.mean(v, axis=1)), "std": _listify(std)}
    return out
