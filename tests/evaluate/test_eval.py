"""scarlib-eval: schema of eval/eval.json, values against a brute-force recomputation, error paths."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _cli import make_task

from scarlib.cli import evaluate_main as main
from scarlib.config.build import compose_config
from scarlib.evaluate.rollout import EvalError
from scarlib.evaluate.run import evaluate_run
from scarlib.logging.mcap_recorder import read_recording
from scarlib.runs.checkpoint import CheckpointError
from scarlib.train.trainer import Trainer

FAST = ["experiment=tiny", "logger=[csv]", "progress=false", "algorithm.updates_per_iteration=2", "threads=1"]
METRICS = ("nn_dist_mean", "nn_dist_min", "min_pair_distance", "collision_fraction")


def _train(root: Path, extra: list[str]) -> Path:
    cfg = compose_config([*FAST, *extra])
    run = root / "run"
    Trainer(cfg, run, command="scarlib-train " + " ".join([*FAST, *extra])).run()
    return run


@pytest.fixture(scope="module")
def ctde_run(tmp_path_factory) -> Path:
    return _train(tmp_path_factory.mktemp("ctde"), [])


@pytest.fixture(scope="module")
def dtde_run(tmp_path_factory) -> Path:
    return _train(tmp_path_factory.mktemp("dtde"), ["mode=dtde"])


@pytest.fixture(scope="module")
def evaluated(ctde_run) -> dict:
    evaluate_run(ctde_run, n_agents=[8, 12], seeds=3, steps=6, record=True, baselines=True)
    return json.loads((ctde_run / "eval" / "eval.json").read_text())


def brute_force(pos: np.ndarray, k: int, delta: float) -> dict[str, float]:
    """The exporter's definitions from positions ``[N, 2]`` (numpy, all pairs)."""
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1).astype(np.float64)
    np.fill_diagonal(d, np.inf)
    nearest = np.sort(d, axis=1)[:, :k]
    d_i = nearest.mean(axis=1)
    return {
        "nn_dist_mean": d_i.mean(),
        "nn_dist_min": d_i.min(),
        "min_pair_distance": d.min(),
        "collision_fraction": float((nearest[:, 0] < delta / 2).mean()),
    }


def test_schema(evaluated):
    ev = evaluated
    assert ev["task"] == "flocking" and ev["delta"] == pytest.approx(0.2) and ev["steps"] == 6
    assert len(ev["results"]) == 2 * 3
    for r in ev["results"]:
        assert {"n_agents", "seed", *METRICS}.issubset(r)
        assert all(len(r["series"][m]) == 7 for m in METRICS)  # steps + 1 (row 0: spawn layout)
        assert r["series"]["nn_dist_mean"][-1] == pytest.approx(r["nn_dist_mean"])
    assert set(ev["summary"]) == {"8", "12"}
    for n, s in ev["summary"].items():
        rows = [r for r in ev["results"] if r["n_agents"] == int(n)]
        for m in METRICS:
            vals = np.array([r[m] for r in rows])
            assert s[m]["mean"] == pytest.approx(vals.mean())
            assert s[m]["std"] == pytest.approx(vals.std(ddof=1))
    assert ev["command"].startswith("scarlib-eval run_dir=")
    # the heuristic is there when the task offers one (Task.heuristic_actions); see test_heuristic_baseline
    assert {"random", "stand_still"} <= set(ev["baselines"]) <= {"random", "stand_still", "heuristic"}
    assert "note" in ev["baselines"]["stand_still"]  # flocking has no stay action: emulated
    assert ev["recordings"] == {"8": "recordings/eval_n8.mcap", "12": "recordings/eval_n12.mcap"}


def test_values_match_recorded_positions(ctde_run, evaluated):
    for n in (8, 12):
        rec = read_recording(ctde_run / "recordings" / f"eval_n{n}.mcap")
        assert rec.complete and rec.positions.shape == (7, 3, n, 2)
        for seed in range(3):
            expected = brute_force(rec.positions[-1, seed], k=5, delta=0.2)
            got = next(r for r in evaluated["results"] if r["n_agents"] == n and r["seed"] == seed)
            for m in METRICS:
                assert got[m] == pytest.approx(expected[m], rel=1e-4, abs=1e-5), (n, seed, m)


def test_baselines_share_layouts(evaluated):
    s0 = np.mean([r["series"]["nn_dist_mean"][0] for r in evaluated["results"] if r["n_agents"] == 8])
    for name in ("random", "stand_still"):
        series = evaluated["baselines"][name]["mean_series"]["8"]["nn_dist_mean"]["mean"]
        assert series[0] == pytest.approx(s0, rel=1e-6)
    still = evaluated["baselines"]["stand_still"]["mean_series"]["8"]["nn_dist_mean"]["mean"]
    assert still == pytest.approx([s0] * 7, rel=1e-6)


def test_plots_written(ctde_run, evaluated):
    for n in (8, 12):
        assert (ctde_run / "eval" / f"nn_dist_n{n}.png").stat().st_size > 0


def test_reproducible(ctde_run, evaluated):
    again = evaluate_run(ctde_run, n_agents=[8, 12], seeds=3, steps=6, baselines=False, write=False)
    for a, b in zip(again["results"], evaluated["results"], strict=True):
        assert a["nn_dist_mean"] == pytest.approx(b["nn_dist_mean"], rel=1e-6)


def test_cli_ok_and_unknown_key(ctde_run, capsys):
    assert main([f"run_dir={ctde_run}", "n_agents=[8]", "seeds=2", "steps=2", "record=false"]) == 0
    assert "n_agents=8: " in capsys.readouterr().out
    assert main([f"run_dir={ctde_run}", "sedes=2"]) == 1  # Hydra refuses a key the schema does not have
    err = capsys.readouterr().err
    assert "Key 'sedes' not in 'EvalConfig'" in err and "Traceback" not in err


def test_dtde_other_n_fails(dtde_run, capsys):
    with pytest.raises(EvalError, match="runs only at its own n_agents=8"):
        evaluate_run(dtde_run, n_agents=[12], seeds=2, steps=2, write=False)
    assert main([f"run_dir={dtde_run}", "n_agents=[8,12]", "seeds=2", "steps=2"]) == 2
    err = capsys.readouterr().err
    assert "cannot evaluate at n_agents=12" in err and "allowed values: [8]" in err
    assert not (dtde_run / "eval").exists() and not list(dtde_run.glob("recordings/eval_n*"))  # N=8 not run
    ev = evaluate_run(dtde_run, seeds=2, steps=2, baselines=False, write=False)  # default N: its own
    assert {r["n_agents"] for r in ev["results"]} == {8}


def test_missing_checkpoint_fails(tmp_path, capsys):
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(CheckpointError, match="has no checkpoint"):
        evaluate_run(empty)
    assert main([f"run_dir={empty}"]) != 0
    assert "has no checkpoint" in capsys.readouterr().err
    assert main([]) == 2


def test_a_sweep_directory_evaluates_each_of_its_runs(ctde_run, dtde_run, tmp_path, capsys):
    import shutil

    sweep = tmp_path / "sweep"
    for i, run in enumerate((ctde_run, dtde_run)):
        shutil.copytree(run, sweep / f"{i}_job" / "run", ignore=shutil.ignore_patterns("eval", "recordings"))
    (sweep / "multirun.yaml").write_text("{}\n")
    assert main([f"run_dir={sweep}", "n_agents=[8]", "seeds=2", "steps=2", "record=false", "baselines=false"]) == 0
    out = capsys.readouterr().out
    for i in range(2):
        ev = json.loads((sweep / f"{i}_job" / "run" / "eval" / "eval.json").read_text())
        assert set(ev["summary"]) == {"8"} and ev["summary"]["8"]["n_seeds"] == 2
        assert f"== {sweep / f'{i}_job' / 'run'}" in out
    (sweep / "1_job" / "run" / "checkpoints" / "last.pt").write_bytes(b"torn")  # one bad run: exit != 0, named
    assert main([f"run_dir={sweep}", "n_agents=[8]", "seeds=2", "steps=2", "record=false"]) == 3
    assert f"1 of 2 runs were not evaluated: {sweep / '1_job' / 'run'}" in capsys.readouterr().err


def test_metric_names_and_directions_come_from_the_task(ctde_run, evaluated):

    task = make_task("flocking", n_agents=8)
    assert evaluated["metrics"] == [*task.metric_names(), "reward_mean", "return"]
    assert evaluated["metric_directions"] == {**task.metric_directions(), "reward_mean": 1, "return": 1}
    assert evaluated["metric_directions"]["collision_fraction"] == -1
    summary = json.loads((ctde_run / "summary.json").read_text())
    assert summary["metric_directions"] == {**task.metric_directions(), "reward_mean": 1}


def test_a_tasks_own_metric_gets_its_own_plot(tmp_path):
    """The leader task's leader_distance_mean (declared by the task, not known to the plotting code)."""
    run = _train(tmp_path, ["task=leader"])
    ev = evaluate_run(run, n_agents=[8], seeds=2, steps=3, record=False, baselines=False)
    assert ev["metric_directions"]["leader_distance_mean"] == -1
    assert "eval/leader_distance_mean_n8.png" in ev["plots"]
    assert (run / "eval" / "leader_distance_mean_n8.png").is_file()
