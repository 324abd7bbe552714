"""What keeps ``scarlib-report`` inside its trees: file names made from data, output paths, read limits, links.

A report reads files that anyone with write access to a run directory controls (column names, config
values, links, sizes) and writes files named after some of them. Here:

- :func:`slug` turns any text into one safe file-name part;
- :func:`output_path` refuses (:class:`UnsafePath`) an output path that resolves outside the output
  directory (a name with ``..``, an existing ``report.md`` or ``report_figures`` that is a link elsewhere);
- :func:`size_problem` says when a file is over its read limit (:data:`READ_LIMITS`), before it is read;
- :func:`link_problem` says when a file resolves outside the reported tree (a symlink out of it).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

MiB = 1024 * 1024
#: The most bytes the report reads of one file, by file name; a larger file is skipped with a warning.
#: metrics.csv / timings.csv hold one row per iteration (a million iterations of 30 columns is ~250 MB);
#: eval.json holds every evaluation episode's per-step series (tens of MB for long, many-seed evaluations);
#: the others are a few kB.
READ_LIMITS = {
    "metrics.csv": 256 * MiB,
    "timings.csv": 256 * MiB,
    "eval.json": 64 * MiB,
}
#: The limit of any other file the report reads (config.yaml, summary.json, failure markers).
DEFAULT_READ_LIMIT = 4 * MiB
#: The longest file-name part :func:`slug` returns.
SLUG_MAX = 80

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")
_HASHED = re.compile(r"-[0-9a-f]{10}$")


class UnsafePath(ValueError):
    """An output path that would land outside the output directory."""


def slug(text: str, max_len: int = SLUG_MAX) -> str:
    """``text`` as one file-name part: ``[A-Za-z0-9_.-]`` only, no leading dot, at most ``max_len`` characters.

    A text that is already such a part is returned unchanged (``reward_mean`` → ``reward_mean``). Any other
    text (unsafe characters, a leading dot, too long, or ending like a hashed slug) becomes its cleaned form
    plus ``-`` and 10 hex digits of its SHA-1, so two different texts never share a slug:
    ``x/../PWNED_mean`` → ``x_.._PWNED_mean-<hash>``.
    """
    text = str(text)
    clean = _UNSAFE.sub("_", text)
    if clean == text and text and not text.startswith(".") and len(text) <= max_len and not _HASHED.search(text):
        return text
    digest = hashlib.sha1(text.encode("utf-8", "surrogatepass")).hexdigest()[:10]
    stem = clean.lstrip(".")[: max(1, max_len - 11)] or "_"
    return f"{stem}-{digest}"


def is_inside(path: Path, directory: Path) -> bool:
    """Whether ``path``, with every link resolved, is ``directory`` or lies below it (``path`` need not exist)."""
    try:
        return Path(path).resolve().is_relative_to(Path(directory).resolve())
    except (OSError, RuntimeError):  # a link loop
        return False


def output_path(path: Path, out_dir: Path) -> Path:
    """``path``, checked to resolve inside ``out_dir``; raises :class:`UnsafePath` otherwise."""
    if not is_inside(path, out_dir):
        raise UnsafePath(
            f"refusing to write {path}: it resolves to {_resolved(path)}, outside the output directory {out_dir}"
        )
    return Path(path)


def _resolved(path: Path) -> str:
    try:
        return str(Path(path).resolve())
    except (OSError, RuntimeError):
        return "a link loop"


def read_limit(path: Path) -> int:
    """The most bytes the report reads of ``path`` (:data:`READ_LIMITS`, else :data:`DEFAULT_READ_LIMIT`)."""
    return READ_LIMITS.get(Path(path).name, DEFAULT_READ_LIMIT)


def _size(n: int) -> str:
    for unit, scale in (("GiB", 1024**3), ("MiB", MiB), ("KiB", 1024)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def size_problem(path: Path, limit: int | None = None) -> str | None:
    """Why ``path`` is not read (its size, from ``stat``, is over ``limit``, default :func:`read_limit`); else None."""
    limit = read_limit(path) if limit is None else limit
    try:
        size = Path(path).stat().st_size
    except OSError:
        return None  # the read says why
    if size > limit:
        return f"{_size(size)} ({size} bytes), over the report's {_size(limit)} limit for {Path(path).name}"
    return None


def link_problem(path: Path, root: Path) -> str | None:
    """Why ``path`` is not read (it resolves outside ``root``, through a link); else None."""
    if is_inside(path, root):
        return None
    return f"a link to {_resolved(path)}, outside the reported tree {root}: not followed"


class OutputDir:
    """The report's output directory: every file written into it goes through :meth:`file` / :meth:`figure`,
    which refuse (:class:`UnsafePath`) a path that resolves outside it."""

    #: the folder of the report's figures, below the output directory
    FIGURES = "report_figures"

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def file(self, name: str) -> Path:
        """``root / name``, checked."""
        return output_path(self.root / name, self.root)

    def figure(self, name: str) -> Path:
        """``root / report_figures / name``, checked (build ``name`` from :func:`slug` parts)."""
        return output_path(self.root / self.FIGURES / name, self.root)
