"""Checkpoints written atomically (temporary file + rename); the last ``keep`` periodic ones are kept."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated or corrupt."""


def save_checkpoint(state: dict[str, Any], directory: Path, iteration: int, keep: int = 3) -> Path:
    """Write ``iter_<n>.pt`` and ``last.pt`` atomically; prune older periodic files beyond ``keep``."""
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / f"iter_{iteration:06d}.pt"
    tmp = directory / f".{target.name}.tmp"
    torch.save(state, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, target)
    last_tmp = directory / ".last.pt.tmp"
    torch.save(state, last_tmp)
    os.replace(last_tmp, directory / "last.pt")
    periodic = sorted(directory.glob("iter_*.pt"))
    for old in periodic[:-keep] if keep > 0 else []:
        old.unlink()
    return target


def resolve_checkpoint(path: str | Path) -> Path:
    """A run directory, a checkpoints directory or a file ⇒ the checkpoint file to load."""
    p = Path(path)
    for candidate in (p, p / "last.pt", p / "checkpoints" / "last.pt"):
        if candidate.is_file():
            return candidate
    raise CheckpointError(f"no checkpoint found at {path} (looked for the file, last.pt and checkpoints/last.pt)")


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint or raise :class:`CheckpointError` with the reason (never a bare unpickling error)."""
    file = resolve_checkpoint(path)
    try:
        state = torch.load(file, map_location="cpu", weights_only=False)
    except Exception as err:  # truncated zip, bad pickle, ...
        raise CheckpointError(f"checkpoint {file} is corrupt or truncated ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or "iteration" not in state or "config" not in state:
        raise CheckpointError(f"checkpoint {file} is not a scarlib checkpoint (missing 'iteration'/'config')")
    return state
