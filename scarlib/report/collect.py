"""Find and load run directories (a single run, or all runs below a Hydra multirun directory)."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

#: Config keys that never distinguish experiments (bookkeeping), left out of grouping.
NON_EXPERIMENT_KEYS = ("seed", "resume", "progress", "logger", "threads")


@dataclass
class Run:
    """One run directory's files, parsed."""

    path: Path
    config: dict[str, Any]
    metrics: list[dict[str, float]]
    metric_columns: list[str]
    timings: list[dict[str, float]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    eval: dict[str, Any] | None = None

    @property
    def flat(self) -> dict[str, Any]:
        return flatten(self.config)

    @property
    def seed(self) -> int:
        return int(self.config.get("seed", 0))

    def name(self, key: str) -> str:
        node = self.config.get(key, {})
        return str(node.get("name", "?")) if isinstance(node, dict) else str(node)

    @property
    def identity(self) -> tuple[str, str, str, str]:
        """(task, algorithm, mode, observation)."""
        return self.name("task"), self.name("algorithm"), self.name("mode"), self.name("observation")


def flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}`` (lists are kept as values)."""
    if not isinstance(node, dict):
        return {prefix: node}
    out: dict[str, Any] = {}
    for k, v in node.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def _num(value: str) -> float:
    if value is None or value == "":
        return math.nan
    try:
        return float(value)
    except ValueError:
        return math.nan


def read_csv(path: Path) -> tuple[list[str], list[dict[str, float]]]:
    if not path.is_file():
        return [], []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = [{k: _num(v) for k, v in row.items()} for row in reader]
        return list(reader.fieldnames or []), rows


def _load_config(path: Path) -> dict[str, Any]:
    cfg = OmegaConf.load(path)
    try:
        return OmegaConf.to_container(cfg, resolve=True)
    except Exception:  # noqa: BLE001 - interpolations that need Hydra's runtime
        return OmegaConf.to_container(cfg, resolve=False)


def is_run_dir(path: Path) -> bool:
    return (path / ".hydra" / "config.yaml").is_file() and (path / "metrics.csv").is_file()


def load_run(path: Path) -> Run:
    path = Path(path)
    columns, metrics = read_csv(path / "metrics.csv")
    _, timings = read_csv(path / "timings.csv")
    summary = json.loads((path / "summary.json").read_text()) if (path / "summary.json").is_file() else {}
    ev_path = path / "eval" / "eval.json"
    ev = json.loads(ev_path.read_text()) if ev_path.is_file() else None
    return Run(path, _load_config(path / ".hydra" / "config.yaml"), metrics, columns, timings, summary, ev)


def find_runs(path: str | Path) -> list[Run]:
    """The run at ``path``, or every run below it (found by ``.hydra/config.yaml`` + ``metrics.csv``)."""
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"path={root} does not exist")
    if is_run_dir(root):
        return [load_run(root)]
    dirs = sorted({p.parent.parent for p in root.rglob(".hydra/config.yaml") if is_run_dir(p.parent.parent)})
    if not dirs:
        raise FileNotFoundError(
            f"path={root} holds no run directory (a folder with .hydra/config.yaml and metrics.csv)"
        )
    return [load_run(d) for d in dirs]
