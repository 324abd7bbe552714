"""Metric sinks behind one interface: each receives every iteration's scalars.

``metrics.csv`` holds deterministic values only (same config + seed ⇒ byte-identical file); wall-clock
figures go to ``timings.csv``. The other backends go through TorchRL's own loggers
(``torchrl.record.loggers``): TensorBoard events in ``tensorboard/``, a Weights & Biases run in ``wandb/``
(offline unless ``WANDB_MODE=online``) and an MLflow run in the local store ``mlruns/`` (or the server that
``MLFLOW_TRACKING_URI`` names). Any subset: ``logger=[csv,tensorboard,wandb,mlflow]``.

Besides scalars, a sink may take the resolved configuration (:meth:`MetricSink.log_hparams`) and evaluation
media (:meth:`MetricSink.log_image`, :meth:`MetricSink.log_video`; :func:`log_recording` renders an MCAP
evaluation episode for the sinks that take media). wandb and mlflow are optional extras
(``pip install 'scarlib[wandb]'``, ``'scarlib[mlflow]'``); :func:`check_loggers` says which is missing before
any work starts.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

#: logger name → (the module it needs, the scarlib extra that installs it; None: a core dependency).
BACKENDS: dict[str, tuple[str | None, str | None]] = {
    "csv": (None, None),
    "tensorboard": ("tensorboard", None),
    "wandb": ("wandb", "wandb"),
    "mlflow": ("mlflow", "mlflow"),
}
#: Where a run directory keeps the ids of its wandb / mlflow runs, so that a resumed run continues them.
LOGGER_IDS_FILE = "loggers.json"


class LoggerUnavailable(ValueError):
    """A configured logger's package is not installed (the message names the extra to install)."""


def check_loggers(names: Sequence[str]) -> None:
    """Fail with one line if a name in ``logger`` is unknown or its backend package is not installed.

    Cheap (no backend is imported): call it while validating the configuration, before any work starts.

    Example::

        check_loggers(["csv", "wandb"])
        # LoggerUnavailable: logger=wandb needs the wandb package, which is not installed: pip install 'scarlib[wandb]'
    """
    for name in names:
        if name not in BACKENDS:
            raise ValueError(f"logger={name!r} is not valid; allowed values: {list(BACKENDS)}")
        module, extra = BACKENDS[name]
        if module is not None and importlib.util.find_spec(module) is None:
            how = f"pip install 'scarlib[{extra}]'" if extra else f"pip install {module}"
            raise LoggerUnavailable(f"logger={name} needs the {module} package, which is not installed: {how}")


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, str | int | float | bool]:
    """``{"task": {"n_agents": 8}}`` → ``{"task.n_agents": 8}``; lists and None become JSON text."""
    out: dict[str, str | int | float | bool] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_config(value, f"{name}."))
        elif isinstance(value, (bool, int, float, str)):
            out[name] = value
        else:
            out[name] = json.dumps(value, default=str)
    return out


def scalars(row: Mapping[str, float | int | None]) -> dict[str, float]:
    """The row's numbers as floats, without ``iteration`` (the step) and without missing values."""
    return {
        k: float(v)
        for k, v in row.items()
        if k != "iteration" and v is not None and not (isinstance(v, float) and math.isnan(v))
    }


def logger_ids(run_dir: Path) -> dict[str, str]:
    path = run_dir / LOGGER_IDS_FILE
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError):
        return {}


def save_logger_id(run_dir: Path, name: str, run_id: str) -> None:
    ids = logger_ids(run_dir)
    if ids.get(name) == run_id:
        return
    ids[name] = run_id
    path = run_dir / LOGGER_IDS_FILE
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(ids, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


class MetricSink:
    """Receives one row of scalars per iteration. Subclasses override :meth:`log`.

    Example::

        sink = CSVSink("metrics.csv", ["iteration", "reward_mean"])
        sink.log({"iteration": 1, "reward_mean": -0.5}, step=1)
        sink.close()
    """

    #: Whether :meth:`log_image` / :meth:`log_video` store anything (media are rendered only if some sink wants them).
    wants_media = False
    wants_video = False

    def log(self, row: Mapping[str, float | int], step: int) -> None:
        raise NotImplementedError

    def log_hparams(self, config: Mapping[str, Any]) -> None:  # noqa: B027 - optional, a no-op by default
        """The run's resolved configuration (a nested dict), once at the start of a run."""

    def log_image(self, name: str, png_path: str | Path, step: int) -> None:  # noqa: B027
        """An image file (PNG) at ``step``, where the backend takes images."""

    def log_video(self, name: str, gif_path: str | Path, step: int) -> None:  # noqa: B027
        """An animation file (GIF) at ``step``, where the backend takes videos."""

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
    """The same scalars as TensorBoard events (``tensorboard/``), through TorchRL's logger; images too."""

    wants_media = True

    def __init__(self, log_dir: str | Path, resume_after: int | None = None) -> None:
        from torchrl.record.loggers import TensorboardLogger

        self.logger = TensorboardLogger(exp_name="tensorboard", log_dir=str(log_dir))
        self.resumed = resume_after is not None

    def log(self, row: Mapping[str, float | int], step: int) -> None:
        for name, value in row.items():
            if value is not None and name != "iteration":
                self.logger.log_scalar(name, float(value), step=step)

    def log_hparams(self, config: Mapping[str, Any]) -> None:
        if not self.resumed:  # logged once, by the run that started
            self.logger.log_hparams(flatten_config(config))

    def log_image(self, name: str, png_path: str | Path, step: int) -> None:
        import imageio.v3 as iio

        image = iio.imread(png_path)
        self.logger.experiment.add_image(
            name,
            image[..., :3] if image.ndim == 3 else image,
            global_step=step,
            dataformats="HWC" if image.ndim == 3 else "HW",
        )

    def close(self) -> None:
        self.logger.experiment.close()


LOGGER_NAMES = ("csv", "tensorboard", "wandb", "mlflow")  #: the ``logger`` names; BACKENDS says what each needs
SINKS = LOGGER_NAMES


def make_sinks(
    names: Sequence[str],
    run_dir: Path,
    columns: Sequence[str],
    resume_after: int | None = None,
    config: Mapping[str, Any] | None = None,
) -> list[MetricSink]:
    """Build the sinks named in ``logger`` (csv, tensorboard, wandb, mlflow; any subset).

    ``resume_after``: the iteration a resumed run continues from (the CSV keeps its rows up to it; wandb and
    mlflow continue their runs). ``config``: the resolved configuration, logged as hyper-parameters. If one
    sink fails to start, the ones already started are closed.
    """
    from scarlib.logging import hosted

    check_loggers(names)
    run_dir = Path(run_dir)
    builders = {
        "csv": lambda: CSVSink(run_dir / "metrics.csv", columns, resume_after),
        "tensorboard": lambda: TensorboardSink(run_dir, resume_after),
        "wandb": lambda: hosted.WandbSink(run_dir, resume_after),
        "mlflow": lambda: hosted.MLflowSink(run_dir, resume_after),
    }
    sinks: list[MetricSink] = []
    try:
        for name in names:
            sinks.append(builders[name]())
            if config is not None:
                sinks[-1].log_hparams(config)
    except BaseException:
        for sink in sinks:
            sink.close()
        raise
    return sinks


def log_recording(
    sinks: Sequence[MetricSink], recording: str | Path, step: int, out_dir: str | Path | None = None
) -> list[Path]:
    """Render an evaluation recording (its first environment) and hand it to the sinks that take media.

    Writes ``<stem>.png`` (the last frame; for sinks that take images: tensorboard, wandb, mlflow) and
    ``<stem>.gif`` (the episode; for sinks that take videos: wandb, mlflow) into ``out_dir`` (default
    ``<run_dir>/media``, beside ``recordings/``), logged as ``eval/last_frame`` and ``eval/episode``. Renders
    nothing when no sink takes media (``logger=[csv]``). Returns the files written.

    Example::

        log_recording(sinks, run_dir / "recordings" / "eval_iter000040.mcap", step=40)
    """
    images = [s for s in sinks if s.wants_media]
    videos = [s for s in sinks if s.wants_video]
    if not images and not videos:
        return []
    from scarlib.logging.mcap_recorder import read_recording
    from scarlib.logging.render import render_gif, render_png

    recording = Path(recording)
    rec = read_recording(recording)
    delta = float(rec.info["delta"]) if rec.info.get("delta") else None
    positions = rec.positions[:, 0]
    leader = rec.leader[:, 0] if rec.leader is not None else None
    out = Path(out_dir) if out_dir is not None else recording.parent.parent / "media"
    written = []
    if images:
        png = render_png(
            positions[-1],
            out / f"{recording.stem}.png",
            delta=delta,
            leader=None if leader is None else leader[-1],
            title=f"iteration {step}",
        )
        written.append(png)
        for sink in images:
            sink.log_image("eval/last_frame", png, step)
    if videos:
        gif = render_gif(positions, out / f"{recording.stem}.gif", delta=delta, leader=leader)
        written.append(gif)
        for sink in videos:
            sink.log_video("eval/episode", gif, step)
    return written
