"""Shared fixtures."""

from __future__ import annotations

import pytest


@pytest.fixture
def tiny_overrides() -> list[str]:
    return ["experiment=tiny", "logger=[csv]", "progress=false", "threads=1"]
