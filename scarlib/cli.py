"""Console entry points (thin): each parses its arguments and calls into the library (``scarlib.train``,
``scarlib.evaluate``, ``scarlib.report``, ``scarlib.commands``).

The entry points, and only they, apply the process-wide settings of :mod:`scarlib.process`: torch threads
and the allocator policy, and (``scarlib-train``, ``scarlib-eval``) the signal policy: SIGTERM and Ctrl-C stop the
command at its next stop point with one line and exit code 143 or 130; a training run stays resumable from its
last checkpoint, an evaluation leaves the previous one as it was.

``scarlib-train`` guards run directories through a Hydra callback (:class:`RunDirectoryGuard`), which runs
before Hydra writes anything: it validates the configuration, refuses a directory that already holds a run,
sends a resume to the checkpoint's own directory, and records what existed so that a failed command removes
only what it created itself.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
import traceback
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from scarlib.config.schema import register_configs

register_configs()

#: What the run directory held before this invocation (set by the guard, single runs only).
_OWNERSHIP: Any = None


def _fail(message: str, code: int = 2) -> None:
    if os.environ.get("SCARLIB_TRACEBACK"):
        traceback.print_exc()
    print(f"error: {message}", file=sys.stderr)
    sys.exit(code)


def _interruptible(main: Any, signal_policy: bool = True) -> None:
    """Exit with ``main()``'s code (after applying the signal policy of commands that have stop points: training
    and evaluation); an interruption ends with one line."""
    from scarlib.process import terminate_as_interrupt
    from scarlib.stopping import interruption

    if signal_policy:
        terminate_as_interrupt()
    try:
        code = main()
    except KeyboardInterrupt as err:
        why, code = interruption(err)
        print(f"error: {why}", file=sys.stderr)
    sys.exit(code)


def _task_config(config: DictConfig) -> DictConfig:
    """The job's config without Hydra's own node (what the task function receives)."""
    return OmegaConf.masked_copy(config, [str(k) for k in config if k != "hydra"])


def _resume_overrides(overrides: list[str], config: DictConfig) -> dict[str, Any]:
    """The keys a resume may change, from the command line; anything else is refused naming the allowed keys."""
    from scarlib.train.trainer import RESUMABLE_KEYS

    out: dict[str, Any] = {}
    for override in overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        if key == "resume" or key.startswith("hydra."):
            continue
        if key not in RESUMABLE_KEYS:
            raise ValueError(
                f"{key} cannot change when resuming (the run's own config is used); "
                f"allowed with resume=: {list(RESUMABLE_KEYS)}"
            )
        out[key] = OmegaConf.select(config, key)
    return out


def refuse_existing_run(run_dir: Path) -> None:
    """A ``ValueError`` saying what to do when ``run_dir`` already holds a run."""
    from scarlib.runs.rundir import existing_run_markers, restartable

    markers = existing_run_markers(run_dir)
    if markers:
        again = (
            f"It stopped before its first checkpoint: start it again in place (iteration 1, its own config) "
            f"with resume={run_dir}"
            if restartable(run_dir)
            else f"Continue it with resume={run_dir}"
        )
        raise ValueError(
            f"run directory {run_dir} already holds a run ({', '.join(markers)}); nothing was changed. "
            f"{again}, or choose another hydra.run.dir"
        )


class RunDirectoryGuard(Callback):
    """Hydra callback of ``scarlib-train``: checks before Hydra creates or writes the run directory.

    A single run takes the run directory's lock here, before Hydra writes ``.hydra/``: of two commands started at
    once on one directory, the refused one writes nothing, so the run's record describes the process that trains.
    """

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        global _OWNERSHIP
        from scarlib.config.build import validate_config
        from scarlib.runs.checkpoint import CheckpointError, run_directory_of
        from scarlib.runs.rundir import Ownership, RunDirectoryError, RunLock, command_line, restartable

        try:
            if config.resume:
                if restartable(Path(str(config.resume))):  # stopped before its first checkpoint: start it again
                    run_dir = Path(str(config.resume))
                else:
                    run_dir = run_directory_of(config.resume)
                _resume_overrides(list(config.hydra.overrides.task), config)
                with read_write(config.hydra), open_dict(config.hydra):
                    config.hydra.run.dir = str(run_dir)  # the run's own directory ...
                    config.hydra.output_subdir = None  # ... whose .hydra/ keeps the original config
                return
            t = config.trainer
            if t.collector_backend == "ray" and t.ray_address is None and not os.environ.get("RAY_ADDRESS"):
                from scarlib.train.loopback_ray import prepare_loopback_ray

                prepare_loopback_ray()  # process-wide, before anything imports ray
            validate_config(_task_config(config))
            run_dir = Path(str(config.hydra.run.dir))
            ownership = Ownership.before(run_dir)
            refuse_existing_run(run_dir)  # before the lock: a refusal writes nothing
            # held until the process exits (the trainer takes it again); never undone on a refusal, since another
            # process may hold it
            RunLock(run_dir, command=command_line(list(config.hydra.overrides.task))).acquire()
            refuse_existing_run(run_dir)  # one that started and finished between the two checks
            _OWNERSHIP = ownership
        except (ValueError, CheckpointError, RunDirectoryError) as err:
            _fail(str(err))

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        if config.resume:
            _fail("resume= continues one run directory; run it without -m, once per run directory")
        sweep_dir = Path(str(config.hydra.sweep.dir))
        if (sweep_dir / "multirun.yaml").exists():
            _fail(
                f"sweep directory {sweep_dir} already holds a sweep (multirun.yaml); nothing was changed. "
                "Choose another hydra.sweep.dir"
            )
        self._started = time.time()

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        started = getattr(self, "_started", 0.0)
        failed = sorted(p.parent for p in sweep_dir.glob("*/failure.json") if p.stat().st_mtime >= started - 1)
        if failed:
            listing = "\n".join(f"  {p}: {json.loads((p / 'failure.json').read_text())['error']}" for p in failed)
            print(
                f"error: {len(failed)} job(s) of the sweep failed (each has failure.json):\n{listing}", file=sys.stderr
            )
            sys.exit(1)


class _Job:
    """One training job (a single run, or one job of a sweep) and how its failures are reported."""

    def __init__(self) -> None:
        from scarlib.runs.rundir import command_line

        hc = HydraConfig.get()
        self.overrides = list(hc.overrides.task)
        self.run_dir = Path(hc.runtime.output_dir)
        self.sweep = hc.mode == RunMode.MULTIRUN
        self.num = hc.job.num if self.sweep else None  # set in sweeps only
        self.log_name = f"{hc.job.name}.log"
        self.command = command_line(self.overrides)

    def failed(self, err: BaseException, code: int, written_by_trainer: bool) -> None:
        """One line; in a sweep the job's failure.json and the sweep goes on (it exits non-zero at its end); a
        single run removes what this command created when the trainer wrote nothing."""
        from scarlib.runs.rundir import LOCK_NAME, write_failure

        if self.sweep:
            if not written_by_trainer:
                kept = "no checkpoint was written (the job failed before training)"
                write_failure(self.run_dir, err, 0, kept, self.command)
            print(f"error: job {self.num} ({' '.join(self.overrides)}): {err}", file=sys.stderr)
            return
        if not written_by_trainer and _OWNERSHIP is not None:
            _OWNERSHIP.remove_created([".hydra", self.log_name, LOCK_NAME])
        _fail(str(err), code)


def _make_trainer(cfg: DictConfig, job: _Job) -> Any:
    """A new run's trainer, a resumed one's, or one that restarts a run killed before its first checkpoint."""
    from scarlib.runs.rundir import restartable
    from scarlib.train.trainer import Trainer

    if cfg.resume and restartable(Path(str(cfg.resume))):
        return Trainer.restart(cfg.resume, _resume_overrides(job.overrides, cfg))
    if cfg.resume:
        return Trainer.from_checkpoint(cfg.resume, _resume_overrides(job.overrides, cfg))
    return Trainer(cfg, job.run_dir, command=job.command)


@hydra.main(version_base=None, config_path="pkg://scarlib.conf", config_name="config")
def _train(cfg: DictConfig) -> float | None:
    _plain_logging()  # here, once Hydra has composed the config: --help, --cfg and a typo need no torchrl
    from scarlib.process import configure_cpu
    from scarlib.runs.checkpoint import CheckpointError
    from scarlib.stopping import exits_at_once

    job = _Job()
    try:
        with exits_at_once(lambda why: f"{why} while building the run; start it with resume={job.run_dir}"):
            trainer = _make_trainer(cfg, job)  # no worker process yet: a signal ends it at once, no unwinding
    except (ValueError, CheckpointError) as err:
        job.failed(err, 2, written_by_trainer=False)
        return None
    except MemoryError as err:
        job.failed(MemoryError(f"out of memory while building the run ({err}); lower the sizes"), 3, False)
        return None
    except Exception as err:  # unexpected (a bug): one line; SCARLIB_TRACEBACK=1 shows where
        job.failed(RuntimeError(f"{type(err).__name__} while building the run: {err}"), 1, written_by_trainer=False)
        return None
    configure_cpu(trainer.cfg.threads)  # process-wide, so set here (a resume: the run's own setting)
    return _run(trainer, job)


def _run(trainer: Any, job: _Job) -> float | None:
    """Train; every way it can end is one line (and failure.json, written by the trainer)."""
    from scarlib.runs.checkpoint import CheckpointError, StorageError
    from scarlib.runs.rundir import RunDirectoryError
    from scarlib.stopping import exits_at_once, interruption
    from scarlib.train.collection import collects_in_process
    from scarlib.train.collector_state import CollectorStateError
    from scarlib.train.trainer import CollectorError, NumericError, RunFinished

    def line(why: str) -> str:
        return f"{why} after iteration {trainer.iteration}; {trainer.kept()}; continue with resume={job.run_dir}"

    def stopped(why: str) -> str:
        return f"job {job.num}: {line(why)}; the sweep stops" if job.sweep else line(why)

    # outside the training loop's stop points a signal ends the process at once, with no unwinding through library
    # code; not with collector workers or a Ray cluster of the run's own, which only the unwinding stops
    try:
        with exits_at_once(stopped if collects_in_process(trainer.cfg.trainer) else None):
            summary = trainer.run()
    except KeyboardInterrupt as err:  # Ctrl-C or SIGTERM: the run directory stays as the last checkpoint left it
        why, code = interruption(err)
        if job.sweep:
            print(f"error: {stopped(why)}", file=sys.stderr)
            raise
        _fail(line(why), code)
        return None
    except RunFinished as done:
        print(str(done), file=sys.stderr)
        return None
    except RunDirectoryError as err:
        job.failed(err, 2, written_by_trainer=True)
        return None
    except (CheckpointError, NumericError, StorageError, CollectorStateError, CollectorError) as err:
        job.failed(err, 3, written_by_trainer=True)
        return None
    except Exception as err:  # unexpected (a bug): one line and failure.json; SCARLIB_TRACEBACK=1 shows where
        job.failed(RuntimeError(f"{type(err).__name__}: {err}; {trainer.kept()}"), 1, written_by_trainer=True)
        return None
    print(f"run directory: {trainer.run_dir}")
    return summary["final"].get("reward_mean")


def _plain_logging() -> None:
    """TorchRL's logger prints coloured lines to stdout on its own; route it through the app's plain handlers
    (console and the run's log file) instead, warnings and above."""
    import logging

    torchrl_log = logging.getLogger("torchrl")
    import torchrl  # noqa: F401 - configures its logger on import; reconfigure after

    torchrl_log.handlers.clear()
    torchrl_log.propagate = True
    torchrl_log.setLevel(logging.WARNING)


def train() -> None:
    """``scarlib-train [overrides]``: train one experiment (or a sweep with ``-m``)."""
    _interruptible(_train_main)


def _train_main() -> int:
    _train()  # exits through sys.exit itself on a refusal or failure
    return 0


def _command(config_name: str, run: Any, setup: Any = None) -> int:
    """Run ``run(cfg)`` as the Hydra app ``config_name`` (``scarlib/commands/<name>.yaml``) on ``sys.argv``.

    Returns the exit code: ``run``'s, 2 for a value outside its schema's domain (one line naming the key and what
    is allowed), Hydra's own for a malformed override or an unknown key. ``setup(cfg)`` (an entry point's
    process-wide settings) runs once the options are checked, before ``run``.
    """
    from scarlib.config.schema import check_domains, check_required

    code = 0

    @hydra.main(version_base=None, config_path="pkg://scarlib.commands", config_name=config_name)
    def app(cfg: DictConfig) -> None:
        nonlocal code
        try:
            check_required(cfg, "--help lists the options")
            check_domains(cfg)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            code = 2
            return
        if setup is not None:
            setup(cfg)
        code = run(cfg)

    try:
        app()
    except SystemExit as exit_:  # --help, --cfg, or Hydra's refusal of an override
        return int(exit_.code or 0)
    return code


@contextlib.contextmanager
def _argv(argv: list[str] | None, prog: str) -> Iterator[None]:
    """``sys.argv`` set to ``[prog, *argv]`` for the call (in-process use, e.g. the tests)."""
    saved = sys.argv
    sys.argv = [prog, *(saved[1:] if argv is None else argv)]
    try:
        yield
    finally:
        sys.argv = saved


def evaluate_main(argv: list[str] | None = None, setup: Any = None) -> int:
    """``scarlib-eval run_dir=PATH [key=value ...]`` (``--help`` lists the options); returns the exit code
    (``setup``: see _command)."""
    from scarlib.commands.eval import run

    with _argv(argv, "scarlib-eval"):
        return _command("eval", run, setup)


def report_main(argv: list[str] | None = None) -> int:
    """``scarlib-report path=PATH [out=PATH]``; returns the exit code."""
    from scarlib.commands.report import run

    with _argv(argv, "scarlib-report"):
        return _command("report", run)


def evaluate() -> None:
    """Console entry point of ``scarlib-eval``."""
    from scarlib.process import configure_cpu

    def setup(cfg: DictConfig) -> None:  # once the options are checked: --help and a refused option need no torch
        _plain_logging()
        configure_cpu()  # process-wide, so here: one torch thread per core, freed activation memory reused

    _interruptible(lambda: evaluate_main(setup=setup))


def report() -> None:
    """Console entry point of ``scarlib-report``."""
    _interruptible(report_main, signal_policy=False)  # no stop points: SIGTERM keeps its default action


def bench_main(argv: list[str] | None = None, setup: Any = None) -> int:
    """``scarlib-bench [aggregate|env|train|model] [key=value ...]``; returns the exit code (``setup``: _command)."""

    def run(cfg: DictConfig) -> int:  # imported once the options are checked: --help needs no torch
        from scarlib.commands.bench import run as bench

        return bench(cfg)

    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in ("aggregate", "env", "train", "model"):  # the benchmark as a first word, like a subcommand
        args[0] = f"what={args[0]}"
    with _argv(args, "scarlib-bench"):
        return _command("bench", run, setup)


def bench() -> None:
    """Console entry point of ``scarlib-bench``; the thread count is process-wide, so it is set here."""
    from scarlib.process import configure_cpu

    # the aggregate and env benchmarks have no stop points: SIGTERM keeps its default action
    _interruptible(lambda: bench_main(setup=lambda cfg: configure_cpu(cfg.threads)), signal_policy=False)
