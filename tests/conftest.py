"""Shared fixtures (the shared override lists and command helpers are in ``_cli.py``)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # _cli, the command helpers, for the tests in every room
from _cli import TINY  # noqa: E402

# The tests' tensors are small: one intra-op thread is faster than two that synchronise on every op (the fast tier
# took 106 s on 2 idle cores with the default, against ~80 s on one). Subprocess tests pass threads=1 themselves.
torch.set_num_threads(1)


@pytest.fixture
def tiny_overrides() -> list[str]:
    """``experiment=tiny``, quiet and on one thread: a fresh list per test (tests extend it)."""
    return list(TINY)


#: Skips that stand for a broken dev install when CI runs the suite (every extra is installed there).
MISSING_EXTRA = ("not installed", "could not import", "does not import")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """In CI, a test skipped because an extra is missing fails instead: a broken install must not read as skips."""
    outcome = yield
    report = outcome.get_result()
    if os.environ.get("CI") and report.skipped and isinstance(report.longrepr, tuple):
        reason = str(report.longrepr[2])
        if any(m in reason.lower() for m in MISSING_EXTRA):
            report.outcome = "failed"
            report.longrepr = f"skipped in CI, where every extra is installed: {reason}"
