"""Config composition and validation: errors name the key and say what is allowed."""

from __future__ import annotations

import copy
import functools

import pytest

import scarlib
from scarlib.config.build import build_env, compose_config, validate_config

TASKS = ["flocking", "leader"]
BAD_VALUES = [
    ("n_agents", 5, "task.n_agents"),  # N == k
    ("n_agents", 2, "task.n_agents"),  # N < k
    ("delta", 0, "task.delta"),
    ("delta", -0.2, "task.delta"),
    ("step_size", 0, "task.step_size"),
    ("step_size", -0.05, "task.step_size"),
    ("episode_length", 0, "task.episode_length"),
    ("episode_length", -1, "task.episode_length"),
]


@functools.cache
def base_cfg(task: str):
    return compose_config([f"task={task}"])


def build(overrides, num_envs=1):
    cfg = compose_config(overrides)
    validate_config(cfg)  # at load, as every command does
    return build_env(cfg.task, cfg.observation, num_envs=num_envs, seed=0)


def test_defaults_compose():
    cfg = compose_config([])
    assert cfg.task.name == "flocking" and cfg.observation.name == "flocking"
    assert (cfg.task.n_agents, cfg.task.k, cfg.task.delta, cfg.task.step_size) == (50, 5, 0.2, 0.05)
    assert (cfg.task.spawn_half_side, cfg.task.episode_length) == (5.0, 100)
    leader = compose_config(["task=leader"])
    assert leader.observation.name == "leader"  # observation follows the task
    assert leader.task.leader_moves is False and leader.task.change_every == 10


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("key, value, name", BAD_VALUES)
def test_validation_at_load_rejects_bad_numbers(task, key, value, name):
    cfg = copy.deepcopy(base_cfg(task))
    cfg.task[key] = value
    with pytest.raises(ValueError, match=name):  # a domain at load; N > k (across keys) by the task
        validate_config(cfg)
        build_env(cfg.task, cfg.observation, num_envs=1, seed=0)


@pytest.mark.parametrize("task, key, value, name", [(TASKS[i % 2], *bad) for i, bad in enumerate(BAD_VALUES[::2])])
def test_make_env_rejects_bad_numbers(task, key, value, name):
    with pytest.raises(ValueError, match=name):
        scarlib.make_env(task, **{key: value})


def test_compose_override_then_build_rejects_bad_number():
    with pytest.raises(ValueError, match="task.delta"):
        build(["task=leader", "task.delta=0"])


@pytest.mark.parametrize("task", TASKS)
def test_boundary_values_accepted(task):
    env = scarlib.make_env(task, n_agents=6, delta=1e-3, step_size=1e-3, episode_length=1)
    assert env.n_agents == 6 and env.task.delta == 1e-3 and env.task.episode_length == 1


def test_make_env_overrides_reach_the_task():
    env = scarlib.make_env("leader", num_envs=2, n_agents=7, delta=0.3, change_every=4, leader_moves=True)
    assert (env.num_envs, env.n_agents, env.task.delta, env.task.change_every) == (2, 7, 0.3, 4)
    assert env.task.leader_moves is True


def test_leader_change_every_validated():
    with pytest.raises(ValueError, match="task.change_every"):
        build(["task=leader", "task.change_every=0"])


def test_rounds_per_step_validated():
    with pytest.raises(ValueError, match="observation.rounds_per_step"):
        build(["observation.rounds_per_step=0"])


@pytest.mark.parametrize("group, others", [("task", ["flocking", "leader"]), ("observation", ["flocking", "leader"])])
def test_unknown_option_lists_available(group, others):
    with pytest.raises(Exception, match=f"{group}/nope") as info:
        compose_config([f"{group}=nope"])
    msg = str(info.value)
    assert "Available options" in msg
    for name in others:
        assert name in msg


def test_leader_observation_on_flocking_names_missing_sensor():
    with pytest.raises(ValueError, match="leader") as info:
        build(["task=flocking", "observation=leader"])
    assert "sensor" in str(info.value) and "flocking" in str(info.value)
    with pytest.raises(ValueError, match="sensor"):
        scarlib.make_env("flocking", observation="leader")


@pytest.mark.parametrize(
    "override, key",
    [
        ("task.deltaa=1", "task.deltaa"),
        ("task.n_agents=abc", "task.n_agents"),
        ("task.delta=abc", "task.delta"),
        ("task.leader_moves=true", "task.leader_moves"),  # a leader key on the flocking task
        ("observation.rounds_per_step=x", "observation.rounds_per_step"),
    ],
)
def test_typo_or_wrong_type_fails_at_compose(override, key):
    with pytest.raises(Exception, match=key.replace(".", r"\.")):
        compose_config([override])


def test_make_env_typo_fails():
    with pytest.raises(Exception, match="deltaa"):
        scarlib.make_env("flocking", deltaa=1)


def test_make_env_composes_scarlibs_config_inside_a_users_hydra_app(tmp_path):
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import scarlib

    (tmp_path / "config.yaml").write_text("task:\n  name: not_scarlib\n")
    with initialize_config_dir(config_dir=str(tmp_path), version_base=None):
        outer = GlobalHydra.instance().hydra
        env = scarlib.make_env("leader", n_agents=12)
        assert env.task.name == "leader" and env.n_agents == 12
        assert GlobalHydra.instance().hydra is outer, "the user's Hydra state is restored"


def test_a_training_value_is_written_once_in_yaml():
    """Training schemas declare types and domains only (no default values but the class they configure); every
    group option and preset composes with no key left unset, so each value lives in a YAML file."""
    import dataclasses
    from importlib.resources import files

    from omegaconf import MISSING, OmegaConf

    from scarlib.config import schema

    structural = {"_target_", "name", "gossip", "trainer", "resume"}
    commands = {schema.EvalConfig, schema.ReportConfig, schema.BenchConfig}
    for node in {*schema.SCHEMAS.values(), schema.Config, schema.TrainerConfig} - commands:
        for f in dataclasses.fields(node):
            if f.name not in structural:
                assert f.default is MISSING and f.default_factory is dataclasses.MISSING, f"{node.__name__}.{f.name}"
    conf = files("scarlib.conf")
    options = [[]] + [
        [f"{g.name}={p.name.removesuffix('.yaml')}"]
        for g in conf.iterdir()
        if g.is_dir() and g.name not in ("hydra", "__pycache__")
        for p in g.iterdir()
        if p.name.endswith(".yaml")
    ]
    assert len(options) > 25
    for overrides in options:
        assert OmegaConf.missing_keys(compose_config(overrides)) == set(), overrides


@pytest.mark.parametrize("key", ["algorithm.name", "mode.name", "observation.name", "task.name"])
@pytest.mark.parametrize("value", ["q/../../../../elsewhere", "a b", ".hidden", "x;rm"])
def test_a_name_that_becomes_a_path_must_be_an_identifier(key, value):
    from scarlib.config.build import compose_config, validate_config

    with pytest.raises(ValueError, match=rf"{key}=.* is not valid; allowed values: an identifier"):
        validate_config(compose_config(["experiment=tiny", f"{key}={value!r}"]))
