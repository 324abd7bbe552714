"""Training metrics of an open population: ``reward_mean`` and the ``<component>_mean`` columns of metrics.csv
average over the agents alive in the state each reward was computed on (a dead agent's 0 is its absorbing state,
not a reward); a closed population keeps the plain mean (its metrics.csv is byte-identical to before)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from scarlib.config.build import compose_config
from scarlib.train.trainer import Trainer, agent_mean

CHURN = ["task.fail_at_step=3", "task.fail_fraction=0.5"]  # 4 of the 8 agents die at step 3 of each 10-step episode


def test_agent_mean_by_hand():
    values = torch.tensor([[[1.0], [2.0], [0.0], [5.0]], [[-1.0], [0.0], [0.0], [3.0]]])  # [B=2, N=4, 1]
    alive = torch.tensor([[[True], [True], [False], [True]], [[True], [False], [False], [True]]])
    assert agent_mean(values, alive) == pytest.approx((1 + 2 + 5 - 1 + 3) / 5)  # 2.0
    assert agent_mean(values) == pytest.approx(10 / 8)  # closed: every agent
    assert agent_mean(values, torch.zeros_like(alive)) == 0.0  # nobody alive: 0, not nan
    assert agent_mean(values, torch.ones_like(alive)) == agent_mean(values)


def _rows(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_open_population_means_are_over_the_alive(tmp_path, monkeypatch):
    batches = []
    original = Trainer._row

    def keep(self, batch, losses):  # the batch each row was made from
        batches.append(batch.clone())
        return original(self, batch, losses)

    monkeypatch.setattr(Trainer, "_row", keep)
    cfg = compose_config(["experiment=tiny", "logger=[csv]", "progress=false", "threads=1", *CHURN])
    trainer = Trainer(cfg, tmp_path / "run")
    trainer.run()
    rows = _rows(tmp_path / "run")
    assert len(rows) == len(batches) == 3
    components = [f"{c}_mean" for c in trainer.components]
    dead_seen = False
    for row, batch in zip(rows, batches, strict=True):
        nxt = batch.get("next")
        alive = nxt.get(("agents", "alive")).numpy()[..., 0]  # [frames, N]
        dead_seen |= bool((~alive).any())
        reward = nxt.get(("agents", "reward")).numpy()[..., 0]
        by_hand = reward[alive].sum() / alive.sum()
        assert float(row["reward_mean"]) == pytest.approx(by_hand, rel=1e-6)
        if (~alive).any() and reward[alive].mean() != 0:  # the old all-agent mean differs: this test can fail
            assert float(row["reward_mean"]) != pytest.approx(reward.mean(), rel=1e-6)
        for col in components:
            info = nxt.get(("agents", "info", col.removesuffix("_mean"))).numpy()[..., 0]
            assert float(row[col]) == pytest.approx(info[alive].sum() / alive.sum(), rel=1e-6, abs=1e-7)
        # a dead agent's reward is 0: the old mean was the alive mean shrunk by the alive share
        assert np.all(reward[~alive] == 0)
    assert dead_seen  # the churn really happened within the batches


def test_closed_population_mean_is_the_plain_mean(tmp_path, monkeypatch):
    batches = []
    original = Trainer._row

    def keep(self, batch, losses):
        batches.append(batch.clone())
        return original(self, batch, losses)

    monkeypatch.setattr(Trainer, "_row", keep)
    cfg = compose_config(["experiment=tiny", "logger=[csv]", "progress=false", "threads=1", "trainer.iterations=1"])
    cfg.trainer.eval_every = 0
    Trainer(cfg, tmp_path / "run").run()
    (row,) = _rows(tmp_path / "run")
    (batch,) = batches
    assert ("agents", "alive") not in batch.get("next").keys(include_nested=True)
    # the CSV holds the same float as float(tensor.mean()) did before the open-population branch
    assert row["reward_mean"] == str(float(batch.get(("next", "agents", "reward")).mean()))
