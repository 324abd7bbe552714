"""Runs written before a key was renamed still resume and evaluate (scarlib.runtime.config.RENAMED_KEYS)."""

from __future__ import annotations

import csv

import torch
from omegaconf import OmegaConf

from scarlib.runtime.config import compose_config, upgrade_config
from scarlib.runtime.eval_run import evaluate_run
from scarlib.runtime.trainer import Trainer

FAST = [
    "experiment=tiny",
    "logger=[csv]",
    "progress=false",
    "algorithm.updates_per_iteration=2",
    "threads=1",
    "trainer.iterations=2",
]


def test_upgrade_renames_and_keeps_the_value():
    cfg = upgrade_config(OmegaConf.create({"algorithm": {"max_grad_norm": 0.5, "lr": 1e-3, "batch_size": 32}}))
    # (no _target_: nothing is added, the constructor that would take the added keys is unknown)
    assert OmegaConf.to_container(cfg) == {"algorithm": {"lr": 1e-3, "grad_clip": 0.5, "minibatch_size": 32}}
    same = upgrade_config(OmegaConf.create({"algorithm": {"grad_clip": 0.5}}))
    assert OmegaConf.to_container(same) == {"algorithm": {"grad_clip": 0.5}}


def test_added_keys_get_the_value_older_runs_had_and_only_where_the_task_takes_them():
    def saved(task: str):  # as a checkpoint holds it: a plain container
        return OmegaConf.create(OmegaConf.to_container(compose_config([f"task={task}"]), resolve=True))

    flocking, leader = saved("flocking"), saved("leader")
    for cfg in (flocking, leader):
        del cfg.model["linear"], cfg.trainer["collector_workers"]
        del cfg.algorithm["lr_anneal_iterations"], cfg.algorithm["lr_end"], cfg.algorithm["dueling"]
        del cfg.algorithm["n_steps"]
    for key in ("train_spawn_scale", "train_leader_scale"):
        del leader.task[key]
    upgrade_config(flocking)
    upgrade_config(leader)
    assert flocking.model.linear == leader.model.linear == "widening"  # what every MLP used before the option
    assert flocking.trainer.collector_workers == leader.trainer.collector_workers == 1
    assert (flocking.algorithm.lr_anneal_iterations, flocking.algorithm.lr_end) == (0, None)
    assert flocking.algorithm.dueling is False  # DQN's one Q-value per output
    assert flocking.algorithm.n_steps == 1  # one-step targets
    ppo = saved("flocking")
    ppo.algorithm = OmegaConf.create(OmegaConf.to_container(compose_config(["algorithm=ppo"]).algorithm, resolve=True))
    del ppo.algorithm["lr_end"]
    upgrade_config(ppo)
    assert ppo.algorithm.lr_end is None
    assert "dueling" not in ppo.algorithm and "n_steps" not in ppo.algorithm  # PPO's constructor takes neither
    assert "train_spawn_scale" not in flocking.task  # Flocking does not take it
    assert (leader.task.train_spawn_scale, leader.task.train_leader_scale) == (1.0, 1.0)


def test_a_run_with_the_old_key_resumes_like_one_with_the_new(tmp_path):
    """The same run twice: one checkpoint rewritten with the old key name; both extend to identical metrics."""
    runs = {}
    for name in ("new", "old"):
        run = tmp_path / name
        Trainer(compose_config(FAST), run, command="scarlib-train " + " ".join(FAST)).run()
        if name == "old":
            for path in (run / "checkpoints").glob("*.pt"):
                state = torch.load(path, weights_only=False)
                algorithm = state["config"]["algorithm"]
                if "grad_clip" in algorithm:  # last.pt is a hard link: rewritten already
                    algorithm["max_grad_norm"] = algorithm.pop("grad_clip")
                    algorithm["batch_size"] = algorithm.pop("minibatch_size")
                    del state["config"]["trainer"]["collector_workers"]  # a key added since
                    torch.save(state, path)
        Trainer.from_checkpoint(run, {"trainer.iterations": 3}).run()
        runs[name] = [r for r in csv.DictReader((run / "metrics.csv").open())]
        assert len(runs[name]) == 3
    drop = ("wall_s",)
    strip = [[{k: v for k, v in r.items() if k not in drop} for r in rows] for rows in runs.values()]
    assert strip[0] == strip[1]
    result = evaluate_run(tmp_path / "old", n_agents=[8], seeds=2, steps=3, record=False, baselines=False)
    assert set(result["summary"]) == {"8"}
