"""Run the console scripts of this environment from tests."""

from __future__ import annotations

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
    return subprocess.run([str(BIN / script), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env=env)
