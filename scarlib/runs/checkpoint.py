"""Checkpoints: written once per save, atomically (temporary file + fsync + rename), read back with clear errors.

A run directory keeps its checkpoints in ``checkpoints/``: ``iter_<n>.pt`` per save (the last ``keep`` are kept)
and ``last.pt``, a hard link to the newest one (no second copy on disk; a plain copy where links are not
supported). A failed write (a full disk, say) removes its temporary file and leaves earlier checkpoints as they
were.
"""

from __future__ import annotations

import errno
import io
import os
import shutil
from pathlib import Path
from typing import Any

import torch

#: Version of the checkpoint layout; bumped whenever a stored key changes meaning.
FORMAT_VERSION = 4  # 4: the replay buffer as its filled frames, its sampler and its writer
CHECKPOINTS = "checkpoints"
LAST = "last.pt"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, corrupt, of another format, or not inside a run directory."""


class CheckpointFormatError(CheckpointError):
    """An intact checkpoint written in another layout version than this scarlib reads."""


class StorageError(OSError):
    """Writing a run's file failed (e.g. ENOSPC); ``str()`` is one line naming the path and the errno."""

    def __str__(self) -> str:
        name = errno.errorcode.get(self.errno or 0, "EIO")
        return f"cannot write {self.filename}: {self.strerror} ({name})"


def storage_error(err: OSError, path: str | Path) -> StorageError:
    """``err`` as a :class:`StorageError` naming ``path`` (the failing file when the OS error names none)."""
    return StorageError(err.errno or errno.EIO, err.strerror or str(err), str(err.filename or path))


def write_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary sibling, fsync'd, then renamed; nothing is left on failure.

    Example::

        write_atomically(Path("run/summary.json"), b"{}")
    """
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        if shutil.disk_usage(path.parent).free < len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise storage_error(err, path) from err
    except BaseException:  # Ctrl-C mid-write: the old file stays, the partial one goes
        tmp.unlink(missing_ok=True)
        raise


def save_checkpoint(state: dict[str, Any], directory: Path, iteration: int, keep: int = 3) -> Path:
    """Write ``iter_<n>.pt`` once, point ``last.pt`` at it, prune older periodic files beyond ``keep``.

    Raises :class:`StorageError` (one line: path and errno) when the disk is full; earlier files are untouched.

    Example::

        path = save_checkpoint(trainer_state, run_dir / "checkpoints", iteration=20)
    """
    directory.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save({**state, "format_version": FORMAT_VERSION}, buffer)  # serialise first: the OS then says ENOSPC
    target = directory / f"iter_{iteration:06d}.pt"
    write_atomically(target, buffer.getbuffer().tobytes())
    last_tmp = directory / f".{LAST}.tmp"
    last_tmp.unlink(missing_ok=True)
    try:
        try:
            os.link(target, last_tmp)
        except OSError:  # no hard links on this filesystem: a copy
            shutil.copyfile(target, last_tmp)
        os.replace(last_tmp, directory / LAST)
    except OSError as err:
        last_tmp.unlink(missing_ok=True)
        raise storage_error(err, directory / LAST) from err
    periodic = sorted(directory.glob("iter_*.pt"))
    for old in periodic[:-keep] if keep > 0 else []:
        old.unlink()
    return target


def run_directory_of(path: str | Path) -> Path:
    """The run directory that ``path`` (a run directory, its ``checkpoints/``, or a checkpoint in it) belongs to.

    Anything else (a loose ``model.pt``, a directory without checkpoints) is refused naming what was expected.

    Example::

        run_directory_of("outputs/runs/x/checkpoints/iter_000020.pt")   # Path("outputs/runs/x")
    """
    p = Path(path)
    if p.is_file():
        if p.parent.name != CHECKPOINTS or p.suffix != ".pt":
            raise CheckpointError(
                f"{path} is not a checkpoint inside a run directory (expected RUN/{CHECKPOINTS}/*.pt); "
                "pass the run directory"
            )
        return p.parent.parent
    if p.is_dir():
        if p.name == CHECKPOINTS and (p.parent / CHECKPOINTS).is_dir() and any(p.glob("*.pt")):
            return p.parent
        if (p / CHECKPOINTS).is_dir() and any((p / CHECKPOINTS).glob("*.pt")):
            return p
        raise CheckpointError(f"no checkpoint found in {path} (expected {path}/{CHECKPOINTS}/{LAST} or iter_*.pt)")
    raise CheckpointError(f"no checkpoint found at {path}: no such file or directory")


def resolve_checkpoint(path: str | Path) -> Path:
    """A run directory, its checkpoints directory or a checkpoint file in it ⇒ the checkpoint file to load.

    A directory resolves to ``last.pt`` (or the newest ``iter_*.pt`` when ``last.pt`` is missing).
    """
    p = Path(path)
    if p.is_file():
        run_directory_of(p)
        return p
    directory = run_directory_of(p) / CHECKPOINTS
    if (directory / LAST).is_file():
        return directory / LAST
    periodic = sorted(directory.glob("iter_*.pt"))
    if periodic:
        return periodic[-1]
    raise CheckpointError(f"no checkpoint found at {path} (looked for {LAST} and iter_*.pt in {directory})")


def _read(file: Path) -> dict[str, Any]:
    try:
        state = torch.load(file, map_location="cpu", weights_only=False)
    except Exception as err:  # truncated zip, bad pickle, ...
        raise CheckpointError(f"checkpoint {file} is corrupt or truncated ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or "iteration" not in state or "config" not in state:
        raise CheckpointError(f"checkpoint {file} is not a scarlib checkpoint (missing 'iteration'/'config')")
    found = state.get("format_version", 1)
    if found != FORMAT_VERSION:
        raise CheckpointFormatError(
            f"checkpoint {file} has format version {found}; this scarlib reads version {FORMAT_VERSION} "
            "(use the scarlib version that wrote it)"
        )
    return state


def newest_intact(directory: Path, before: Path | None = None) -> tuple[Path, dict[str, Any]] | None:
    """The newest ``iter_*.pt`` in ``directory`` that loads (skipping ``before``'s inode), with its state."""
    skip = before.stat().st_ino if before is not None and before.exists() else None
    for candidate in sorted(directory.glob("iter_*.pt"), reverse=True):
        if skip is not None and candidate.stat().st_ino == skip:
            continue
        try:
            return candidate, _read(candidate)
        except CheckpointError:
            continue
    return None


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint or raise :class:`CheckpointError` with the reason (never a bare unpickling error).

    When the checkpoint is corrupt, the error names the newest intact checkpoint beside it (if any) and how to
    resume from it.

    Example::

        state = load_checkpoint("outputs/runs/x")     # checkpoints/last.pt of that run
        state["iteration"]
    """
    file = resolve_checkpoint(path)
    try:
        return _read(file)
    except CheckpointFormatError:
        raise
    except CheckpointError as err:
        intact = newest_intact(file.parent, before=file)
        if intact is None:
            raise CheckpointError(f"{err}; no intact checkpoint is left in {file.parent}") from None
        other, state = intact
        raise CheckpointError(
            f"{err}; the newest intact checkpoint is {other} (iteration {state['iteration']}): "
            f"resume from it with resume={other}"
        ) from None
