"""Metric sinks behind one interface: each receives every iteration's scalars.

``metrics.csv`` holds deterministic values only (same config + seed ⇒ byte-identical file); wall-clock
figures go to ``timings.csv``. TensorBoard events are written through TorchRL's ``TensorboardLogger``.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from scarlib.runtime.schema import LOGGER_NAMES


class MetricSink:
    """Receives one row of scalars per iteration. Subclasses override :meth:`log`.

    Example::

        sink = CSVSink("metrics.csv", ["iteration", "reward_mean"])
        sink.log({"iteration": 1, "reward_mean": -0.5}, step=1)
        sink.close()
    """

    def log(self, row: Mapping[str, float | int], step: int) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


def _fmt(value: float | int | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return repr(value)  # shortest exact representation: deterministic and lossless
    return str(value)


def _kept_rows(path: Path, columns: list[str], resume_after: int) -> list[str]:
    """The complete rows of ``path`` up to iteration ``resume_after`` (a torn last line is dropped)."""
    with path.open(newline="") as f:
        lines = f.read().splitlines()
    if not lines or next(csv.reader(lines[:1])) != columns:
        raise ValueError(f"{path} does not have the columns this run writes; it was left unchanged")
    idx = columns.index("iteration")
    kept = []
    for line in lines[1:]:
        fields = line.split(",")
        if len(fields) == len(columns) and fields[idx].isdigit() and int(fields[idx]) <= resume_after:
            kept.append(line)
    return kept


class CSVSink(MetricSink):
    """A CSV file with a fixed column set; ``resume_after`` keeps only rows up to that iteration.

    On resume the file is rewritten through a temporary file and a rename, so a failure (a full disk) leaves the
    old file whole; a write error names the file.
    """

    def __init__(self, path: str | Path, columns: Sequence[str], resume_after: int | None = None) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        header = ",".join(self.columns) + "\n"
        try:
            if resume_after is not None and self.path.exists():
                kept = _kept_rows(self.path, self.columns, resume_after)
                tmp = self.path.with_name(f".{self.path.name}.tmp")
                try:
                    with tmp.open("w", newline="") as f:
                        f.write(header + "".join(line + "\n" for line in kept))
                        f.flush()
                        os.fsync(f.fileno())
                    os.replace(tmp, self.path)
                except OSError:
                    tmp.unlink(missing_ok=True)
                    raise
                self._file = self.path.open("a", newline="")
            else:
                self._file = self.path.open("w", newline="")
                self._file.write(header)
                self._file.flush()
        except OSError as err:
            raise OSError(err.errno, err.strerror, str(self.path)) from err

    def log(self, row: Mapping[str, float | int], step: int) -> None:
        unknown = set(row) - set(self.columns)
        if unknown:
            raise KeyError(f"metrics {sorted(unknown)} are not columns of {self.path.name}")
        try:
            self._file.write(",".join(_fmt(row.get(c)) for c in self.columns) + "\n")
            self._file.flush()
        except OSError as err:
            raise OSError(err.errno, err.strerror, str(self.path)) from err

    def close(self) -> None:
        self._file.close()


class TensorboardSink(MetricSink):
    """The same scalars as TensorBoard events (``tensorboard/``), through TorchRL's logger."""

    def __init__(self, log_dir: str | Path) -> None:
        from torchrl.record.loggers import TensorboardLogger

        self.logger = TensorboardLogger(exp_name="tensorboard", log_dir=str(log_dir))

    def log(self, row: Mapping[str, float | int], step: int) -> None:
        for name, value in row.items():
            if value is not None and name != "iteration":
                self.logger.log_scalar(name, float(value), step=step)

    def close(self) -> None:
        self.logger.experiment.close()


SINKS = LOGGER_NAMES  # the schema owns the allowed names


def make_sinks(names: Sequence[str], run_dir: Path, columns: Sequence[str],
               resume_after: int | None = None) -> list[MetricSink]:
    """Build the sinks named in ``logger`` (allowed: csv, tensorboard)."""
    sinks: list[MetricSink] = []
    for name in names:
        if name == "csv":
            sinks.append(CSVSink(run_dir / "metrics.csv", columns, resume_after))
        elif name == "tensorboard":
            sinks.append(TensorboardSink(run_dir))
        else:
            raise ValueError(f"logger={name!r} is not valid; allowed values: {list(SINKS)}")
    return sinks
