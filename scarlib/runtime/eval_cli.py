"""``scarlib-eval run_dir=PATH [n_agents=[50,100,200]] [seeds=16] [steps=100] [render=false] [record=true]
[baselines=true] [env_seed=0] [device=cpu]``: a thin shell over
:func:`scarlib.runtime.eval_run.evaluate_run`."""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Sequence
from typing import Any

from omegaconf import OmegaConf

from scarlib.runtime.eval_run import DEFAULTS

USAGE = (
    "usage: scarlib-eval run_dir=PATH [n_agents=[50,100,200]] [seeds=16] [steps=100] [render=false] "
    "[record=true] [baselines=true] [env_seed=0] [device=cpu]"
)


class UsageError(ValueError):
    pass


def _bool(key: str, value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
        return value.lower() in ("true", "1", "yes")
    raise UsageError(f"{key}={value!r} is not valid; allowed values: true, false")


def _int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise UsageError(f"{key}={value!r} must be an integer")
    return value


def parse_args(argv: Sequence[str]) -> dict[str, Any]:
    """Hydra-style ``key=value`` arguments (OmegaConf dotlist) → keyword arguments of ``evaluate_run``."""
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
    if n is not None:
        n = [n] if isinstance(n, int) and not isinstance(n, bool) else n
        if not isinstance(n, list) or not n or not all(isinstance(x, int) and x > 0 for x in n):
            raise UsageError(
                f"n_agents={args['n_agents']!r} must be a positive integer or a list of them, "
                "e.g. n_agents=[50,100,200]"
            )
        args["n_agents"] = n
    for key in ("seeds", "steps", "env_seed"):
        args[key] = _int(key, args[key])
    for key in ("render", "record", "baselines"):
        args[key] = _bool(key, args[key])
    args["device"] = str(args["device"])
    return args


def main(argv: Sequence[str]) -> int:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        return 0
    from scarlib.runtime.checkpoint import CheckpointError

    try:
        args = parse_args(argv)
        from scarlib.runtime.cpu import configure_cpu
        from scarlib.runtime.eval_run import evaluate_run

        configure_cpu()  # like training: one torch thread per core, freed activation memory reused

        out = evaluate_run(**args)
    except UsageError as err:
        print(f"error: {err}\n{USAGE}", file=sys.stderr)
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
