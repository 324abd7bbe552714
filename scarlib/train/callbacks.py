"""Training callbacks: the hooks of the training loop, and the side channels built on them (progress bar,
``timings.csv``, the live view). The loop itself only collects, updates, logs, evaluates and checkpoints."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

from scarlib.logging.sinks import CSVSink

if TYPE_CHECKING:
    from scarlib.train.trainer import Trainer

log = logging.getLogger("scarlib.train")

TIMING_COLUMNS = ["iteration", "wall_s", "collect_s", "train_s", "eval_s", "agent_steps_per_s"]


class TrainerCallback:
    """A hook into the training loop; override what you need. ``columns`` are the metrics it adds to each row.

    ``on_train_start`` once; then each iteration: ``on_update_start`` → the training phase (the algorithm's
    ``process``, ``update`` and ``end_iteration``: what ``train_s`` times) → ``on_update_end`` →
    ``on_iteration_end`` (may add ``columns`` to the row) → evaluation, ``on_evaluation`` → the metric sinks →
    ``on_iteration_logged`` (timings, progress) → the checkpoint; ``on_train_end`` once, even when training stops
    early. A callback with state returns it from ``state_dict`` (saved in checkpoints under its class name,
    restored on resume).

    Example::

        class PrintReward(TrainerCallback):
            def on_iteration_logged(self, trainer, row, timing):
                print(trainer.iteration, row["reward_mean"], timing["train_s"])

        Trainer(cfg, run_dir, callbacks=[PrintReward()]).run()
    """

    columns: tuple[str, ...] = ()

    def on_train_start(self, trainer: Trainer, start: int) -> None:
        """Before the first iteration of this process (``start``: the iteration a resume continues from)."""

    def on_train_end(self, trainer: Trainer) -> None:
        """After the last iteration, or when training stops early (always called once ``on_train_start`` was)."""

    def on_update_start(self, trainer: Trainer) -> None:
        """Before the training phase of an iteration (the algorithm's ``process`` of the batch, then its updates)."""

    def on_update_end(self, trainer: Trainer) -> None:
        """After the training phase of an iteration (the optimizer steps and ``end_iteration``)."""

    def on_iteration_end(self, trainer: Trainer, row: dict[str, Any]) -> None:
        """After the update, before the iteration's evaluation; may add its ``columns`` to ``row``."""

    def on_evaluation(self, trainer: Trainer, metrics: dict[str, float]) -> None:
        """After a periodic evaluation, with its metrics."""

    def on_iteration_logged(self, trainer: Trainer, row: dict[str, Any], timing: dict[str, float]) -> None:
        """After the iteration's row and timings were written."""

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class Timings(TrainerCallback):
    """``timings.csv``: each iteration's seconds (collect, train, eval) and agent-steps per second."""

    def on_train_start(self, trainer: Trainer, start: int) -> None:
        self.sink = CSVSink(trainer.run_dir / "timings.csv", TIMING_COLUMNS, resume_after=trainer.resume_after)

    def on_iteration_logged(self, trainer: Trainer, row: dict[str, Any], timing: dict[str, float]) -> None:
        self.sink.log(timing, step=trainer.iteration)

    def on_train_end(self, trainer: Trainer) -> None:
        self.sink.close()


class ProgressBar(TrainerCallback):
    """A progress bar (a plain throttled line off a terminal) with the reward and agent-steps per second."""

    def on_train_start(self, trainer: Trainer, start: int) -> None:
        from scarlib.logging.progress import Progress

        self.bar = Progress(trainer.cfg.trainer.iterations, desc="train", enabled=trainer.cfg.progress)
        self.bar.update(start)

    def on_iteration_logged(self, trainer: Trainer, row: dict[str, Any], timing: dict[str, float]) -> None:
        fps = timing["agent_steps_per_s"] * (timing["collect_s"] + timing["train_s"]) / max(1e-9, timing["wall_s"])
        self.bar.update(1, reward=f"{row['reward_mean']:.3f}", fps=f"{fps:.0f}")

    def on_train_end(self, trainer: Trainer) -> None:
        self.bar.close()


class LiveViewServer(TrainerCallback):
    """``live=true``: serve each periodic evaluation to the Foxglove app while training (:class:`LiveView`)."""

    def on_train_start(self, trainer: Trainer, start: int) -> None:
        from scarlib.logging.live import LiveView

        c = trainer.cfg
        trainer.live = LiveView(c.live_port, delta=float(trainer.env.task.delta), max_clients=c.live_max_clients)
        log.info("live view: in the Foxglove app, Open connection -> %s", trainer.live.url)

    def on_train_end(self, trainer: Trainer) -> None:
        if trainer.live is not None:
            trainer.live.close()  # bounded: it never waits on a client
            trainer.live = None


def builtin_callbacks(cfg: Any) -> list[TrainerCallback]:
    """The side channels a run's config asks for, in the order they run (before the user's callbacks)."""
    return [Timings(), ProgressBar(), *([LiveViewServer()] if cfg.get("live") else [])]
