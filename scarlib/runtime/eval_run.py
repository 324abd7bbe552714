"""Evaluate a trained run directory: greedy policy at several N, many seeds, baselines, plots, recordings.

One batched environment per N holds all seeds (``num_envs = seeds``): env ``i`` of the batch is seed ``i``.
Its generator is seeded with ``env_seed`` (fixed), so the same arguments give the same layouts and numbers.
Note that the layouts of one N are drawn for the whole batch at once, so seed ``i``'s layout depends on
``seeds`` too.

Baselines (``baselines=true``):

- ``random``: uniformly random actions (``RandomPolicy`` of :mod:`scarlib.runtime.evaluation`).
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

import inspect
import json
import math
import os
import shlex
import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

from scarlib.runtime.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint
from scarlib.runtime.config import build_algorithm, build_env, upgrade_config
from scarlib.runtime.evaluation import RandomPolicy, rollout

DEFAULT_N = (50, 100, 200)


class EvalError(ValueError):
    """An evaluation request that cannot be honoured (bad argument, N not supported by the policy, ...)."""


class EvalCommitError(OSError):
    """Moving a finished evaluation into place failed and could not be fully undone; the message says where
    the previous evaluation's files are."""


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


class _HeuristicPolicy:
    """The task's scripted policy: ``actions = task.heuristic_actions(observation)`` (the heuristic baseline)."""

    def __init__(self, task) -> None:
        self.task = task

    def __call__(self, td):
        td = td.clone(False)
        obs = td.get(("agents", "observation"))
        actions = _checked_heuristic(self.task, self.task.heuristic_actions(obs), obs)
        td.set(("agents", "action"), actions)
        return td


def _checked_heuristic(task, actions: Any, obs: torch.Tensor) -> torch.Tensor:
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
    _checked_heuristic(task, actions, obs)
    doc = inspect.getdoc(fn) or ""
    first = doc.strip().splitlines()[0].strip() if doc.strip() else ""
    return fn, first or f"the scripted heuristic of task={task.name} ({type(task).__name__}.heuristic_actions)"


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
    cfg = upgrade_config(OmegaConf.create(state["config"]))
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

    ``options`` (seeds, steps, ...) are checked against :class:`~scarlib.runtime.schema.EvalConfig`'s types and
    domains, as on the command line. Task- and mode-dependent checks of ``n_agents`` (``N > k``, a dtde policy's
    own N) come after the run is loaded, still before any work (:func:`check_n_agents`).
    """
    from scarlib.runtime.schema import EvalConfig, check_domains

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
        from scarlib.runtime.rundir import RunLock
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
    overrides = dict(probe.task.evaluation_overrides())
    stay = probe.task.stay_action()
    heuristic_description = ""  # empty: no heuristic baseline
    if baselines:
        heuristic, why = heuristic_of(probe)
        if heuristic is None:
            notes.append(f"no heuristic baseline: {why}")
        else:
            heuristic_description = why
    command = eval_command(run_dir, n_agents, seeds, steps, render, record, baselines, env_seed)
    from contextlib import ExitStack

    with ExitStack() as stack:  # the live view (if asked for) serves every rollout below
        view = None
        if live:
            from scarlib.logging.live import LiveView

            view = stack.enter_context(LiveView(live_port, delta=float(cfg.task.delta)))
            print(f"live view: in the Foxglove app, Open connection -> {view.url}", file=sys.stderr)

        def run(stage: Path | None) -> dict[str, Any]:
            return _evaluate(
                run_dir,
                stage,
                cfg,
                state,
                policies,
                n_agents,
                seeds,
                steps,
                render,
                record,
                baselines,
                env_seed,
                device,
                overrides,
                stay,
                heuristic_description,
                notes,
                command,
                probe,
                live=view,
            )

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
    n_agents: list[int],
    seeds: int,
    steps: int,
    render: bool,
    record: bool,
    baselines: bool,
    env_seed: int,
    device: str,
    overrides: dict[str, Any],
    stay: int | None,
    heuristic_description: str,
    notes: list[str],
    command: str,
    probe,
    live=None,
) -> dict[str, Any]:
    """The evaluation itself; files go under ``stage`` (laid out as the run directory), none if it is None."""
    task_name, delta = str(cfg.task.name), float(cfg.task.delta)
    results: list[dict[str, Any]] = []
    summary: dict[str, Any] = {}
    base: dict[str, Any] = {}
    mean_series: dict[str, dict[str, Any]] = {}
    recordings: dict[str, str] = {}
    renders: dict[str, dict[str, str]] = {}

    def make_env(n: int):
        return build_env(cfg.task, cfg.observation, seeds, seed=env_seed, device=device, n_agents=n, **overrides)

    for n in n_agents:
        env = make_env(n)
        recorder = None
        if record and stage is not None:
            from scarlib.logging.mcap_recorder import McapRecorder

            rel = Path("recordings") / f"eval_n{n}.mcap"
            meta = {
                "task": task_name,
                "n_agents": n,
                "seeds": seeds,
                "env_seed": env_seed,
                "steps": steps,
                "run_dir": str(run_dir),
                "iteration": state["iteration"],
                "kind": "scarlib-eval",
                "command": command,
            }
            recorder = McapRecorder(stage / rel, meta, delta=delta, expected_steps=steps + 1, live=live)
            recordings[str(n)] = str(rel)
        try:
            series = _series_to_numpy(rollout(policies[n], env, steps, recorder if recorder is not None else live))
        finally:
            if recorder is not None:
                recorder.close()  # marked incomplete when the rollout raised
        finals = _finals(series)
        for s in range(seeds):
            entry: dict[str, Any] = {"n_agents": n, "seed": s}
            entry.update({k: _json_float(v[s]) for k, v in finals.items()})
            entry["series"] = {k: _listify(v[:, s]) for k, v in series.items()}
            results.append(entry)
        summary[str(n)] = summarize(finals)
        mean_series[str(n)] = {"policy": _mean_std_series(series)}

        if baselines:
            random_env = make_env(n)
            runs = {"random": _series_to_numpy(rollout(RandomPolicy(random_env), random_env, steps))}
            if stay is not None:
                runs["stand_still"] = _series_to_numpy(rollout(_ConstantPolicy(stay), make_env(n), steps))
            else:
                runs["stand_still"] = _series_to_numpy(_frozen_rollout(make_env(n), steps))
            if heuristic_description:
                h_env = make_env(n)
                runs["heuristic"] = _series_to_numpy(rollout(_HeuristicPolicy(h_env.task), h_env, steps))
            for name, ser in runs.items():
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
        if "heuristic" in base:
            base["heuristic"]["description"] = heuristic_description

    out: dict[str, Any] = {
        "task": task_name,
        "delta": delta,
        "steps": steps,
        "results": results,
        "summary": summary,
    }
    if baselines:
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
        eval_dir = stage / "eval"
        eval_dir.mkdir(parents=True, exist_ok=True)
        from scarlib.report.plots import plot_eval

        out["plots"] = [str(p.relative_to(stage)) for p in plot_eval(out, mean_series, eval_dir)]
        if render and record:
            from scarlib.logging.render import render_recording

            for n_key, rec in recordings.items():
                paths = render_recording(stage / rec, eval_dir, env=0)
                renders[n_key] = {k: str(Path(p).relative_to(stage)) for k, p in paths.items()}
            out["renders"] = renders
        elif render:
            out["notes"].append("render=true needs record=true (renders are made from the recordings); skipped")
        (eval_dir / "eval.json").write_text(json.dumps(out, indent=1, allow_nan=False))
    return out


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
