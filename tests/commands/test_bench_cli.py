"""scarlib-bench checks every option before any work: exit code 2 and one message naming the option and the
allowed range (never a traceback)."""

from __future__ import annotations

import pytest

from scarlib.cli import bench_main
from scarlib.commands import bench


@pytest.fixture
def no_work(monkeypatch) -> list[str]:
    """Replace every benchmark with a recorder of calls: a refused option must never reach one."""
    calls: list[str] = []
    monkeypatch.setattr(bench, "bench_gradient", lambda **kw: calls.append("aggregate") or {})
    monkeypatch.setattr(bench, "bench_env", lambda *a, **kw: calls.append("env") or {})
    monkeypatch.setattr(bench, "bench_model", lambda *a, **kw: calls.append("model") or {})
    import scarlib.process as cpu

    monkeypatch.setattr(cpu, "configure_cpu", lambda *a: None)  # leave this process's threads alone
    return calls


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["aggregate", "n_agents=0"], "n_agents=0 is not valid; allowed range: [1, inf)"),
        (["aggregate", "num_envs=-1"], "num_envs=-1 is not valid; allowed range: [1, inf)"),
        (["env", "steps=0"], "steps=0 is not valid; allowed range: [1, inf)"),
        (["env", "sweep_n=[50,0]"], "sweep_n=[50, 0] is not valid; allowed range: [1, inf)"),
        (["env", "n_agents=3"], "n_agents: task.n_agents must be > k=5 (got 3)"),
        (["env", "sweep_n=[50,3]"], "sweep_n: task.n_agents must be > k=5 (got 3)"),
        (["env", "task=nope"], "task: In 'config': Could not find 'task/nope'"),
        (["train", "frames_per_batch=0"], "frames_per_batch=0 is not valid; allowed range: [1, inf)"),
        (["train", "iterations=0"], "iterations=0 is not valid; allowed range: [1, inf)"),
        (["train", "hidden=[64,0]"], "hidden=[64, 0] is not valid; allowed range: [1, inf)"),
        (["train", "threads=-1"], "threads=-1 is not valid; allowed range: [0, inf)"),
        (["train", "algorithm=nope"], "algorithm: In 'config': Could not find 'algorithm/nope'"),
        (["train", "n_agents=3"], "n_agents: task.n_agents must be > k=5 (got 3)"),
        (["model", "sweep_n=[1000,3]"], "sweep_n: task.n_agents must be > k=5 (got 3)"),
        (["model", "task=nope"], "task: In 'config': Could not find 'task/nope'"),
        (["what=nope"], "what='nope' is not valid; allowed values: ['aggregate', 'env', 'model', 'train']"),
    ],
)
def test_bad_option_exits_2_before_any_work(argv, message, no_work, capsys):
    assert bench_main([*argv, "json=true"]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"error: {message}"), captured.err
    assert len(captured.err.strip().splitlines()) == 1 and captured.out == ""
    assert no_work == []


def test_types_and_keys_are_refused_by_hydra(no_work, capsys):
    assert bench_main(["aggregate", "steps=x"]) == 1
    assert "Value 'x' of type 'str' could not be converted to Integer" in capsys.readouterr().err
    assert bench_main(["env", "n_agnets=5"]) == 1
    assert "Key 'n_agnets' not in 'BenchConfig'" in capsys.readouterr().err
    assert no_work == []


def test_good_options_still_run(no_work, capsys):
    assert bench_main(["aggregate", "n_agents=10", "num_envs=1", "steps=1", "json=true"]) == 0
    assert bench_main(["env", "sweep_n=[8,9]", "json=true"]) == 0
    assert bench_main(["model", "sweep_n=[8,9]", "json=true"]) == 0
    assert no_work == ["aggregate", "env", "env", "model", "model"]


def test_the_mappo_preset_computes_benchmarls_loss():
    """``algorithm=mappo_benchmarl`` is BenchMARL 1.5's MAPPO: ClipPPOLoss(normalize_advantage=False,
    loss_critic_type="l2", entropy_coef=0.0), GAE lambda 0.9, lr 5e-5, gradient norms clipped at 5 (its mappo.yaml,
    base_experiment.yaml and Mappo); scripts/versus_benchmarl.py times BenchMARL's MAPPO against it."""
    import importlib.util
    from pathlib import Path

    from scarlib.config.build import build_algorithm, build_env, compose_config

    script = Path(__file__).parents[2] / "scripts" / "versus_benchmarl.py"
    spec = importlib.util.spec_from_file_location("versus_benchmarl", script)
    versus = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(versus)
    assert versus.PAIRS["mappo"]["algorithm"] == "mappo_benchmarl"

    cfg = compose_config(["algorithm=mappo_benchmarl", "task.n_agents=8"])
    ppo = build_algorithm(cfg, build_env(cfg.task, cfg.observation, num_envs=1, seed=0))
    assert ppo.critic_kind == "centralized"
    assert ppo.loss.normalize_advantage is False
    assert ppo.loss.loss_critic_type == "l2"
    assert float(ppo.loss.entropy_coeff) == 0.0
    assert ppo.loss.entropy_bonus  # computed with a zero weight, as BenchMARL's loss does
    assert float(ppo.loss.value_estimator.lmbda) == pytest.approx(0.9)
    assert ppo.optimizer.param_groups[0]["lr"] == pytest.approx(5e-5)
    assert ppo.gradient_step.max_value == 5.0
