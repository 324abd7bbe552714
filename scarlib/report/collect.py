"""Find and load run directories (a single run, or all runs below a Hydra multirun directory).

Nothing here raises on one bad run: every file that cannot be read is *skipped* with the reason
(:class:`Skipped`), and each run gets a ``status``:

- ``finished``: ``summary.json`` is there and the newest checkpoint is at ``trainer.iterations``;
- ``failed``: the run directory holds a failure marker (``failure.json``, whose ``"error"`` is shown);
- ``unfinished``: anything else (no ``summary.json``, the checkpoint short of ``trainer.iterations``, ...).

Only finished runs are aggregated; the others are listed with their status.

No file is read whole whatever its size, nor through a link out of the reported tree: a file over its
limit (:data:`scarlib.report.safety.READ_LIMITS`, checked with ``stat`` before reading) or one that resolves
outside the tree is skipped, with the reason.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from omegaconf import OmegaConf

from scarlib.report.safety import link_problem, size_problem

#: Config keys that never distinguish experiments (bookkeeping), left out of grouping.
NON_EXPERIMENT_KEYS = ("seed", "resume", "progress", "logger", "threads")
#: Failure markers a trainer may leave in a run directory (matched case-insensitively).
FAILURE_MARKERS = ("failure.json", "failed.json")
#: metrics.csv / timings.csv columns that must hold an integer in every row.
INTEGER_COLUMNS = ("iteration", "frames", "agent_steps")


class FileProblem(ValueError):
    """One file cannot be used; the message says why."""


@dataclass
class Skipped:
    """A file the report could not use, and why."""

    path: Path
    reason: str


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
    status: str = "finished"
    #: why the run is not finished (empty for a finished run); for a failed run, the trainer's error
    status_reason: str = ""
    #: iteration of the newest checkpoint (None: no checkpoint)
    checkpoint_iteration: int | None = None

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

    @property
    def finished(self) -> bool:
        return self.status == "finished"


@dataclass
class Collection:
    """Everything found under a path: runs (any status) and the files that were skipped."""

    root: Path
    runs: list[Run]
    skipped: list[Skipped]
    #: run directories whose configuration cannot be read: ``(path, reason)``
    unreadable: list[tuple[Path, str]] = field(default_factory=list)

    @property
    def finished(self) -> list[Run]:
        return [r for r in self.runs if r.finished]

    @property
    def not_finished(self) -> list[Run]:
        return [r for r in self.runs if not r.finished]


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


def _first_line(err: BaseException) -> str:
    """A one-line reason (YAML errors: the problem and its line/column, without the file's path)."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if problem and mark is not None:
        text = f"{problem} (line {mark.line + 1}, column {mark.column + 1})"
    else:
        text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def _cell(value: str | None, row: int, column: str) -> float:
    if value is None:
        raise FileProblem(f"row {row} has no value for column {column!r} (fewer fields than the header)")
    if value == "":
        return math.nan
    try:
        return float(value)
    except ValueError:
        raise FileProblem(f"row {row}, column {column!r}: {value!r} is not a number") from None


def check_size(path: Path) -> None:
    """Raise :class:`FileProblem` when ``path`` is over its read limit (:func:`scarlib.report.safety.read_limit`)."""
    problem = size_problem(path)
    if problem:
        raise FileProblem(f"not read: {problem}")


def read_csv(path: Path) -> tuple[list[str], list[dict[str, float]]]:
    """``(columns, rows)`` of a scarlib CSV; ``([], [])`` if the file is absent.

    Raises :class:`FileProblem` for a file that is not one (a cell that is not a number, a row with more or
    fewer fields than the header, an ``iteration``/``frames``/``agent_steps`` cell that is not an integer)
    and for a file over its size limit (not read). Rows are numbered as in the file (the header is row 1).
    """
    if not path.is_file():
        return [], []
    check_size(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            columns = list(reader.fieldnames or [])
            rows = []
            for i, raw in enumerate(reader, start=2):
                if None in raw:
                    raise FileProblem(f"row {i} has more fields than the header ({len(columns)})")
                row = {k: _cell(v, i, k) for k, v in raw.items()}
                for col in INTEGER_COLUMNS:
                    if col in row and not (math.isfinite(row[col]) and row[col] == int(row[col])):
                        raise FileProblem(f"row {i}, column {col!r}: {raw[col]!r} is not an integer")
                rows.append(row)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise FileProblem(f"cannot read: {_first_line(err)}") from err
    if not columns:
        raise FileProblem("empty file (no header)")
    if "iteration" not in columns:
        raise FileProblem(f"no 'iteration' column (columns: {', '.join(columns)})")
    return columns, rows


def read_json(path: Path) -> Any:
    """The JSON document in ``path``; raises :class:`FileProblem` (unreadable, not JSON, over its size limit)."""
    check_size(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise FileProblem(f"cannot read: {_first_line(err)}") from err
    except json.JSONDecodeError as err:
        raise FileProblem(f"not valid JSON ({err})") from err


def _load_config(path: Path) -> dict[str, Any]:
    check_size(path)
    try:
        cfg = OmegaConf.load(path)
    except Exception as err:  # noqa: BLE001 - yaml scanner/parser errors, OSError, ...
        raise FileProblem(f"cannot parse: {_first_line(err)}") from err
    try:
        out = OmegaConf.to_container(cfg, resolve=True)
    except Exception:  # noqa: BLE001 - interpolations that need Hydra's runtime
        out = OmegaConf.to_container(cfg, resolve=False)
    if not isinstance(out, dict):
        raise FileProblem(f"not a mapping of config keys (got a {type(out).__name__})")
    seed = out.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise FileProblem(f"seed={seed!r} is not an integer")
    return cast(dict[str, Any], out)


def _check_eval(ev: Any) -> dict[str, Any]:
    """The parts of eval.json the report reads, checked (raises :class:`FileProblem`)."""
    if not isinstance(ev, dict):
        raise FileProblem(f"not a JSON object (got {type(ev).__name__})")
    summary = ev.get("summary", {})
    if not isinstance(summary, dict) or not all(isinstance(v, dict) for v in summary.values()):
        raise FileProblem("'summary' is not an object of {n_agents: {metric: {mean, std}}}")
    results = ev.get("results", [])
    if not isinstance(results, list) or not all(
        isinstance(r, dict) and isinstance(r.get("n_agents"), int) and isinstance(r.get("seed"), int) for r in results
    ):
        raise FileProblem("'results' is not a list of objects with integer 'n_agents' and 'seed'")
    perturbation = ev.get("perturbation", {})
    if not isinstance(perturbation, dict):
        raise FileProblem("'perturbation' is not an object of {option: value, step, main_metric}")
    for r in results:
        res = r.get("resilience")
        if res is not None and not _is_resilience(res):
            raise FileProblem(
                f"results entry (n_agents={r['n_agents']}, seed={r['seed']}): 'resilience' is not an object of "
                "{reconvergence_steps: integer >= 0 or null, quality_after: number or null, ...}"
            )
    baselines = ev.get("baselines", {})
    if not isinstance(baselines, dict) or not all(
        isinstance(b, dict) and isinstance(b.get("summary", {}), dict) for b in baselines.values()
    ):
        raise FileProblem("'baselines' is not an object of {name: {summary: ...}}")
    return ev


def _is_resilience(res: Any) -> bool:
    """A results entry's ``resilience`` as scarlib-eval writes it (:mod:`scarlib.evaluate.resilience`)."""
    if not isinstance(res, dict):
        return False
    steps, quality = res.get("reconvergence_steps"), res.get("quality_after")
    steps_ok = steps is None or (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0)
    quality_ok = quality is None or (
        isinstance(quality, (int, float)) and not isinstance(quality, bool) and math.isfinite(quality)
    )
    return steps_ok and quality_ok


_ITER_FILE = re.compile(r"iter_(\d+)\.pt$")


def checkpoint_iteration(run_dir: Path) -> int | None:
    """Iteration of the newest periodic checkpoint (``checkpoints/iter_<n>.pt``; the trainer always writes the
    last iteration's), read from the file names (a checkpoint can be gigabytes: it is not loaded)."""
    ckpt = run_dir / "checkpoints"
    if not ckpt.is_dir():
        return None
    its = [int(m.group(1)) for p in ckpt.iterdir() if (m := _ITER_FILE.match(p.name))]
    return max(its) if its else None


def _failure_marker(run_dir: Path) -> Path | None:
    try:
        names = {p.name.lower(): p for p in run_dir.iterdir() if p.is_file()}
    except OSError:
        return None
    return next((names[m] for m in FAILURE_MARKERS if m in names), None)


def _status(run: Run, skipped: list[Skipped], root: Path) -> None:
    """Set ``run.status`` / ``run.status_reason`` (see the module docstring)."""
    marker = _failure_marker(run.path)
    if marker is not None:
        run.status = "failed"
        try:
            data = read_inside(marker, root, read_json)
        except FileProblem as err:
            skipped.append(Skipped(marker, str(err)))
            data = {}
        error = data.get("error") if isinstance(data, dict) else None
        run.status_reason = str(error) if error else f"{marker.name} (no 'error' field)"
        return
    want = run.flat.get("trainer.iterations")
    got = run.checkpoint_iteration
    if not (run.path / "summary.json").is_file():
        run.status = "unfinished"
        run.status_reason = "no summary.json"
        if got is not None:
            run.status_reason += f"; newest checkpoint at iteration {got} of {want}"
    elif got is None:
        run.status = "unfinished"
        run.status_reason = "no checkpoint (checkpoints/iter_*.pt)"
    elif isinstance(want, int) and got != want:
        run.status = "unfinished"
        run.status_reason = f"newest checkpoint at iteration {got}, trainer.iterations={want}"


def read_inside(path: Path, root: Path, read: Callable[[Path], Any]) -> Any:
    """``read(path)``, unless ``path`` resolves outside ``root`` (a link out of the reported tree: it is not
    followed, :class:`FileProblem`)."""
    problem = link_problem(path, root)
    if problem:
        raise FileProblem(problem)
    return read(path)


def load_run(path: Path, skipped: list[Skipped] | None = None, root: Path | None = None) -> Run | None:
    """One run directory; files that cannot be used are appended to ``skipped``. ``None`` when the run's
    config cannot be read (then nothing of the run can be grouped). No file that resolves outside ``root``
    (default: the run directory) is read."""
    path = Path(path)
    root = path if root is None else Path(root)
    skipped = [] if skipped is None else skipped

    def attempt(file: Path, read, default):
        try:
            return read_inside(file, root, read)
        except FileProblem as err:
            skipped.append(Skipped(file, str(err)))
        except Exception as err:  # noqa: BLE001 - one bad file never stops the report
            skipped.append(Skipped(file, f"cannot read: {type(err).__name__}: {_first_line(err)}"))
        return default

    cfg_file = path / ".hydra" / "config.yaml"
    config = attempt(cfg_file, _load_config, None)
    if config is None:
        return None
    columns, metrics = attempt(path / "metrics.csv", read_csv, ([], []))
    _, timings = attempt(path / "timings.csv", read_csv, ([], []))
    summary: dict[str, Any] = {}
    if (path / "summary.json").is_file():
        summary = attempt(path / "summary.json", read_json, {})
        if not isinstance(summary, dict):
            skipped.append(Skipped(path / "summary.json", "not a JSON object"))
            summary = {}
    ev_path = path / "eval" / "eval.json"
    ev = attempt(ev_path, lambda p: _check_eval(read_json(p)), None) if ev_path.is_file() else None
    run = Run(path, config, metrics, columns, timings, summary, ev)
    run.checkpoint_iteration = checkpoint_iteration(path)
    _status(run, skipped, root)
    return run


def is_run_dir(path: Path) -> bool:
    """A Hydra job directory (``.hydra/config.yaml``)."""
    return (path / ".hydra" / "config.yaml").is_file()


def collect(path: str | Path) -> Collection:
    """The run at ``path``, or every run below it (every folder with ``.hydra/config.yaml``), any status.

    Raises ``FileNotFoundError`` only when ``path`` does not exist or holds no run directory at all.
    """
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"path={root} does not exist")
    if is_run_dir(root):
        dirs = [root]
    else:
        dirs = sorted({p.parent.parent for p in root.rglob(".hydra/config.yaml")})
    if not dirs:
        raise FileNotFoundError(f"path={root} holds no run directory (a folder with .hydra/config.yaml)")
    skipped: list[Skipped] = []
    runs, unreadable = [], []
    for d in dirs:
        run = load_run(d, skipped, root)
        if run is None:
            unreadable.append((d, f".hydra/config.yaml: {skipped[-1].reason}"))
        else:
            runs.append(run)
    return Collection(root, runs, skipped, unreadable)


def find_runs(path: str | Path) -> list[Run]:
    """The finished runs at or below ``path`` (see :func:`collect` for all of them and what was skipped)."""
    return collect(path).finished
