"""trainer.collector_workers: collection in TorchRL's MultiSyncCollector worker processes."""

from __future__ import annotations

import csv

import pytest

from scarlib.runtime.config import validate_config
from scarlib.runtime.trainer import Trainer
from tests._cli import tiny_config

WORKERS = [
    "trainer.collector_workers=2",
    "trainer.num_envs=4",
    "trainer.frames_per_batch=40",
    "trainer.iterations=3",
    "trainer.record_eval=false",
]


def _metrics(run) -> list[dict[str, str]]:
    return list(csv.DictReader((run / "metrics.csv").open()))


def test_num_envs_must_split_evenly_across_workers():
    with pytest.raises(ValueError, match=r"trainer.num_envs=3 must be a multiple of trainer.collector_workers=2"):
        validate_config(tiny_config("trainer.collector_workers=2", "trainer.num_envs=3", "trainer.frames_per_batch=30"))


@pytest.mark.slow
def test_two_workers_train_reproducibly(tmp_path):
    """Each iteration gets frames_per_batch frames from both workers; the same config gives the same metrics,
    and the data differs from one worker's (the workers step their own, differently seeded envs)."""
    runs = {}
    for name, extra in (("a", WORKERS), ("b", WORKERS), ("one", [*WORKERS, "trainer.collector_workers=1"])):
        Trainer(tiny_config(*extra), tmp_path / name, command="test").run()
        runs[name] = _metrics(tmp_path / name)
    assert [int(r["frames"]) for r in runs["a"]] == [40, 80, 120]
    assert runs["a"] == runs["b"]
    assert [r["reward_mean"] for r in runs["a"]] != [r["reward_mean"] for r in runs["one"]]
