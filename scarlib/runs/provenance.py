"""What a run's ``summary.json`` records of the software that produced it: package versions and the git commit."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import torch


def versions() -> dict[str, str]:
    """Python's and the stack's versions (torch, TorchRL, tensordict, Hydra, scarlib)."""
    from importlib.metadata import version

    import hydra
    import tensordict
    import torchrl

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "hydra": hydra.__version__,
        "scarlib": version("scarlib"),
    }


def git_commit() -> str:
    """The commit of the scarlib checkout this runs from, or ``"unknown"`` (an installed wheel, no git)."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
