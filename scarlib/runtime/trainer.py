"""The training loop: collector → algorithm.process → algorithm.update → sinks, eval, checkpoints.

It knows the :class:`~scarlib.algorithms.Algorithm` interface only and never branches on its name.
"""

from __future__ import annotations

import json
import platform
import random
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType

from scarlib.logging.sinks import CSVSink, make_sinks
from scarlib.runtime.checkpoint import load_checkpoint, save_checkpoint
from scarlib.runtime.config import build_algorithm, build_env, validate_config
from scarlib.runtime.cpu import configure_cpu
from scarlib.runtime.evaluation import final_metrics, greedy_rollout

TIMING_COLUMNS = ["iteration", "wall_s", "collect_s", "train_s", "eval_s", "agent_steps_per_s"]
EVAL_METRICS = ("nn_dist_mean", "nn_dist_min", "min_pair_distance", "collision_fraction", "reward_mean")


class NumericError(RuntimeError):
    """A NaN or inf reached a loss or a metric."""


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def versions() -> dict[str, str]:
    import hydra
    import tensordict
    import torchrl

    from scarlib import __version__

    return {"python": platform.python_version(), "torch": torch.__version__, "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__, "hydra": hydra.__version__, "scarlib": __version__}


def git_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class Trainer:
    """One experiment in one run directory.

    Example::

        cfg = compose_config(["experiment=tiny"])
        summary = Trainer(cfg, Path("outputs/demo"), command="scarlib-train experiment=tiny").run()
    """

    def __init__(self, cfg: DictConfig, run_dir: Path, command: str = "scarlib-train") -> None:
        validate_config(cfg)
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.command = command
        configure_cpu(cfg.threads)
        seed_everything(cfg.seed)
        t = cfg.trainer
        self.env = build_env(cfg.task, cfg.observation, t.num_envs, seed=cfg.seed, device=cfg.device)
        self.algorithm = build_algorithm(cfg, self.env)
        self.eval_env = build_env(cfg.task, cfg.observation, t.eval_envs, seed=t.eval_seed, device=cfg.device,
                                  **self.env.task.evaluation_overrides())
        self.eval_steps = t.eval_steps or self.env.task.episode_length
        self.n_agents = self.env.n_agents
        self.components = list(self.env.task.reward_components)
        eval_keys = list(EVAL_METRICS) + [k for k in self.env.task.metric_names() if k not in EVAL_METRICS]
        self.columns = (["iteration", "frames", "agent_steps", "reward_mean"]
                        + [f"{c}_mean" for c in self.components]
                        + list(self.algorithm.loss_keys) + list(self.algorithm.exploration_keys)
                        + [f"eval_{k}" for k in eval_keys])
        self.iteration = 0
        self.frames = 0
        self.wall_s = 0.0
        self.last_eval: dict[str, float] | None = None
        self.final: dict[str, Any] = {}

    # -- pieces ---------------------------------------------------------------------------------
    def _collector(self, remaining_iterations: int) -> Collector:
        fpb = self.cfg.trainer.frames_per_batch
        return Collector(self.env, self.algorithm.collection_policy, frames_per_batch=fpb,
                         total_frames=fpb * remaining_iterations, device=self.cfg.device,
                         exploration_type=ExplorationType.RANDOM, trust_policy=True)

    def evaluate(self) -> dict[str, float]:
        """Greedy policy on the fixed evaluation layouts (the eval env is re-seeded every time)."""
        policy = self.algorithm.policy_for(self.n_agents)
        self.eval_env.set_seed(self.cfg.trainer.eval_seed)
        recorder = None
        if self.cfg.trainer.record_eval:
            from scarlib.logging.mcap_recorder import McapRecorder

            path = self.run_dir / "recordings" / f"eval_iter{self.iteration:06d}.mcap"
            path.parent.mkdir(parents=True, exist_ok=True)
            meta = {"config": OmegaConf.to_yaml(self.cfg), "seed": str(self.cfg.seed),
                    "eval_seed": str(self.cfg.trainer.eval_seed), "iteration": str(self.iteration)}
            recorder = McapRecorder(path, metadata=meta, delta=float(self.env.task.delta))
        try:
            series = greedy_rollout(policy, self.eval_env, self.eval_steps, recorder=recorder)
        finally:
            if recorder is not None:
                recorder.close()
        return final_metrics(series)

    def state_dict(self, collector: Collector) -> dict[str, Any]:
        return {
            "iteration": self.iteration, "frames": self.frames, "wall_s": self.wall_s,
            "config": OmegaConf.to_container(self.cfg, resolve=True),
            "algorithm": self.algorithm.state_dict(),
            "env": self.env.state_dict(),
            "carrier": collector._carrier.clone() if getattr(collector, "_carrier", None) is not None else None,
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
            "last_eval": self.last_eval, "command": self.command,
        }

    def load_state_dict(self, state: dict[str, Any], collector: Collector) -> None:
        self.iteration, self.frames, self.wall_s = state["iteration"], state["frames"], state["wall_s"]
        self.algorithm.load_state_dict(state["algorithm"])
        self.env.load_state_dict(state["env"])
        if state.get("carrier") is not None:
            collector._carrier.update(state["carrier"])
        torch.set_rng_state(state["rng"]["torch"])
        np.random.set_state(state["rng"]["numpy"])
        random.setstate(state["rng"]["python"])
        self.last_eval = state.get("last_eval")

    @staticmethod
    def _check_finite(row: dict[str, Any], iteration: int) -> None:
        for key, value in row.items():
            if isinstance(value, float) and not np.isfinite(value):
                raise NumericError(
                    f"{key}={value} at iteration {iteration}: a non-finite value reached a loss or metric; "
                    "the run stopped and its last good checkpoint is kept"
                )

    # -- the loop -------------------------------------------------------------------------------
    def run(self, resume: str | None = None) -> dict[str, Any]:
        t = self.cfg.trainer
        state = load_checkpoint(resume) if resume else None
        start = state["iteration"] if state else 0
        collector = self._collector(t.iterations - start)
        if state:
            self.load_state_dict(state, collector)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        sinks = make_sinks(self.cfg.logger, self.run_dir, self.columns, resume_after=start if state else None)
        timings = CSVSink(self.run_dir / "timings.csv", TIMING_COLUMNS, resume_after=start if state else None)
        from scarlib.logging.progress import Progress

        progress = Progress(t.iterations, desc="train", enabled=self.cfg.progress)
        progress.update(start)
        agent_steps_per_frame = self.n_agents
        try:
            tick = time.perf_counter()
            for batch in collector:
                collect_s = time.perf_counter() - tick
                self.iteration += 1
                self.frames += batch.numel()
                t0 = time.perf_counter()
                self.algorithm.process(batch)
                losses = self.algorithm.update()
                self.algorithm.end_iteration()
                train_s = time.perf_counter() - t0
                collector.update_policy_weights_()
                nxt = batch.get("next")
                row: dict[str, Any] = {
                    "iteration": self.iteration, "frames": self.frames,
                    "agent_steps": self.frames * agent_steps_per_frame,
                    "reward_mean": float(nxt.get(("agents", "reward")).mean()),
                }
                for c in self.components:
                    row[f"{c}_mean"] = float(nxt.get(("agents", "info", c)).mean())
                row.update(losses)
                row.update(self.algorithm.exploration())
                eval_s = 0.0
                if t.eval_every and (self.iteration % t.eval_every == 0 or self.iteration == t.iterations):
                    t1 = time.perf_counter()
                    self.last_eval = self.evaluate()
                    row.update(self.last_eval)
                    eval_s = time.perf_counter() - t1
                self._check_finite(row, self.iteration)
                wall = collect_s + train_s + eval_s
                self.wall_s += wall
                for sink in sinks:
                    sink.log(row, step=self.iteration)
                agent_steps = batch.numel() * agent_steps_per_frame
                timings.log({"iteration": self.iteration, "wall_s": wall, "collect_s": collect_s, "train_s": train_s,
                             "eval_s": eval_s, "agent_steps_per_s": agent_steps / max(1e-9, collect_s + train_s)},
                            step=self.iteration)
                self.final = row
                progress.update(1, reward=f"{row['reward_mean']:.3f}",
                                fps=f"{batch.numel() * agent_steps_per_frame / max(1e-9, wall):.0f}")
                if (t.checkpoint_every and self.iteration % t.checkpoint_every == 0) or self.iteration == t.iterations:
                    save_checkpoint(self.state_dict(collector), self.run_dir / "checkpoints", self.iteration,
                                    keep=t.keep_checkpoints)
                tick = time.perf_counter()
        finally:
            progress.close()
            collector.shutdown()
            for sink in [*sinks, timings]:
                sink.close()
        summary = {
            "seed": self.cfg.seed, "frames": self.frames, "agent_steps": self.frames * agent_steps_per_frame,
            "wall_s": self.wall_s, "final": self.final, "eval": self.last_eval, "versions": versions(),
            "git_commit": git_commit(), "command": self.command, "python_executable": sys.executable,
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary


def command_line(overrides: list[str]) -> str:
    """The exact command that regenerates a run (its Hydra overrides)."""
    return " ".join(["scarlib-train", *(shlex.quote(o) for o in overrides)])
