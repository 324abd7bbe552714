"""Shared fixtures (the shared override lists and command helpers are in ``_cli.py``)."""

from __future__ import annotations

import pytest
import torch
from _cli import TINY

# The tests' tensors are small: one intra-op thread is faster than two that synchronise on every op (the fast tier
# took 106 s on 2 idle cores with the default, against ~80 s on one). Subprocess tests pass threads=1 themselves.
torch.set_num_threads(1)


@pytest.fixture
def tiny_overrides() -> list[str]:
    """``experiment=tiny``, quiet and on one thread: a fresh list per test (tests extend it)."""
    return list(TINY)
