"""Markdown pieces of report.md: numbers, tables, paths as the report found them."""

from __future__ import annotations

import math
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def fmt(x: Any) -> str:
    """A number as the report prints it (6 significant digits, ``nan``), anything else as ``str``."""
    if isinstance(x, float):
        return "nan" if math.isnan(x) else f"{x:.6g}"
    return str(x)


def cell(v: Any) -> str:
    """``v`` as one table cell (``|`` escaped, no line breaks)."""
    return str(v).replace("|", "\\|").replace("\n", " ")


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    """The lines of a Markdown table (and a blank line after it)."""
    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return lines + [""]


def ci(lo: float, hi: float) -> str:
    """An interval ``[lo, hi]``."""
    return f"[{fmt(lo)}, {fmt(hi)}]"


def metric_order(metrics: Sequence[str]) -> list[str]:
    """``metrics`` once each, in the order first seen (the evaluations' own order)."""
    return list(dict.fromkeys(metrics))


def rel(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` (its name when it is ``root``; as given when it is not below it). A link
    is named where it is, not where it points."""
    try:
        found = path.parent.resolve() / path.name if path.name not in ("", ".", "..") else path.resolve()
        out = str(found.relative_to(root.resolve()))
        return out if out != "." else path.name
    except ValueError:
        return str(path)


def as_found(command: str, run_path: Path) -> str:
    """``command`` with its ``run_dir=`` written as the report found the run (scarlib-eval records the
    absolute path: a report made from a relative ``path=`` then names no machine's folders)."""
    try:
        words = shlex.split(command)
    except ValueError:
        return command
    out = []
    for w in words:
        if w.startswith("run_dir="):
            given = Path(w[len("run_dir=") :])
            try:
                if given.resolve() == run_path.resolve():
                    w = f"run_dir={run_path}"
            except OSError:
                pass
        out.append(w)
    return shlex.join(out)
