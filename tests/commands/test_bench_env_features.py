"""``scarlib-bench env overrides=[...]``: the env with churn / clocks / a lossy channel timed beside the same env
without them, in one run; the rows say what the timed steps really had, the envs really had the keys, and a bad
override is refused before any timing."""

from __future__ import annotations

import json

import pytest

import scarlib.config.build as build
from scarlib.cli import bench_main
from scarlib.commands import bench

FEATURES = [
    "task.fail_at_step=5",
    "task.fail_fraction=0.5",
    "observation.clock_period=2",
    "observation.message_loss=0.3",
]


def _hydra_list(items: list[str]) -> str:
    return "overrides=[" + ",".join(f'"{o}"' for o in items) + "]"


@pytest.fixture
def threads(monkeypatch) -> None:
    import scarlib.process as cpu

    monkeypatch.setattr(cpu, "configure_cpu", lambda *a: None)  # leave this process's threads alone


def test_features_on_and_off_in_the_same_run(monkeypatch, capsys, threads):
    built = []
    original = build.build_env

    def keep(task_cfg, observation_cfg, *args, **kwargs):
        env = original(task_cfg, observation_cfg, *args, **kwargs)
        built.append(env)
        return env

    monkeypatch.setattr(build, "build_env", keep)
    argv = ["env", "n_agents=8", "num_envs=2", "steps=40", "sweep_n=[8,10]", _hydra_list(FEATURES), "json=true"]
    assert bench_main(argv) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(r["n_agents"], r["overrides"]) for r in rows] == [
        (8, "none"),
        (8, ",".join(FEATURES)),
        (10, "none"),
        (10, ",".join(FEATURES)),
    ]
    for off, on in (rows[0:2], rows[2:4]):
        assert "alive_fraction" not in off and "decides_fraction" not in off
        # every timed step (10..49 of a 100-step episode) is after the death of half the swarm at step 5
        assert on["alive_fraction"] == pytest.approx(round(0.5 * on["n_agents"]) / on["n_agents"])
        assert 0 < on["decides_fraction"] < 1  # period 2: the agents decide on about half the steps
        assert on["agent_steps_per_s"] > 0 and off["agent_steps_per_s"] > 0
    # the envs that were timed (after the checks' one-env builds) had the features off, then on
    timed = [e for e in built if e.num_envs == 2]
    assert len(timed) == 4
    for env, on in zip(timed, (False, True, False, True), strict=True):
        assert env.open_population is on and env.asynchronous is on
        assert (env.engine.channel is not None) is on
        assert env.observation.message_loss == (0.3 if on else 0.0)
        assert env.task.fail_at_step == (5 if on else None)


def test_no_overrides_prints_the_rows_as_before(monkeypatch, capsys, threads):
    assert bench_main(["env", "n_agents=8", "num_envs=1", "steps=2", "json=true"]) == 0
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert set(row) == {"bench", "task", "n_agents", "num_envs", "steps", "agent_steps_per_s", "step_ms", "peak_rss_mb"}


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("trainer.num_envs=3", "overrides: env takes task.<key>=..., observation.<key>=... or observation=<name>"),
        ("task.fail_fraction=2", "overrides: task.fail_fraction=2.0 is not valid; allowed range: [0, 1)"),
        ("observation.clock_period=0", "overrides: observation.clock_period=0 is not valid; allowed range: [1, inf)"),
        ("task.nope=1", "overrides: Could not override 'task.nope'"),
    ],
)
def test_a_bad_override_exits_2_before_any_timing(override, message, monkeypatch, capsys, threads):
    calls = []
    monkeypatch.setattr(bench, "bench_env", lambda *a, **kw: calls.append(kw) or {})
    assert bench_main(["env", "n_agents=8", "num_envs=1", "steps=2", _hydra_list([override])]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"error: {message}"), captured.err
    assert len(captured.err.strip().splitlines()) == 1 and captured.out == ""
    assert calls == []
