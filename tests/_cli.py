"""Run the console scripts of this environment from tests."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def default_signals() -> None:
    """``preexec_fn`` for a child that is sent signals: default SIGINT/SIGTERM, whatever this process inherited
    (a test run started as a background job of a non-interactive shell has SIGINT ignored, and children inherit
    that)."""
    import signal

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_DFL)


def run_cli(script: str, *args: str, cwd: Path | None = None, timeout: int = 240) -> subprocess.CompletedProcess:
    """Run a console script of this environment; returns the completed process (never raises on rc)."""
    env = {**os.environ, "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([str(BIN / script), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


#: Overrides that keep a test run quiet and on one torch thread (CSV logger only, no progress bar): the tests
#: stay fast on a shared 2-core machine (no intra-op oversubscription).
QUIET = ["logger=[csv]", "progress=false", "threads=1"]
#: The seconds-long ``experiment=tiny`` preset, quiet (what the ``tiny_overrides`` fixture returns).
TINY = ["experiment=tiny", *QUIET]
#: ``TINY`` without the evaluation recordings (tests that do not read them).
TINY_NO_RECORDING = [*TINY, "trainer.record_eval=false"]


@functools.cache
def task_config(task: str):
    """The default config of ``task=<task>``, composed once per task and test session (composition dominates
    the run time of the environment tests); read it, never change it."""
    from scarlib.config.build import compose_config

    return compose_config([f"task={task}"])


def make_task(task: str, **overrides):
    """The task ``task=<task>`` as its YAML configures it, with ``overrides`` checked at load
    (:func:`scarlib.make_task`)."""
    from scarlib import make_task as make

    return make(task, **overrides)


def tiny_config(*overrides: str, record_eval: bool = True):
    """The composed config of ``experiment=tiny`` (quiet, one thread) with ``overrides`` on top."""
    from scarlib.config.build import compose_config

    return compose_config([*(TINY if record_eval else TINY_NO_RECORDING), *overrides])


def assert_clean_error(result: subprocess.CompletedProcess, code: int, *messages: str) -> None:
    """A command failed the way a user should see it: exit status exactly ``code``, each of ``messages`` on
    stderr, and no Python traceback (a crash also exits non-zero, so a bare ``returncode != 0`` accepts it)."""
    assert result.returncode == code, (result.returncode, result.stderr[-3000:])
    for message in messages:
        assert message in result.stderr, (message, result.stderr[-3000:])
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
