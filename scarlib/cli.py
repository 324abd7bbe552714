"""Console entry points (thin): each parses its arguments and calls into ``scarlib.runtime``."""

from __future__ import annotations

import os
import shutil
import sys
import traceback
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from scarlib.runtime.schema import register_configs

register_configs()


def _fail(message: str, code: int = 2) -> None:
    if os.environ.get("SCARLIB_TRACEBACK"):
        traceback.print_exc()
    print(f"error: {message}", file=sys.stderr)
    sys.exit(code)


def _remove_if_empty_run(run_dir: Path) -> None:
    """A run that failed validation leaves no directory behind (only Hydra's own files were there)."""
    if run_dir.is_dir() and not (run_dir / "metrics.csv").exists() and not (run_dir / "checkpoints").exists():
        shutil.rmtree(run_dir, ignore_errors=True)


@hydra.main(version_base=None, config_path="pkg://scarlib.conf", config_name="config")
def _train(cfg: DictConfig) -> float | None:
    from scarlib.runtime.checkpoint import CheckpointError
    from scarlib.runtime.trainer import NumericError, Trainer, command_line

    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    command = command_line(list(hc.overrides.task))
    try:
        if cfg.resume:  # continue the checkpoint's own run, in its own directory, with its config
            from omegaconf import OmegaConf

            from scarlib.runtime.checkpoint import load_checkpoint, resolve_checkpoint

            state = load_checkpoint(cfg.resume)
            _remove_if_empty_run(run_dir)
            resume = str(resolve_checkpoint(cfg.resume))
            run_dir = Path(resume).parent.parent
            cfg = OmegaConf.create(state["config"])
            command = state.get("command", command)
            del state
            cfg.resume = None
        else:
            resume = None
        trainer = Trainer(cfg, run_dir, command=command)
    except (ValueError, CheckpointError) as err:
        _remove_if_empty_run(run_dir)
        _fail(str(err))
    try:
        summary = trainer.run(resume=resume)
    except (CheckpointError, NumericError) as err:
        _fail(str(err), code=3)
    print(f"run directory: {run_dir}")
    final = summary["final"]
    return final.get("reward_mean")


def train() -> None:
    """``scarlib-train [overrides]``: train one experiment (or a sweep with ``-m``)."""
    _train()


def evaluate() -> None:
    """``scarlib-eval run_dir=PATH [n_agents=[50,100,200]] [seeds=16] [steps=100] [render=false]``."""
    from scarlib.runtime.eval_cli import main

    sys.exit(main(sys.argv[1:]))


def report() -> None:
    """``scarlib-report path=PATH``."""
    from scarlib.report.cli import main

    sys.exit(main(sys.argv[1:]))


def bench() -> None:
    """``scarlib-bench {aggregate,env,train} [options] [--json]``."""
    from scarlib.runtime.bench import main

    sys.exit(main(sys.argv[1:]))
