"""Report statistics (IQM, stratified bootstrap CIs, probability of improvement, performance profiles) against
hand-computed references, and marl_eval.json against marl-eval's own checks.

References are independent of the code under test: IQMs and probabilities of improvement worked out by hand
from their published definitions (Agarwal et al. 2021: IQM = mean of the middle 50% of the scores, rliable's
``aggregate_iqm`` = ``scipy.stats.trim_mean(·, 0.25)``; P(X > Y) = #{x > y} + ½·#{x = y} over n_x·n_y
pairs), the normal-theory interval of a mean, and coverage over repeated samples.

marl-eval is checked two ways:

- ``marl_eval_layout_problems`` mirrors, by name, the checks of marl-eval's
  ``marl_eval.utils.diagnose_data_errors.DiagnoseData.check_data`` (``check_algo``,
  ``check_comma_in_algo_names``, ``check_runs``, ``check_steps``, ``check_metric``) and the look-ups that
  ``data_processing_utils.create_matrices_for_rliable`` makes (every run of every algorithm under the
  first algorithm's run names, every step of the first run in every run, every ``absolute_metrics`` metric
  in every step: the ``KeyError 'mean_<metric>'`` of issue 15), read from marl-eval's source
  (instadeepai/marl-eval, ``marl_eval/utils/``); it runs everywhere;
- where marl-eval imports (``pip install --no-deps id-marl-eval==0.0.4 colorama``: its declared pins,
  pandas==1.4.4, do not build on Python 3.11), its own ``DiagnoseData.check_data``,
  ``data_process_pipeline`` and ``create_matrices_for_rliable`` run on the file; skipped otherwise.
"""

from __future__ import annotations

import copy
import csv
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from omegaconf import OmegaConf

from scarlib.config.build import compose_config
from scarlib.report import stats
from scarlib.report.aggregate import group_runs
from scarlib.report.collect import collect
from scarlib.report.marl_eval import to_marl_eval
from scarlib.report.write import build_report

#: the statistics tests need rliable; the marl-eval layout tests do not
_RLIABLE, _WHY = stats.available()
needs_rliable = pytest.mark.skipif(
    not _RLIABLE, reason=f"rliable does not import ({_WHY}): pip install 'rliable>=1.2' 'pandas<3'"
)

# --------------------------------------------------------------------------------------------------------
# IQM


@needs_rliable
def test_iqm_of_fixed_arrays_by_hand():
    # 10 scores: int(0.25 * 10) = 2 cut from each end of 1..10 -> mean(3..8) = 5.5
    assert stats.iqm([7, 1, 5, 3, 9, 2, 8, 4, 6, 10]) == pytest.approx(5.5)
    # 8 scores (4 runs x 2 tasks, pooled): sorted -50 1 2 3 4 5 6 100 -> mean(2, 3, 4, 5) = 3.5
    assert stats.iqm([[1, 100], [2, 3], [4, 5], [-50, 6]]) == pytest.approx(3.5)
    # 5 scores: one cut from each end: -10 -3 -2 -1.5 -1 -> mean(-3, -2, -1.5)
    assert stats.iqm([-1.0, -3.0, -2.0, -10.0, -1.5]) == pytest.approx(-6.5 / 3)
    # 3 scores: int(0.75) = 0 cut: the mean
    assert stats.iqm([1.0, 2.0, 9.0]) == pytest.approx(4.0)


@needs_rliable
def test_interval_estimates_points_and_degenerate_ci():
    est = stats.interval_estimates({"a": [7, 1, 5, 3, 9, 2, 8, 4, 6, 10], "c": [2.0, 2.0, 2.0]})
    assert est["a"]["iqm"] == pytest.approx(5.5) and est["a"]["mean"] == pytest.approx(5.5)
    assert est["a"]["iqm_lo"] < 5.5 < est["a"]["iqm_hi"] and est["a"]["n"] == 10
    # the IQM of a resample lies within the 25th-75th percentile range of the data, so does its CI
    assert 1 <= est["a"]["iqm_lo"] and est["a"]["iqm_hi"] <= 10
    assert (est["c"]["iqm_lo"], est["c"]["iqm"], est["c"]["iqm_hi"]) == pytest.approx((2.0, 2.0, 2.0))
    # same inputs, same seed: the same numbers; and the caller's NumPy generator is left as it was
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    again = stats.interval_estimates({"a": [7, 1, 5, 3, 9, 2, 8, 4, 6, 10], "c": [2.0, 2.0, 2.0]})
    assert again == est
    assert np.array_equal(np.random.get_state()[1], before)


@needs_rliable
def test_bootstrap_ci_of_a_mean_matches_normal_theory():
    x = np.random.default_rng(7).normal(3.0, 2.0, size=400)
    est = stats.interval_estimates({"x": x}, reps=3000)["x"]
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x))  # the normal-theory 95% interval of the mean
    width = est["mean_hi"] - est["mean_lo"]
    assert width == pytest.approx(2 * half, rel=0.12)
    assert (est["mean_lo"] + est["mean_hi"]) / 2 == pytest.approx(x.mean(), abs=0.2 * half)
    # the 25% trimmed mean of normal data has ~1.2x the standard error of the mean (efficiency ~0.83)
    assert est["iqm_lo"] < est["iqm"] < est["iqm_hi"]
    assert 1.0 < (est["iqm_hi"] - est["iqm_lo"]) / width < 1.5


@needs_rliable
def test_bootstrap_ci_coverage():
    # 100 independent samples of 30 draws from N(0, 1): the true mean and IQM are 0; a 95% CI should
    # cover 0 about 93-95 times (percentile bootstrap slightly under-covers at n=30); a 50% or 99.9% CI
    # would be far out of this band.
    rng = np.random.default_rng(2024)
    samples = {f"s{i}": rng.normal(0.0, 1.0, size=30) for i in range(100)}
    est = stats.interval_estimates(samples, reps=1000)
    cover_mean = sum(e["mean_lo"] <= 0.0 <= e["mean_hi"] for e in est.values())
    cover_iqm = sum(e["iqm_lo"] <= 0.0 <= e["iqm_hi"] for e in est.values())
    assert 85 <= cover_mean <= 99, cover_mean
    assert 85 <= cover_iqm <= 99, cover_iqm


# --------------------------------------------------------------------------------------------------------
# probability of improvement, performance profiles


@needs_rliable
def test_probability_of_improvement_by_hand():
    # X = 3 4 5, Y = 1 2 4: x > y for (3,1) (3,2) (4,1) (4,2) (5,1) (5,2) (5,4) = 7, tie (4,4) = 1
    p = stats.probability_of_improvement([3, 4, 5], [1, 2, 4], reps=300)
    assert p["p"] == pytest.approx(7.5 / 9)
    assert 0.0 <= p["lo"] <= p["p"] <= p["hi"] <= 1.0
    assert stats.probability_of_improvement([1, 2, 4], [3, 4, 5], reps=10)["p"] == pytest.approx(1.5 / 9)
    assert stats.probability_of_improvement([1, 2, 3], [1, 2, 3], reps=10)["p"] == pytest.approx(0.5)
    # fully separated samples stay separated in every resample: P = 1, CI [1, 1]
    sep = stats.probability_of_improvement([10, 11, 12, 13], [1, 2, 3], reps=300)
    assert (sep["lo"], sep["p"], sep["hi"]) == pytest.approx((1.0, 1.0, 1.0))
    # two tasks: the mean of the per-task probabilities (7.5/9 and 0)
    two = stats.probability_of_improvement([[3, 0], [4, 0], [5, 0]], [[1, 5], [2, 5], [4, 5]], reps=10)
    assert two["p"] == pytest.approx((7.5 / 9 + 0.0) / 2)


@needs_rliable
def test_performance_profile_by_hand():
    prof = stats.performance_profile({"a": [0.1, 0.5, 0.9], "b": [1.0, 1.0, 1.0]}, [0.0, 0.5, 1.0])
    assert prof["a"]["profile"] == pytest.approx([1.0, 1 / 3, 0.0])  # fraction of runs with score > tau
    assert prof["b"]["profile"] == pytest.approx([1.0, 1.0, 0.0])
    assert prof["a"]["lo"][1] <= 1 / 3 <= prof["a"]["hi"][1]
    taus = stats.taus_for({"a": [0.1, 0.9]})
    assert taus[0] < 0.1 and taus[-1] > 0.9


# --------------------------------------------------------------------------------------------------------
# marl-eval's checks


def marl_eval_layout_problems(data: dict[str, Any]) -> list[str]:
    """What marl-eval's ``DiagnoseData.check_data`` and ``create_matrices_for_rliable`` would refuse, checked
    as their source does (keys lower-cased first, as ``lower_case_dictionary_keys``). Empty: accepted."""
    problems: list[str] = []

    def lower(d: Any) -> Any:
        return {k.lower(): lower(v) for k, v in d.items()} if isinstance(d, dict) else d

    data = lower(data)
    for env, tasks in data.items():
        algos = [sorted(a) for a in tasks.values()]
        if any(a != algos[0] for a in algos):  # DiagnoseData.check_algo
            problems.append(f"{env}: check_algo: tasks have different algorithms {algos}")
        if any("," in a for a in algos[0]):  # check_comma_in_algo_names
            problems.append(f"{env}: check_comma_in_algo_names: {algos[0]}")
        num_runs = [len(runs) for a in tasks.values() for runs in a.values()]
        if len(set(num_runs)) > 1:  # DiagnoseData.check_runs
            problems.append(f"{env}: check_runs: numbers of runs differ {num_runs}")
        num_steps = [len(steps) for a in tasks.values() for runs in a.values() for steps in runs.values()]
        if len(set(num_steps)) > 1:  # DiagnoseData.check_steps
            problems.append(f"{env}: check_steps: numbers of steps differ {num_steps}")
        metric_sets = [
            sorted(set(block) - {"step_count"})
            for a in tasks.values()
            for runs in a.values()
            for steps in runs.values()
            for block in steps.values()
        ]
        if any(m != metric_sets[0] for m in metric_sets):  # DiagnoseData.check_metric
            distinct = sorted({tuple(m) for m in metric_sets})
            problems.append(f"{env}: check_metric: metrics differ across steps/runs {distinct}")
        # create_matrices_for_rliable: names from the first task / algorithm / run, looked up everywhere
        first_task = next(iter(tasks.values()))
        first_algo = next(iter(first_task.values()))
        first_run = next(iter(first_algo.values()))
        absolute = [s for s in first_run if "absolute" in s]
        if not absolute:
            problems.append(f"{env}: create_matrices_for_rliable: no absolute_metrics step")
            continue
        abs_metrics = list(first_run[absolute[0]])
        for task, algs in tasks.items():
            for algo, runs in algs.items():
                for run_name in first_algo:
                    if run_name not in runs:
                        problems.append(f"{env}/{task}/{algo}: create_matrices_for_rliable: no run {run_name!r}")
                        continue
                    run = runs[run_name]
                    for step in first_run:
                        if step not in run:
                            problems.append(f"{env}/{task}/{algo}/{run_name}: no step {step!r}")
                            continue
                        for m in abs_metrics:
                            if m not in run[step]:
                                problems.append(f"{env}/{task}/{algo}/{run_name}/{step}: KeyError 'mean_{m}'")
                for run_name, run in runs.items():
                    for step, block in run.items():
                        if "absolute" not in step and not isinstance(block.get("step_count"), int):
                            problems.append(f"{run_name}/{step}: step_count is not an integer")
                        for m, v in block.items():
                            if m == "step_count":
                                continue
                            if not (isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v)):
                                problems.append(f"{run_name}/{step}/{m}: not a non-empty list of numbers")
    return problems


def run_marl_eval(data: dict[str, Any], normalize: list[str]) -> dict[str, Any]:
    """marl-eval's own DiagnoseData, data_process_pipeline and create_matrices_for_rliable on ``data``."""
    diag = pytest.importorskip("marl_eval.utils.diagnose_data_errors")
    proc = pytest.importorskip("marl_eval.utils.data_processing_utils")
    checks = diag.DiagnoseData(copy.deepcopy(data)).check_data()
    processed = proc.data_process_pipeline(raw_data=copy.deepcopy(data), metrics_to_normalize=normalize)
    assert "extra" in processed, "data_process_pipeline fell back to the raw data (a format error)"
    out = {"checks": checks, "processed": processed, "matrices": {}}
    for env in data:
        out["matrices"][env] = proc.create_matrices_for_rliable(
            data_dictionary=processed, environment_name=env, metrics_to_normalize=normalize
        )
    return out


#: The layout issue 15 reported (training columns on every step, eval_* names only on evaluation steps,
#: absolute_metrics under other names), cut down.
OLD_LAYOUT = {
    "scarlib": {
        "flocking/flocking": {
            "dqn_ctde": {
                "run_0": {
                    "step_0": {"step_count": 800, "reward_mean": [-1.8], "cohesion_mean": [-1.7]},
                    "step_1": {
                        "step_count": 1600,
                        "reward_mean": [-1.6],
                        "cohesion_mean": [-1.5],
                        "eval_nn_dist_mean": [0.6],
                        "eval_reward_mean": [-0.9],
                    },
                    "absolute_metrics": {
                        "nn_dist_mean": [0.5, 0.7],
                        "reward_mean": [-0.6, -0.5],
                        "return": [-90.0, -88.0],
                    },
                }
            }
        }
    }
}


def test_layout_check_rejects_the_old_layout():
    problems = marl_eval_layout_problems(OLD_LAYOUT)
    assert any("check_metric" in p for p in problems), problems
    assert any("KeyError 'mean_nn_dist_mean'" in p for p in problems), problems


def test_marl_eval_itself_rejects_the_old_layout():
    diag = pytest.importorskip("marl_eval.utils.diagnose_data_errors")
    checks = diag.DiagnoseData(copy.deepcopy(OLD_LAYOUT)).check_data()
    assert checks["scarlib"]["valid_metrics"] is False


# --------------------------------------------------------------------------------------------------------
# a report over runs whose scores are known (run directories written here, no training)

#: final eval_reward_mean / eval_collision_fraction of 5 seeds per algorithm
SCORES = {
    "dqn": {"reward_mean": [-1.0, -3.0, -2.0, -10.0, -1.5], "collision_fraction": [0.0, 0.1, 0.0, 0.2, 0.0]},
    "ppo": {"reward_mean": [-2.5, -0.5, -1.0, -0.8, -4.0], "collision_fraction": [0.1, 0.1, 0.0, 0.3, 0.2]},
}
COLUMNS = [
    "iteration",
    "frames",
    "agent_steps",
    "reward_mean",
    "eval_nn_dist_mean",
    "eval_collision_fraction",
    "eval_reward_mean",
]


def _fake_run(
    root: Path, name: str, cfg, seed: int, final: dict[str, float], evals: int = 2, eval_json: dict | None = None
) -> Path:
    """A finished run directory: config, metrics.csv with ``evals`` evaluations (the last one = ``final``),
    summary.json, a checkpoint name at trainer.iterations (collect reads only the name)."""
    run = root / name
    (run / ".hydra").mkdir(parents=True)
    cfg = copy.deepcopy(cfg)
    cfg.seed = seed
    iterations = int(cfg.trainer.iterations)
    OmegaConf.save(cfg, run / ".hydra" / "config.yaml")
    rows = []
    for it in range(1, iterations + 1):
        row = {"iteration": it, "frames": 20 * it, "agent_steps": 160 * it, "reward_mean": -2.0 + 0.1 * it}
        k = it - (iterations - evals)  # the last `evals` iterations evaluate
        if k > 0:
            last = it == iterations
            row["eval_nn_dist_mean"] = 1.0 + 0.01 * seed + 0.1 * k
            row["eval_collision_fraction"] = final["collision_fraction"] if last else 0.5
            row["eval_reward_mean"] = final["reward_mean"] if last else -5.0
        rows.append(row)
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    (run / "summary.json").write_text(
        json.dumps(
            {
                "seed": seed,
                "command": f"scarlib-train seed={seed}",
                "metric_directions": {"collision_fraction": -1, "reward_mean": 1},
            }
        )
    )
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / f"iter_{iterations:06d}.pt").write_bytes(b"")
    if eval_json is not None:
        (run / "eval").mkdir()
        (run / "eval" / "eval.json").write_text(json.dumps(eval_json))
    return run


@pytest.fixture(scope="module")
def configs() -> dict[str, Any]:
    return {a: compose_config(["experiment=tiny", f"algorithm={a}"]) for a in ("dqn", "ppo")}


@pytest.fixture(scope="module")
def known(configs, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("known")
    num = 0
    for algo, scores in SCORES.items():
        for seed in range(5):
            final = {m: v[seed] for m, v in scores.items()}
            _fake_run(root, f"{num}_flocking_{algo}_ctde_seed{seed}", configs[algo], seed, final)
            num += 1
    build_report(root)
    return root


def _row(md: str, *cells: str) -> list[str]:
    prefix = "| " + " | ".join(cells) + " |"
    line = next((ln for ln in md.splitlines() if ln.startswith(prefix)), None)
    assert line is not None, (prefix, md)
    return [c.strip() for c in line.split("|")[1:-1]]


@needs_rliable
def test_report_iqm_table_against_hand_values(known):
    md = (known / "report.md").read_text()
    section = md[md.index("## Interquartile mean") : md.index("## Wall time")]
    dqn, ppo = "flocking/dqn/ctde/flocking", "flocking/ppo/ctde/flocking"
    # 5 seeds: one score cut from each end
    row = _row(section, dqn, "reward_mean")
    assert float(row[2]) == pytest.approx((-3.0 - 2.0 - 1.5) / 3, rel=1e-5)
    lo, hi = (float(x) for x in re.findall(r"[-\d.e]+", row[3]))
    assert lo <= float(row[2]) <= hi and -10.0 <= lo and hi <= -1.0
    mean, std = (float(x) for x in row[4].split(" ± "))
    assert mean == pytest.approx(-3.5) and std == pytest.approx(np.std(SCORES["dqn"]["reward_mean"], ddof=1), rel=1e-5)
    assert row[6] == "5"
    assert float(_row(section, ppo, "reward_mean")[2]) == pytest.approx((-2.5 - 1.0 - 0.8) / 3, rel=1e-5)
    assert float(_row(section, dqn, "collision_fraction")[2]) == pytest.approx(0.1 / 3, rel=1e-5)
    assert float(_row(section, ppo, "collision_fraction")[2]) == pytest.approx(0.4 / 3, rel=1e-5)
    # probability of improvement, counted by hand over the 25 pairs of seeds:
    # reward_mean (higher is better): 7 wins + 1 tie; collision_fraction (lower is better): 15 wins + 6 ties
    poi = _row(section, "reward_mean (higher)", dqn, ppo)
    assert float(poi[3]) == pytest.approx(7.5 / 25) and poi[5] == "5, 5"
    poi = _row(section, "collision_fraction (lower)", dqn, ppo)
    assert float(poi[3]) == pytest.approx(18 / 25)
    for png in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", section):
        assert (known / png).is_file(), png
    assert "iqm_n8.png" in section and "poi_n8.png" in section and "profile_flocking_reward_mean_n8.png" in section
    data = json.loads((known / "report.json").read_text())
    g = data["groups"][0]["stats"]["8"]["reward_mean"]
    assert g["values"] == SCORES["dqn"]["reward_mean"] and g["iqm"] == pytest.approx(-6.5 / 3)
    assert {(c["metric"], round(c["p"], 6)) for c in data["comparisons"]} == {
        ("reward_mean", 0.3),
        ("collision_fraction", 0.72),
    }


def test_known_sweep_marl_eval_layout(known):
    data = json.loads((known / "marl_eval.json").read_text())
    assert marl_eval_layout_problems(data) == []
    algos = data["scarlib"]["flocking"]
    assert sorted(algos) == ["dqn_ctde", "ppo_ctde"]
    run = algos["dqn_ctde"]["seed_3"]
    assert list(run) == ["step_0", "step_1", "absolute_metrics"]
    assert list(run["step_0"]) == ["step_count", "nn_dist_mean", "collision_fraction", "reward_mean"]
    assert run["step_0"]["step_count"] == 40 and run["step_1"]["step_count"] == 60
    assert run["step_0"]["nn_dist_mean"] == [pytest.approx(1.13)] and run["step_0"]["reward_mean"] == [-5.0]
    assert run["step_1"]["nn_dist_mean"] == [pytest.approx(1.23)] and run["step_1"]["reward_mean"] == [-10.0]
    # no eval/eval.json: absolute_metrics = the last periodic evaluation, under the same names
    assert run["absolute_metrics"] == {k: v for k, v in sorted(run["step_1"].items()) if k != "step_count"}


def test_known_sweep_passes_marl_eval(known):
    data = json.loads((known / "marl_eval.json").read_text())
    out = run_marl_eval(data, ["reward_mean"])
    assert out["checks"]["scarlib"] == {
        "valid_algorithms": True,
        "valid_algorithm_names": True,
        "valid_runs": True,
        "valid_steps": True,
        "valid_metrics": True,
    }
    final, over_steps = out["matrices"]["scarlib"]
    assert final["mean_reward_mean"]["dqn_ctde"].ravel().tolist() == pytest.approx(SCORES["dqn"]["reward_mean"])
    assert over_steps["mean_nn_dist_mean"]["ppo_ctde"].shape == (5, 1, 2)  # runs x tasks x steps


def test_marl_eval_made_consistent(configs, tmp_path):
    """A run with eval/eval.json (per-episode values, plus `return`, which the periodic evaluations lack)
    and a run with one more evaluation than the others: the file keeps what every step and run has."""
    final = {"reward_mean": -1.0, "collision_fraction": 0.0}
    episodes = [
        {
            "n_agents": 8,
            "seed": s,
            "nn_dist_mean": 1.0 + s,
            "collision_fraction": 0.0,
            "reward_mean": -0.5 * s,
            "return": -10.0 * s,
            "series": {},
        }
        for s in range(3)
    ]
    ev = {"summary": {"8": {"nn_dist_mean": {"mean": 2.0, "std": 1.0}}}, "results": episodes, "train_n_agents": 8}
    _fake_run(tmp_path, "0_dqn_s0", configs["dqn"], 0, final, eval_json=ev)
    _fake_run(tmp_path, "1_dqn_s1", configs["dqn"], 1, final, evals=3)
    _fake_run(tmp_path, "2_ppo_s0", configs["ppo"], 0, final)
    _fake_run(tmp_path, "3_ppo_s1", configs["ppo"], 1, final)
    data, notes = to_marl_eval(group_runs(collect(tmp_path).finished))
    assert marl_eval_layout_problems(data) == []
    run = data["scarlib"]["flocking"]["dqn_ctde"]["seed_0"]
    assert run["absolute_metrics"] == {
        "collision_fraction": [0.0, 0.0, 0.0],
        "nn_dist_mean": [1.0, 2.0, 3.0],
        "reward_mean": [0.0, -0.5, -1.0],
    }
    assert list(data["scarlib"]["flocking"]["dqn_ctde"]["seed_1"]) == ["step_0", "step_1", "absolute_metrics"]
    assert any("return" in n for n in notes) and any("first 2" in n for n in notes), notes
    out = run_marl_eval(data, [])
    assert all(out["checks"]["scarlib"].values())


def test_eval_command_names_the_runas_found(tmp_path, monkeypatch):
    """scarlib-eval records run_dir as an absolute path; a report made from a relative path= repeats the
    command with the run directory as it found it (no machine's folders in a committed report)."""
    from scarlib.report.markdown import as_found

    run = tmp_path / "multirun" / "0_run"
    run.mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    command = f"scarlib-eval run_dir={run} 'n_agents=[50,100]' seeds=16"
    expected = "scarlib-eval run_dir=multirun/0_run 'n_agents=[50,100]' seeds=16"
    assert as_found(command, Path("multirun/0_run")) == expected
    assert as_found(command, Path("elsewhere")) == command
