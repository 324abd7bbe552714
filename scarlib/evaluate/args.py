"""What an evaluation is asked: the run it loads, the command that repeats it, and its arguments, checked before any
work starts (:func:`validate_args`, then each N against the task and the mode: :func:`check_n_agents`)."""

from __future__ import annotations

import json
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

from scarlib.algorithms.base import memory_size
from scarlib.config.build import build_algorithm, build_env, saved_config_mismatch
from scarlib.evaluate.rollout import EvalError
from scarlib.runs.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint
from scarlib.runs.provenance import git_commit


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
    mismatch = saved_config_mismatch(cfg)
    if mismatch:  # keys of another version of scarlib: refused before anything is built
        then, now = _trained_at(run_dir), git_commit()
        where = "" if now.startswith(then) else f" (trained by scarlib at commit {then}; this is {now[:12]})"
        raise CheckpointError(
            f"run_dir={run_dir}: its saved config does not build here{where}: {' | '.join(mismatch)}; evaluate it "
            "with the commit that trained it, or train it again"
        )
    env = build_env(cfg.task, cfg.observation, 1, seed=0, device=device, memory=memory_size(cfg.model))
    algorithm = build_algorithm(cfg, env)
    algorithm.load_state_dict(state["algorithm"])
    return cfg, algorithm, state


def _trained_at(run_dir: Path) -> str:
    """The git commit the run's ``summary.json`` records, else ``"unknown"``."""
    try:
        return str(json.loads((run_dir / "summary.json").read_text())["git_commit"])[:12]
    except (OSError, ValueError, KeyError, TypeError):
        return "unknown"


def eval_command(
    run_dir: Path,
    n_agents: Sequence[int],
    seeds: int,
    steps: int,
    render: bool,
    record: bool,
    baselines: bool,
    env_seed: int,
    perturbation: dict[str, Any] | None = None,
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
        *(f"{k}={'null' if v is None else v}" for k, v in (perturbation or {}).items()),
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
    from scarlib.evaluate.resilience import OPTIONS, check_perturbation

    check_perturbation({k: schema[k] for k in OPTIONS}, int(schema.steps))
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
