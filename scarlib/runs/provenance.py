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


def _git(args: list[str], where: Path | None) -> str | None:
    """``git ARGS``'s stdout in ``where`` (default: this package's directory), or ``None`` outside a checkout."""
    here = where or Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def git_commit(where: Path | None = None) -> str:
    """The commit of the scarlib checkout this runs from, or ``"unknown"`` (an installed wheel, no git).

    Example:
        >>> len(git_commit()) in (40, len("unknown"))
        True
    """
    return (_git(["rev-parse", "HEAD"], where) or "").strip() or "unknown"


def git_modified(where: Path | None = None) -> bool | None:
    """Whether tracked files of the checkout differ from its commit (``None``: not a checkout), so a run made
    from uncommitted code says so beside its ``git_commit``.

    Example:
        >>> git_modified() in (True, False, None)
        True
    """
    status = _git(["status", "--porcelain", "--untracked-files=no"], where)
    return None if status is None else bool(status.strip())
