"""The body of ``scarlib-eval`` (a Hydra app, :func:`scarlib.cli.evaluate_main`): one run directory, or every run
of a sweep directory, through :func:`scarlib.evaluate.run.evaluate_run`."""

from __future__ import annotations

import os
import sys
import traceback
from pathlib import Path
from typing import Any, cast

from omegaconf import DictConfig, OmegaConf

from scarlib.stopping import interruption


def stale_stages(run_dir: str | Path) -> list[str]:
    """Temporary directories of other (running, or killed) evaluations in ``run_dir``: left alone."""
    try:
        return sorted(p.name for p in Path(run_dir).glob(".eval-tmp-*") if p.is_dir())
    except OSError:
        return []


def runs_of(path: str | Path) -> list[Path]:
    """``path`` itself when it is a run directory (it has ``checkpoints/``), else the run directories below it
    (a sweep: each job's directory); ``[path]`` when there are none (its evaluation then says what is missing)."""
    root = Path(path)
    if (root / "checkpoints").is_dir() or not root.is_dir():
        return [root]
    return sorted(p.parent.parent for p in root.glob("**/checkpoints/last.pt")) or [root]


def _one(args: dict[str, Any]) -> int:
    from scarlib.evaluate.run import evaluate_run
    from scarlib.runs.checkpoint import CheckpointError
    from scarlib.runs.rundir import RunDirectoryError

    for name in stale_stages(args["run_dir"]):
        print(
            f"note: {args['run_dir']}/{name} is another scarlib-eval's temporary directory (running, or killed "
            "before it finished); it is left alone: remove it if no evaluation is running",
            file=sys.stderr,
        )
    try:
        out = evaluate_run(**args)
    except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM under the entry point's signal policy (Terminated)
        why, code = interruption(err)
        print(f"{why}: nothing was changed (the previous evaluation, if any, is as it was)", file=sys.stderr)
        return code
    except RunDirectoryError as err:  # another process writes this run directory
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (ValueError, CheckpointError) as err:
        if os.environ.get("SCARLIB_TRACEBACK"):
            traceback.print_exc()
        print(f"error: {err}", file=sys.stderr)
        return 2 if isinstance(err, ValueError) else 3
    for n, s in out["summary"].items():
        parts = [f"{k}={s[k]['mean']:.4f}±{s[k]['std']:.4f}" for k in out["metrics"] if k in s]
        print(f"n_agents={n}: " + " ".join(parts))
    print(f"wrote {args['run_dir']}/eval/eval.json")
    return 0


def run(cfg: DictConfig) -> int:
    """Evaluate ``cfg.run_dir`` (or each run of a sweep directory); the exit code is the worst run's."""
    from scarlib.evaluate.run import validate_args

    args = cast(dict[str, Any], OmegaConf.to_container(cfg, resolve=True))  # a DictConfig gives a dict
    try:
        validate_args(**{k: v for k, v in args.items() if k != "run_dir"})
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    runs = runs_of(args["run_dir"])
    codes = []
    for run_dir in runs:
        if len(runs) > 1:
            print(f"== {run_dir}")
        codes.append(_one({**args, "run_dir": str(run_dir)}))
    if len(runs) > 1 and any(codes):
        failed = [str(r) for r, c in zip(runs, codes, strict=True) if c]
        print(f"error: {len(failed)} of {len(runs)} runs were not evaluated: {', '.join(failed)}", file=sys.stderr)
    return max(codes)
