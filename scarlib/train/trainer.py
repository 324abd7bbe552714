"""The training loop: collector → algorithm.process → algorithm.update → sinks, eval, checkpoints.

It knows the :class:`~scarlib.algorithms.Algorithm` interface only and never branches on its name.
"""

from __future__ import annotations

import json
import logging
import random
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector, MultiSyncCollector

from scarlib.algorithms.base import NumericError, memory_size
from scarlib.config.build import build_algorithm, build_env, validate_config
from scarlib.evaluate.rollout import final_metrics, recorded, rollout
from scarlib.logging.sinks import log_recording, make_sinks
from scarlib.runs.checkpoint import (
    CheckpointError,
    StorageError,
    load_checkpoint,
    resolve_checkpoint,
    run_directory_of,
    save_checkpoint,
    storage_error,
    write_atomically,
)
from scarlib.runs.export import export_policy
from scarlib.runs.provenance import git_commit, git_modified, versions
from scarlib.runs.rundir import RunLock, command_line, keep_failure, write_failure
from scarlib.stopping import stop_point, stops_deferred
from scarlib.train.callbacks import TrainerCallback, builtin_callbacks
from scarlib.train.collection import RayCollection, build_collector, seed_everything
from scarlib.train.collector_state import pending_observation, restore_pending_observation
from scarlib.train.guards import (
    CollectorError,
    RunFinished,
    batches,
    check_finite,
    check_space,
    raise_if_non_finite,
    workers_watched,
)

if TYPE_CHECKING:
    from scarlib.logging.live import LiveView


log = logging.getLogger("scarlib.train")

__all__ = ["Trainer", "TrainerCallback", "agent_mean", "NumericError", "CollectorError", "RunFinished", "command_line"]


#: Settings a resume may change (they do not change what the run computes up to its checkpoint).
RESUMABLE_KEYS = ("trainer.iterations", "progress")


def agent_mean(values: torch.Tensor, alive: torch.Tensor | None = None) -> float:
    """The mean of a per-agent batch entry (``[..., N, 1]``, e.g. ``("next", "agents", "reward")``); in an open
    population (``alive``: the ``("next", "agents", "alive")`` mask of the same shape) over the agents alive in the
    state the value was computed on: a dead agent's 0 (its absorbing state) is not averaged in. 0 when none is.

    Example::

        agent_mean(torch.tensor([[1.0], [3.0], [0.0]]), torch.tensor([[True], [True], [False]]))   # 2.0
    """
    if alive is None:  # a closed population: the plain mean, as it always was
        return float(values.mean())
    mask = alive.expand_as(values)
    return float(torch.where(mask, values, 0.0).sum() / mask.sum().clamp_min(1))


class Trainer:
    """One experiment in one run directory.

    Example::

        cfg = compose_config(["experiment=tiny"])
        summary = Trainer(cfg, Path("outputs/demo"), command="scarlib-train experiment=tiny").run()
    """

    def __init__(
        self,
        cfg: DictConfig,
        run_dir: Path,
        command: str = "scarlib-train",
        callbacks: list[TrainerCallback] | None = None,
    ) -> None:
        validate_config(cfg)
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.command = command
        # the code this process runs is the checkout as it starts: a later commit must not be credited with it
        self.provenance = {"git_commit": git_commit(), "git_modified": git_modified()}
        seed_everything(cfg.seed)
        t = cfg.trainer
        memory = memory_size(cfg.model)
        self.env = build_env(cfg.task, cfg.observation, t.num_envs, seed=cfg.seed, device=cfg.device, memory=memory)
        self.algorithm = build_algorithm(cfg, self.env)
        self.eval_env = build_env(
            cfg.task,
            cfg.observation,
            t.eval_envs,
            seed=t.eval_seed,
            device=cfg.device,
            memory=memory,
            **self.env.task.evaluation_overrides(),
        )
        self.eval_steps = t.eval_steps or self.env.task.episode_length
        self.n_agents = self.env.n_agents
        self.components = list(self.env.task.reward_components)
        self.callbacks: list[TrainerCallback] = [*builtin_callbacks(cfg), *(callbacks or [])]
        if cfg.mode.get("gossip") is not None:  # a federated mode brings its parameter gossip
            from hydra.utils import instantiate

            self.callbacks.append(instantiate(cfg.mode.gossip))
        eval_keys = [*self.env.task.metric_names(), "reward_mean"]
        self.columns = (
            ["iteration", "frames", "agent_steps", "reward_mean"]
            + [f"{c}_mean" for c in self.components]
            + list(self.algorithm.loss_keys)
            + list(self.algorithm.diagnostic_keys)
            + [c for cb in self.callbacks for c in cb.columns]
            + [f"eval_{k}" for k in eval_keys]
        )
        self.iteration = 0
        self.frames = 0
        self.wall_s = 0.0
        self.last_eval: dict[str, float] | None = None
        self.final: dict[str, Any] = {}
        self.last_checkpoint: Path | None = None
        self._resume_state: dict[str, Any] | None = None
        self._restart = False  # Trainer.restart: the metrics files start again
        self.resume_after: int | None = None  # the iteration whose rows the metrics files keep (None: a new run)
        self.live: LiveView | None = None  # a LiveView while run() serves evaluations to the Foxglove app (live=true)

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, overrides: dict[str, Any] | None = None, command: str | None = None
    ) -> Trainer:
        """The trainer of the run that ``path`` (a run directory or a checkpoint in it) belongs to, set to resume.

        The checkpoint is loaded once. ``overrides`` may change only :data:`RESUMABLE_KEYS`, e.g.
        ``{"trainer.iterations": 120}`` to extend a finished run.

        Example::

            summary = Trainer.from_checkpoint("outputs/runs/x", {"trainer.iterations": 120}).run()
        """
        run_dir = run_directory_of(path)
        state = load_checkpoint(path)
        cfg = OmegaConf.create(state["config"])
        for key, value in (overrides or {}).items():
            if key not in RESUMABLE_KEYS:
                raise ValueError(
                    f"{key} cannot change when resuming (the run's own config is used); allowed: {list(RESUMABLE_KEYS)}"
                )
            OmegaConf.update(cfg, key, value)
        cfg.resume = None
        done, wanted = int(state["iteration"]), int(cfg.trainer.iterations)
        if wanted < done:
            raise ValueError(
                f"trainer.iterations={wanted} is below the checkpoint's iteration {done}; "
                f"allowed: trainer.iterations >= {done}"
            )
        command = command or state.get("command", "scarlib-train")
        if "trainer.iterations" in (overrides or {}) and wanted != done:  # the command now regenerates M iterations
            command = f"{command} trainer.iterations={wanted}"
        trainer = cls(cfg, run_dir, command=command)
        trainer._resume_state = state
        trainer.last_checkpoint = resolve_checkpoint(path)
        return trainer

    @classmethod
    def restart(cls, run_dir: str | Path, overrides: dict[str, Any] | None = None) -> Trainer:
        """The trainer of a run that stopped before its first checkpoint, set to start again in place (iteration 1)
        from the run's own ``.hydra/config.yaml``; its metrics files are rewritten from the start.

        Example::

            summary = Trainer.restart("outputs/runs/x").run()
        """
        run_dir = Path(run_dir)
        cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
        assert isinstance(cfg, DictConfig)
        for key, value in (overrides or {}).items():
            if key not in RESUMABLE_KEYS:
                raise ValueError(f"{key} cannot change when resuming; allowed: {list(RESUMABLE_KEYS)}")
            OmegaConf.update(cfg, key, value)
        cfg.resume = None
        recorded = run_dir / ".hydra" / "overrides.yaml"
        command = command_line([str(o) for o in OmegaConf.load(recorded)]) if recorded.is_file() else "scarlib-train"
        trainer = cls(cfg, run_dir, command=command)
        trainer._restart = True
        return trainer

    # -- pieces ---------------------------------------------------------------------------------
    def _collector(self, remaining_iterations: int) -> Collector | MultiSyncCollector | RayCollection:
        return build_collector(self.cfg, self.env, self.algorithm.collection_policy, remaining_iterations)

    def evaluate(self) -> dict[str, float]:
        """Greedy policy on the fixed evaluation layouts (the eval env is re-seeded every time)."""
        policy = self.algorithm.policy_for(self.n_agents)
        self.eval_env.set_seed(self.cfg.trainer.eval_seed)
        path, meta = None, {}
        if self.cfg.trainer.record_eval:  # the metadata (the whole config as YAML) only for a recording
            path = self.run_dir / "recordings" / f"eval_iter{self.iteration:06d}.mcap"
            meta = {
                "config": OmegaConf.to_yaml(self.cfg),
                "seed": str(self.cfg.seed),
                "eval_seed": str(self.cfg.trainer.eval_seed),
                "iteration": str(self.iteration),
            }
        with recorded(path, meta, delta=float(self.env.task.delta), steps=self.eval_steps, live=self.live) as sink:
            series = rollout(policy, self.eval_env, self.eval_steps, recorder=sink)
        return final_metrics(series)

    def state_dict(self, collector: Collector) -> dict[str, Any]:
        return {
            "iteration": self.iteration,
            "frames": self.frames,
            "wall_s": self.wall_s,
            "config": OmegaConf.to_container(self.cfg, resolve=True),
            "algorithm": self.algorithm.state_dict(),
            "env": self.env.state_dict(),
            "carrier": pending_observation(collector) if isinstance(collector, Collector) else None,
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
            "last_eval": self.last_eval,
            "command": self.command,
            "callbacks": {type(cb).__name__: st for cb in self.callbacks if (st := cb.state_dict())},
        }

    def load_state_dict(self, state: dict[str, Any], collector: Collector) -> None:
        self.iteration, self.frames, self.wall_s = state["iteration"], state["frames"], state["wall_s"]
        self.algorithm.load_state_dict(state["algorithm"])
        self.env.load_state_dict(state["env"])
        if state["carrier"] is not None and isinstance(collector, Collector):
            restore_pending_observation(collector, state["carrier"])
        elif isinstance(collector, (MultiSyncCollector, RayCollection)):
            log.warning(
                "resuming with %d collector workers: their episodes restart (the metrics after the resume "
                "are not those of an uninterrupted run)",
                self.cfg.trainer.collector_workers,
            )
        torch.set_rng_state(state["rng"]["torch"])
        np.random.set_state(state["rng"]["numpy"])
        random.setstate(state["rng"]["python"])
        self.last_eval = state.get("last_eval")
        saved = dict(state["callbacks"])
        for cb in self.callbacks:
            if type(cb).__name__ in saved:
                cb.load_state_dict(saved.pop(type(cb).__name__))
        if saved:
            raise CheckpointError(f"the checkpoint holds state of callbacks {sorted(saved)} that this run lacks")

    def kept(self) -> str:
        """What is left on disk to resume from, said truthfully."""
        if self.last_checkpoint is None:
            return "no checkpoint was written yet (nothing to resume from)"
        return f"the last good checkpoint, {self.last_checkpoint.name}, is kept"

    def _write_failure(self, error: BaseException) -> None:
        write_failure(self.run_dir, error, self.iteration, self.kept(), self.command)

    # -- the loop -------------------------------------------------------------------------------
    def run(self, resume: str | Path | None = None) -> dict[str, Any]:
        """Train to ``trainer.iterations`` (continuing from a checkpoint when resuming); return the summary.

        One writer per run directory: a second process is refused (:class:`~scarlib.runs.rundir.
        RunDirectoryError`) before anything is written. A resumed run that is already finished raises
        :class:`RunFinished` and changes nothing. A failure writes ``failure.json`` and keeps earlier files.
        """
        t = self.cfg.trainer
        if resume is not None and self._resume_state is None:
            if run_directory_of(resume).resolve() != self.run_dir.resolve():
                raise CheckpointError(f"checkpoint {resume} belongs to another run directory than {self.run_dir}")
            self._resume_state = load_checkpoint(resume)
            self.last_checkpoint = resolve_checkpoint(resume)
        state, self._resume_state = self._resume_state, None
        start = state["iteration"] if state else 0
        if state is not None and start >= t.iterations:
            raise RunFinished(
                f"run {self.run_dir} is finished at iteration {start} (trainer.iterations={t.iterations}); "
                f"nothing was changed. To extend it: scarlib-train resume={self.run_dir} trainer.iterations=M "
                f"with M > {start}"
            )
        with RunLock(self.run_dir, command=self.command):
            try:
                return self._run(state, start)
            except (NumericError, StorageError, CheckpointError) as err:
                self._write_failure(err)
                raise
            except OSError as err:
                failure = storage_error(err, self.run_dir)
                self._write_failure(failure)
                raise failure from err
            except Exception as err:  # anything else (a dead worker, a bug): recorded as well, then reported
                self._write_failure(err)
                raise

    def _run(self, state: dict[str, Any] | None, start: int) -> dict[str, Any]:
        t = self.cfg.trainer
        collector = self._collector(t.iterations - start)
        if state:
            try:
                self.load_state_dict(state, collector)
            except CheckpointError:
                raise
            except (KeyError, ValueError, TypeError, RuntimeError) as err:
                raise CheckpointError(
                    f"checkpoint {self.last_checkpoint} does not fit this run "
                    f"({type(err).__name__}: {err}); nothing was changed"
                ) from None
            check_space(self.run_dir, self.last_checkpoint)
        c = self.cfg
        log.info(
            "%s %s/%s/%s, %d agents, iterations %d..%d, in %s",
            "resuming" if state else "training",
            c.task.name,
            c.algorithm.name,
            c.mode.name,
            self.n_agents,
            start + 1,
            t.iterations,
            self.run_dir,
        )
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.resume_after = start if state else (0 if self._restart else None)
        if self.resume_after is not None:
            keep_failure(self.run_dir, start)
        config = cast(dict[str, Any], OmegaConf.to_container(self.cfg, resolve=True))
        self.sinks = make_sinks(self.cfg.logger, self.run_dir, self.columns, self.resume_after, config=config)
        started: list[TrainerCallback] = []
        try:
            for cb in self.callbacks:
                cb.on_train_start(self, start)
                started.append(cb)
            with stops_deferred():
                for batch, collect_s in batches(self, collector):
                    self._iteration(batch, collect_s, collector)
        finally:
            collector.shutdown()
            for cb in reversed(started):
                cb.on_train_end(self)
            for sink in self.sinks:
                sink.close()
        return self._finish()

    def _iteration(self, batch: Any, collect_s: float, collector: Any) -> None:
        """One iteration: update on the batch → log → evaluate → checkpoint."""
        stop_point()  # a pending SIGTERM / Ctrl-C: the iteration is not counted, the last checkpoint stays
        self.iteration += 1
        self.frames += batch.numel()
        t0 = time.perf_counter()
        losses = self._update(batch, collector)
        train_s = time.perf_counter() - t0
        with workers_watched(self, collector):  # TorchRL waits for every worker's acknowledgement
            collector.update_policy_weights_()
        row = self._row(batch, losses)
        eval_s = self._evaluate_if_due(row)
        check_finite(row, self.iteration, self.kept())
        wall = collect_s + train_s + eval_s
        self.wall_s += wall
        for sink in self.sinks:
            sink.log(row, step=self.iteration)
        timing = {
            "iteration": self.iteration,
            "wall_s": wall,
            "collect_s": collect_s,
            "train_s": train_s,
            "eval_s": eval_s,
            "agent_steps_per_s": batch.numel() * self.n_agents / max(1e-9, collect_s + train_s),
        }
        for cb in self.callbacks:
            cb.on_iteration_logged(self, row, timing)
        self.final = row
        t = self.cfg.trainer
        if (t.checkpoint_every and self.iteration % t.checkpoint_every == 0) or self.iteration == t.iterations:
            self.last_checkpoint = save_checkpoint(
                self.state_dict(collector), self.run_dir / "checkpoints", self.iteration, keep=t.keep_checkpoints
            )

    def _update(self, batch: Any, collector: Any) -> dict[str, float]:
        """The training phase: the algorithm's ``process``, ``update`` and ``end_iteration``, between the hooks."""
        for cb in self.callbacks:
            cb.on_update_start(self)
        self.algorithm.process(batch)
        try:
            losses = self.algorithm.update()
        except NumericError as err:
            raise NumericError(f"{err} (iteration {self.iteration}); the run stopped and {self.kept()}") from None
        except (RuntimeError, ValueError) as err:
            raise_if_non_finite(self, collector, err, "the update")
            raise
        self.algorithm.end_iteration()
        for cb in self.callbacks:
            cb.on_update_end(self)
        return losses

    def _row(self, batch: Any, losses: dict[str, float]) -> dict[str, Any]:
        """The iteration's metrics row: counters, the batch's rewards, losses, diagnostics, callbacks' columns."""
        nxt = batch.get("next")
        alive = nxt.get(("agents", "alive"), None)  # open populations only: the means are over the alive agents
        row: dict[str, Any] = {
            "iteration": self.iteration,
            "frames": self.frames,
            "agent_steps": self.frames * self.n_agents,
            "reward_mean": agent_mean(nxt.get(("agents", "reward")), alive),
        }
        for c in self.components:
            row[f"{c}_mean"] = agent_mean(nxt.get(("agents", "info", c)), alive)
        row.update(losses)
        row.update(self.algorithm.diagnostics())
        for cb in self.callbacks:
            cb.on_iteration_end(self, row)
        return row

    def _evaluate_if_due(self, row: dict[str, Any]) -> float:
        """The periodic evaluation (and its recording, rendered for the sinks that take media) into ``row``; its
        seconds (0 when none is due)."""
        t = self.cfg.trainer
        if not t.eval_every or (self.iteration % t.eval_every and self.iteration != t.iterations):
            return 0.0
        start = time.perf_counter()
        self.last_eval = self.evaluate()
        if self.cfg.trainer.record_eval:
            recording = self.run_dir / "recordings" / f"eval_iter{self.iteration:06d}.mcap"
            log_recording(self.sinks, recording, self.iteration)
        row.update(self.last_eval)
        for cb in self.callbacks:
            cb.on_evaluation(self, self.last_eval)
        log.info("iteration %d: %s", self.iteration, " ".join(f"{k}={v:.4g}" for k, v in self.last_eval.items()))
        return time.perf_counter() - start

    def _finish(self) -> dict[str, Any]:
        """policy.pt2 and summary.json of a run that reached ``trainer.iterations``."""
        export_policy(self.algorithm, self.n_agents, self.run_dir)  # policy.pt2: usable without scarlib
        summary = {
            "status": "finished",
            "iteration": self.iteration,
            "seed": self.cfg.seed,
            "frames": self.frames,
            "agent_steps": self.frames * self.n_agents,
            "wall_s": self.wall_s,
            "final": self.final,
            "eval": self.last_eval,
            "metric_directions": {**self.env.task.metric_directions(), "reward_mean": 1},
            "versions": versions(),
            **self.provenance,
            "command": self.command,
            "python_executable": sys.executable,
        }
        write_atomically(self.run_dir / "summary.json", json.dumps(summary, indent=2).encode())
        log.info("finished at iteration %d (%.1f s of training); summary.json written", self.iteration, self.wall_s)
        return summary
