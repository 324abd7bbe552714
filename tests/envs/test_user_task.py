"""A user's own task outside the package: its own keys, the common schema's checks, clear import errors."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import pytest
import torch
from _cli import BIN

from scarlib.config.build import build_env, compose_config, validate_config

SPREAD = '''
import torch

from scarlib.envs.task import Task


class Spread(Task):
    """Agents keep their nearest neighbour at ``pull`` (a key of this task's own)."""

    name, n_actions, reward_components = "spread", 9, ("spacing",)

    def __init__(self, pull: float = 0.5, **kwargs) -> None:
        self.pull = pull
        super().__init__(**kwargs)

    def rewards(self, state, topo):
        return {"spacing": -(topo.dist[:, : self.n_agents, 0] - self.pull).abs()}
'''
SPREAD_YAML = (
    "defaults:\n  - /schema_task@_here_\n  - /task_common@_here_\n  - _self_\n"
    "_target_: mytasks.spread.Spread\nname: spread\npull: 0.5\n"
)


@pytest.fixture
def user_task(tmp_path, monkeypatch):
    """``mytasks.spread`` importable and ``myconf/task/spread.yaml`` on Hydra's search path, as the README shows."""
    (tmp_path / "mytasks").mkdir()
    (tmp_path / "mytasks" / "__init__.py").write_text("")
    (tmp_path / "mytasks" / "spread.py").write_text(SPREAD)
    (tmp_path / "myconf" / "task").mkdir(parents=True)
    (tmp_path / "myconf" / "task" / "spread.yaml").write_text(SPREAD_YAML)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def _compose(root, *overrides: str):
    return compose_config(
        [
            f"hydra.searchpath=[file://{root / 'myconf'}]",
            "task=spread",
            "observation=flocking",
            "experiment=tiny",
            *overrides,
        ]
    )


def test_own_key_reaches_the_task_and_changes_its_reward(user_task):
    cfg = _compose(user_task, "task.pull=0.3")
    validate_config(cfg)
    assert cfg.task.k == 5 and cfg.task.delta == 0.2  # the common keys come from the schema
    env = build_env(cfg.task, cfg.observation, num_envs=2, seed=0)
    assert env.task.pull == 0.3
    state = env.task.spawn(2, torch.Generator().manual_seed(0))
    topo = env.task.topology(state)
    nearest = topo.dist[:, : env.task.n_agents, 0]
    assert torch.allclose(env.task.rewards(state, topo)["spacing"], -(nearest - 0.3).abs())


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("task.n_agents=0", "task.n_agents=0 is not valid; allowed range: [1, inf)"),  # the common schema's domain
        ("task.pull=far", "task.pull='far' is not valid; allowed values: a float"),  # the constructor's annotation
        ("+task.pul=0.3", "task.pul is not a key of task=spread (mytasks.spread.Spread); allowed keys:"),
    ],
)
def test_bad_values_name_the_key(user_task, override, message):
    with pytest.raises(ValueError) as err:
        validate_config(_compose(user_task, override))
    assert message in str(err.value)
    assert "pull" in str(err.value) or "n_agents" in str(err.value)


def test_a_typo_in_the_users_yaml_fails_naming_the_allowed_keys(user_task):
    (user_task / "myconf" / "task" / "spread.yaml").write_text(SPREAD_YAML.replace("pull:", "pul:"))
    with pytest.raises(ValueError, match=r"task.pul is not a key of task=spread .*allowed keys: .*pull"):
        validate_config(_compose(user_task))


def test_common_keys_keep_their_types(user_task):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="n_agents"):
        _compose(user_task, "task.n_agents=many")


def test_a_task_that_cannot_be_imported_is_named(user_task, monkeypatch):
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p != str(user_task)])
    sys.modules.pop("mytasks.spread", None)
    sys.modules.pop("mytasks", None)
    with pytest.raises(ValueError, match=r"task._target_=mytasks.spread.Spread cannot be imported .*PYTHONPATH"):
        validate_config(_compose(user_task))


@pytest.mark.slow
def test_train_then_evaluate_without_the_module_says_so(user_task):
    """Trained with the module on PYTHONPATH; scarlib-eval without it exits 2 with one line, no traceback."""
    env = {**os.environ, "PYTHONPATH": str(user_task)}
    run = user_task / "run"
    result = subprocess.run(
        [
            str(BIN / "scarlib-train"),
            f"hydra.searchpath=[file://{user_task / 'myconf'}]",
            "task=spread",
            "task.pull=0.4",
            "observation=flocking",
            "experiment=tiny",
            "logger=[csv]",
            "progress=false",
            "threads=1",
            f"hydra.run.dir={run}",
        ],
        cwd=user_task,
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
    )
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 3 and float(rows[0]["reward_mean"]) == pytest.approx(float(rows[0]["spacing_mean"]))
    bare = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    evaluated = subprocess.run(
        [str(BIN / "scarlib-eval"), f"run_dir={run}", "n_agents=[10]", "seeds=1", "steps=3"],
        cwd=run.parent.parent,
        capture_output=True,
        text=True,
        timeout=240,
        env=bare,
    )
    assert evaluated.returncode == 2, evaluated.stderr
    assert "task._target_=mytasks.spread.Spread cannot be imported" in evaluated.stderr
    assert "Traceback" not in evaluated.stderr
    assert not (run / "eval").exists()


def test_values_missing_from_the_yaml_are_named(user_task):
    (user_task / "myconf" / "task" / "spread.yaml").write_text(SPREAD_YAML.replace("  - /task_common@_here_\n", ""))
    with pytest.raises(
        ValueError,
        match=r"^task.collision_floor, task.contact_penalty, task.delta, .*task.step_size: no value set; .*"
        r"/task_common@_here_",
    ):
        validate_config(_compose(user_task))
