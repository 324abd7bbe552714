"""Sinks of hosted experiment trackers, through TorchRL's loggers: W&B (offline by default) and MLflow.

Example::

    sinks = make_sinks(["csv", "wandb"], run_dir, columns)   # scarlib.logging.sinks builds these by name
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from scarlib.logging.sinks import MetricSink, flatten_config, logger_ids, save_logger_id, scalars


class WandbSink(MetricSink):
    """A Weights & Biases run in ``<run_dir>/wandb/`` through TorchRL's ``WandbLogger``.

    Offline by default (nothing leaves the machine; ``wandb sync <run_dir>/wandb/offline-run-*`` uploads it
    later); ``WANDB_MODE=online`` logs live. The project is ``WANDB_PROJECT`` (default ``scarlib``), the run name
    the run directory's name. A resumed run continues the same W&B run (its id is kept in ``loggers.json``).
    """

    wants_media = wants_video = True

    def __init__(self, run_dir: str | Path, resume_after: int | None = None) -> None:
        import wandb
        from torchrl.record.loggers import WandbLogger

        run_dir = Path(run_dir)
        run_id = logger_ids(run_dir).get("wandb") if resume_after is not None else None
        run_id = run_id or secrets.token_hex(4)  # 8 lowercase hex digits, a valid W&B run id
        offline = os.environ.get("WANDB_MODE", "offline") not in ("online", "run")
        self.logger = WandbLogger(
            exp_name=run_dir.name,
            offline=offline,
            save_dir=str(run_dir),
            id=run_id,
            project=os.environ.get("WANDB_PROJECT", "scarlib"),
            settings=wandb.Settings(console="off", silent=True),
        )
        self.run_id = run_id
        self.run_dir = Path(self.logger.experiment.dir).parent  # .../wandb/offline-run-<time>-<id>
        save_logger_id(run_dir, "wandb", run_id)

    def log(self, row: Mapping[str, float | int], step: int) -> None:
        self.logger.log_metrics(scalars(row), step=step)

    def log_hparams(self, config: Mapping[str, Any]) -> None:
        self.logger.log_hparams(dict(config))

    def log_image(self, name: str, png_path: str | Path, step: int) -> None:
        import wandb

        self.logger.log_metrics({name: wandb.Image(str(png_path))}, step=step)

    def log_video(self, name: str, gif_path: str | Path, step: int) -> None:
        import wandb

        self.logger.log_metrics({name: wandb.Video(str(gif_path), format="gif")}, step=step)

    def close(self) -> None:
        import wandb

        self.logger.close()
        if wandb.run is None:  # no other run of this process: stop W&B's service, so its files are complete
            wandb.teardown()


def _mlflow_logger_class():
    """TorchRL's ``MLFlowLogger`` that names its run and can continue an existing one (a resumed run)."""
    from torchrl.record.loggers import MLFlowLogger

    class ScarlibMLFlowLogger(MLFlowLogger):
        def __init__(
            self, exp_name: str, tracking_uri: str, *, run_name: str, run_id: str | None = None, **kwargs: Any
        ) -> None:
            self._run_name, self._run_id = run_name, run_id
            super().__init__(exp_name=exp_name, tracking_uri=tracking_uri, **kwargs)

        def _create_experiment(self):
            import mlflow

            nested = mlflow.active_run() is not None  # inside a user's own run (a notebook)
            if self._run_id is not None:
                self.id = mlflow.get_run(self._run_id).info.experiment_id
                return mlflow.start_run(run_id=self._run_id, nested=nested)
            name = self._mlflow_kwargs["name"]
            experiment = mlflow.get_experiment_by_name(name)
            # MLflow's default artifact location (inside the experiment), not TorchRL's store root
            self.id = experiment.experiment_id if experiment else mlflow.create_experiment(name)
            return mlflow.start_run(experiment_id=self.id, run_name=self._run_name, nested=nested)

    return ScarlibMLFlowLogger


class MLflowSink(MetricSink):
    """An MLflow run through TorchRL's ``MLFlowLogger``: by default a local file store ``<run_dir>/mlruns``.

    ``MLFLOW_TRACKING_URI`` (a server or a database) replaces the local store; the experiment is
    ``MLFLOW_EXPERIMENT_NAME`` (default ``scarlib``), the run name the run directory's name. MLflow ≥ 3.10 keeps
    its file store in maintenance mode behind ``MLFLOW_ALLOW_FILE_STORE=true``, which this sink sets for a
    ``file:`` store. Parameters are the flattened resolved configuration (``task.n_agents``, ...), logged once;
    a resumed run continues the same MLflow run.
    """

    wants_media = wants_video = True
    MAX_PARAM_LENGTH = 6000  # MLflow's limit on a parameter value

    def __init__(self, run_dir: str | Path, resume_after: int | None = None) -> None:
        run_dir = Path(run_dir)
        self.tracking_uri = os.environ.get("MLFLOW_TRACKING_URI") or (run_dir / "mlruns").resolve().as_uri()
        if self.tracking_uri.startswith("file:"):
            os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
        self.resumed = resume_after is not None
        run_id = logger_ids(run_dir).get("mlflow") if self.resumed else None
        self.logger = _mlflow_logger_class()(
            exp_name=os.environ.get("MLFLOW_EXPERIMENT_NAME", "scarlib"),
            tracking_uri=self.tracking_uri,
            run_name=run_dir.name,
            run_id=run_id,
        )
        self.run_id = self.logger.experiment.info.run_id
        save_logger_id(run_dir, "mlflow", self.run_id)

    def log(self, row: Mapping[str, float | int], step: int) -> None:
        self.logger.log_metrics(scalars(row), step=step)

    def log_hparams(self, config: Mapping[str, Any]) -> None:
        if self.resumed:  # MLflow refuses to change a logged parameter (trainer.iterations may have changed)
            return
        params = {k: str(v)[: self.MAX_PARAM_LENGTH] for k, v in flatten_config(config).items()}
        self.logger.log_hparams(params)

    def _artifact(self, path: str | Path, folder: str) -> None:
        import mlflow

        mlflow.log_artifact(str(path), artifact_path=folder, run_id=self.run_id)

    def log_image(self, name: str, png_path: str | Path, step: int) -> None:
        self._artifact(png_path, f"images/{name}")

    def log_video(self, name: str, gif_path: str | Path, step: int) -> None:
        self._artifact(gif_path, f"videos/{name}")

    def close(self) -> None:
        import mlflow

        active = mlflow.active_run()
        if active is not None and active.info.run_id == self.run_id:
            mlflow.end_run()
