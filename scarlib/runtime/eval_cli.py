"""``scarlib-eval run_dir=PATH [n_agents=[50,100,200]] [seeds=16] [steps=100] [render=false] [record=true]
[baselines=true] [env_seed=0] [device=cpu]``: a thin shell over
:func:`scarlib.runtime.eval_run.evaluate_run`."""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from scarlib.runtime.eval_run import DEFAULTS, validate_args

USAGE = (
    "usage: scarlib-eval run_dir=PATH [n_agents=[50,100,200]] [seeds=16] [steps=100] [render=false] "
    "[record=true] [baselines=true] [env_seed=0] [device=cpu]"
)


class UsageError(ValueError):
    pass


_TRUE, _FALSE = ("true", "1", "yes"), ("false", "0", "no")


def _bool(value: Any) -> Any:
    """``"yes"``/``"no"``/... → bool; anything else is left for :func:`validate_args` to refuse."""
    if isinstance(value, str) and value.lower() in (*_TRUE, *_FALSE):
        return value.lower() in _TRUE
    return value


def parse_args(argv: Sequence[str]) -> dict[str, Any]:
    """Hydra-style ``key=value`` arguments (OmegaConf dotlist) → keyword arguments of ``evaluate_run``.

    Raises :class:`UsageError` for malformed or unknown arguments, and
    :class:`~scarlib.runtime.eval_run.EvalError` (one line naming the key and the allowed values) for a bad
    value; both before anything is loaded or written.
    """
    bad = [a for a in argv if "=" not in a or a.startswith("-")]
    if bad:
        raise UsageError(
            f"arguments must be key=value (got {' '.join(bad)}); allowed keys: {', '.join(DEFAULTS)}"
        )
    try:
        given = OmegaConf.to_container(OmegaConf.from_dotlist(list(argv)), resolve=True)
    except Exception as err:  # noqa: BLE001 - OmegaConf grammar errors have many types
        raise UsageError(f"cannot parse arguments: {err}") from err
    unknown = sorted(set(given) - set(DEFAULTS))
    if unknown:
        raise UsageError(f"unknown key(s): {', '.join(unknown)}; allowed keys: {', '.join(DEFAULTS)}")
    args = {**DEFAULTS, **given}
    if args["run_dir"] in (None, ""):
        raise UsageError("run_dir=PATH is required (a run directory holding checkpoints/last.pt)")
    args["run_dir"] = str(args["run_dir"])
    n = args["n_agents"]
    if isinstance(n, int) and not isinstance(n, bool):
        args["n_agents"] = [n]
    for key in ("render", "record", "baselines", "live"):
        args[key] = _bool(args[key])
    validate_args(**{k: v for k, v in args.items() if k != "run_dir"})
    return args


def stale_stages(run_dir: str) -> list[str]:
    """Temporary directories of other (running, or killed) evaluations in ``run_dir``: left alone."""
    try:
        return sorted(p.name for p in Path(run_dir).glob(".eval-tmp-*") if p.is_dir())
    except OSError:
        return []


def main(argv: Sequence[str]) -> int:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        return 0
    from scarlib.runtime.checkpoint import CheckpointError

    try:
        from scarlib.runtime.rundir import RunDirectoryError
    except ImportError:  # pragma: no cover - a runtime without run-directory locks
        RunDirectoryError = CheckpointError  # noqa: N806 - caught below already

    try:
        args = parse_args(argv)
        from scarlib.runtime.cpu import configure_cpu
        from scarlib.runtime.eval_run import evaluate_run

        configure_cpu()  # like training: one torch thread per core, freed activation memory reused

        for name in stale_stages(args["run_dir"]):
            print(
                f"note: {args['run_dir']}/{name} is another scarlib-eval's temporary directory (running, or "
                "killed before it finished); it is left alone: remove it if no evaluation is running",
                file=sys.stderr,
            )
        out = evaluate_run(**args)
    except UsageError as err:
        print(f"error: {err}\n{USAGE}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: nothing was changed (the previous evaluation, if any, is as it was)", file=sys.stderr)
        return 130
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
