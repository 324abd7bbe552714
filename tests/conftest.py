"""Shared fixtures (the shared override lists and command helpers are in ``_cli.py``)."""

from __future__ import annotations

import pytest
from _cli import TINY


@pytest.fixture
def tiny_overrides() -> list[str]:
    """``experiment=tiny``, quiet and on one thread: a fresh list per test (tests extend it)."""
    return list(TINY)
