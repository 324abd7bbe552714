"""Run directories: one writer at a time, and removing only what this invocation created.

- :class:`RunLock` is an advisory ``flock`` on ``<run>/.scarlib.lock``. The kernel drops it when its process dies
  (even by SIGKILL), so a killed run never leaves the directory stuck; the file itself stays and names the last
  holder.
- :class:`Ownership` records, before anything is written, which directories and entries already existed, so a
  failed command can remove exactly what it made — and only while that is still empty.
"""

from __future__ import annotations

import json
import os
import shlex
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

LOCK_NAME = ".scarlib.lock"
#: Entries that mean a directory already holds a run (a new run there would overwrite them).
RUN_MARKERS = (
    ".hydra",
    "metrics.csv",
    "timings.csv",
    "checkpoints",
    "summary.json",
    "tensorboard",
    "recordings",
    "failure.json",
    "policy.pt2",
    "loggers.json",
    "mlruns",
    "wandb",
    "media",
)


class RunDirectoryError(RuntimeError):
    """A run directory is in use by another process, or already holds someone's run."""


def command_line(overrides: list[str]) -> str:
    """The exact command that regenerates a run (its Hydra overrides)."""
    return " ".join(["scarlib-train", *(shlex.quote(o) for o in overrides)])


def restartable(path: Path) -> bool:
    """``path`` holds a run that stopped before its first checkpoint: its ``.hydra/config.yaml`` is there, no
    checkpoint and no ``summary.json``; ``resume=`` starts it again in place from iteration 1."""
    path = Path(path)
    return (
        (path / ".hydra" / "config.yaml").is_file()
        and not any((path / "checkpoints").glob("*.pt"))
        and not (path / "summary.json").exists()
    )


def existing_run_markers(path: Path) -> list[str]:
    """The entries of ``path`` that show it already holds a run (empty when it does not exist)."""
    return [m for m in RUN_MARKERS if (path / m).exists()]


def write_failure(run_dir: Path, error: BaseException, iteration: int, kept: str, command: str) -> None:
    """``<run_dir>/failure.json``: why and where a run stopped and what is left to resume from (best effort: the
    disk may be the reason it stopped).

    Example::

        write_failure(Path("outputs/runs/x"), err, iteration=12, kept="iter_000010.pt is kept", command=cmd)
    """
    from scarlib.runs.checkpoint import write_atomically

    record = {
        "status": "failed",
        "error": str(error),
        "type": type(error).__name__,
        "iteration": iteration,
        "last_checkpoint": kept,
        "command": command,
    }
    try:
        write_atomically(Path(run_dir) / "failure.json", json.dumps(record, indent=2).encode())
    except OSError:
        pass


def keep_failure(run_dir: Path, iteration: int) -> Path | None:
    """A resumed run's earlier ``failure.json`` renamed ``failure.iter<iteration>.json`` (the stop it continues
    from; a new name if that one is taken, never overwritten), so that the run is not read as failed once it
    finishes. Returns the new path, or None when there was no failure.

    Example::

        keep_failure(Path("outputs/runs/x"), 12)   # failure.json -> failure.iter000012.json
    """
    src = Path(run_dir) / "failure.json"
    if not src.exists():
        return None
    for n in range(1000):
        dst = src.with_name(f"failure.iter{iteration:06d}{f'.{n}' if n else ''}.json")
        try:
            os.link(src, dst)  # fails if dst exists: nothing is overwritten
        except FileExistsError:
            continue
        except OSError:  # no hard links on this file system
            if dst.exists():
                continue
            os.rename(src, dst)
            return dst
        src.unlink()
        return dst
    return None


class RunLock:
    """Hold ``<run_dir>/.scarlib.lock`` exclusively, or fail naming the process that holds it.

    Re-entrant within one process: ``scarlib-train`` takes the lock before Hydra writes ``.hydra/`` and the
    trainer takes it again around training, on the same open file.

    Example::

        with RunLock(Path("outputs/runs/x"), command="scarlib-train resume=outputs/runs/x"):
            ...  # the only writer of that directory
    """

    #: Locks this process holds: resolved lock path -> [file descriptor, holders].
    _held: dict[str, list[int]] = {}

    def __init__(self, run_dir: Path, command: str = "") -> None:
        self.path = Path(run_dir) / LOCK_NAME
        self.command = command
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        key = str(self.path.resolve())
        if key in RunLock._held:  # this process holds it already
            RunLock._held[key][1] += 1
            self._fd = RunLock._held[key][0]
            return self
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 4096).decode(errors="replace").strip()
            os.close(fd)
            try:
                info = json.loads(holder)
                who = f"pid {info['pid']} on {info['host']} since {info['since']} ({info['command']})"
            except (ValueError, KeyError, TypeError):
                who = "another process"
            raise RunDirectoryError(
                f"run directory {self.path.parent} is in use by {who}; wait for it to finish or stop it"
            ) from None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": self.command,
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._fd = fd
        RunLock._held[key] = [fd, 1]
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        key = str(self.path.resolve())
        held = RunLock._held.get(key)
        self._fd = None
        if held is not None:
            held[1] -= 1
            if held[1] > 0:
                return
            del RunLock._held[key]
            os.close(held[0])  # closing drops the flock

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


@dataclass
class Ownership:
    """What existed at ``path`` before this invocation wrote anything, so it can undo only its own creations.

    Example::

        own = Ownership.before(Path("outputs/runs/x"))
        ...                                   # Hydra and the trainer write there, then a config error
        own.remove_created(["scarlib-train.log", ".hydra"])   # removes those only if this invocation made them
    """

    path: Path
    #: Directories this invocation is about to create, outermost first.
    missing: list[Path] = field(default_factory=list)
    #: Entry names inside ``path`` that were there before.
    entries: frozenset[str] = frozenset()

    @classmethod
    def before(cls, path: Path) -> Ownership:
        path = Path(os.path.abspath(path))
        missing: list[Path] = []
        p = path
        while not p.exists():
            missing.insert(0, p)
            if p.parent == p:
                break
            p = p.parent
        entries = frozenset(os.listdir(path)) if path.is_dir() else frozenset()
        return cls(path, missing, entries)

    def created(self, name: str) -> bool:
        return name not in self.entries

    def remove_created(self, names: list[str]) -> list[Path]:
        """Remove the named entries this invocation created (a directory only with its own known files, and
        only once empty), then the directories it created, innermost first, while empty. Returns what went."""
        removed: list[Path] = []
        for name in names:
            target = self.path / name
            if not self.created(name) or not target.exists():
                continue
            if target.is_dir():
                for child in ("config.yaml", "hydra.yaml", "overrides.yaml"):  # Hydra's own files
                    (target / child).unlink(missing_ok=True)
                try:
                    target.rmdir()
                except OSError:
                    continue
            else:
                target.unlink()
            removed.append(target)
        for directory in reversed(self.missing):
            try:
                directory.rmdir()  # only while empty: whatever else appeared there is kept
            except OSError:
                break
            removed.append(directory)
        return removed
