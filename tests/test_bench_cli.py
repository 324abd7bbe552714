"""scarlib-bench checks every option before any work: exit code 2 and one message naming the option and the
allowed range (never a traceback)."""

from __future__ import annotations

import pytest

from scarlib.runtime import bench


@pytest.fixture
def no_work(monkeypatch) -> list[str]:
    """Replace every benchmark with a recorder of calls: a refused option must never reach one."""
    calls: list[str] = []
    import scarlib.aggregate.bench as agg

    monkeypatch.setattr(agg, "bench_gradient", lambda **kw: calls.append("aggregate") or {})
    monkeypatch.setattr(bench, "bench_env", lambda *a, **kw: calls.append("env") or {})
    import scarlib.runtime.cpu as cpu

    monkeypatch.setattr(cpu, "configure_cpu", lambda *a: None)  # leave this process's threads alone
    return calls


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["aggregate", "--n", "0"], "argument --n: 0 is out of range; allowed range: integers >= 1"),
        (["aggregate", "--num-envs", "-1"], "argument --num-envs: -1 is out of range; allowed range: integers >= 1"),
        (["aggregate", "--rounds", "x"], "argument --rounds: 'x' is not an integer; allowed range: integers >= 1"),
        (["env", "--n-agents", "0"], "argument --n-agents: 0 is out of range; allowed range: integers >= 1"),
        (["env", "--num-envs", "-1"], "argument --num-envs: -1 is out of range; allowed range: integers >= 1"),
        (["env", "--steps", "0"], "argument --steps: 0 is out of range; allowed range: integers >= 1"),
        (["env", "--sweep-n", "50,0"], "argument --sweep-n: '50,0': 0 is out of range; allowed range: integers >= 1"),
        (["env", "--n-agents", "3"], "--n-agents: task.n_agents must be > k=5 (got 3)"),
        (["env", "--sweep-n", "50,3"], "--sweep-n: task.n_agents must be > k=5 (got 3)"),
        (["env", "--task", "nope"], "--task: In 'config': Could not find 'task/nope'"),
        (["train", "--frames-per-batch", "0"], "argument --frames-per-batch: 0 is out of range; allowed range"),
        (["train", "--iterations", "0"], "argument --iterations: 0 is out of range; allowed range: integers >= 1"),
        (["train", "--hidden", "64,0"], "argument --hidden: '64,0': 0 is out of range; allowed range: integers >= 1"),
        (["train", "--threads", "-1"], "argument --threads: -1 is out of range; allowed range: integers >= 0"),
        (["train", "--algorithm", "nope"], "--algorithm: In 'config': Could not find 'algorithm/nope'"),
        (["train", "--n-agents", "3"], "--n-agents: task.n_agents must be > k=5 (got 3)"),
    ],
)
def test_bad_option_exits_2_before_any_work(argv, message, no_work, capsys):
    with pytest.raises(SystemExit) as exit_info:
        bench.main([*argv, "--json"])
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    assert f"scarlib-bench {argv[0]}: error: {message}" in captured.err, captured.err
    assert "Traceback" not in captured.err and captured.out == ""
    assert no_work == []


def test_good_options_still_run(no_work):
    assert bench.main(["aggregate", "--n", "10", "--num-envs", "1", "--rounds", "1", "--json"]) == 0
    assert bench.main(["env", "--sweep-n", "8,9", "--json"]) == 0
    assert no_work == ["aggregate", "env", "env"]
