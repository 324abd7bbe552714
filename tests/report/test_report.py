"""scarlib-report on a small multirun: groups, means over seeds, marl_eval.json layout (marl-eval's checks)."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from scarlib.cli import report_main as main
from scarlib.config.build import compose_config
from scarlib.evaluate.run import evaluate_run
from scarlib.train.trainer import Trainer

FAST = ["experiment=tiny", "logger=[csv]", "progress=false", "algorithm.updates_per_iteration=2", "threads=1"]
LRS = ("0.001", "0.0005")


@pytest.fixture(scope="module")
def multirun(tmp_path_factory) -> Path:
    """A Hydra-multirun-like layout: <root>/<num>_.../{.hydra/config.yaml, metrics.csv, summary.json}."""
    root = tmp_path_factory.mktemp("multirun")
    num = 0
    for lr in LRS:
        for seed in (0, 1):
            overrides = [*FAST, f"algorithm.lr={lr}", f"seed={seed}"]
            cfg = compose_config(overrides)
            run = root / f"{num}_flocking_dqn_ctde_seed{seed}"
            (run / ".hydra").mkdir(parents=True)
            OmegaConf.save(cfg, run / ".hydra" / "config.yaml")
            Trainer(cfg, run, command="scarlib-train " + " ".join(overrides)).run()
            num += 1
    evaluate_run(root / "0_flocking_dqn_ctde_seed0", n_agents=[8], seeds=2, steps=3, baselines=False)
    evaluate_run(root / "1_flocking_dqn_ctde_seed1", n_agents=[8], seeds=2, steps=3, baselines=False)
    assert main([f"path={root}"]) == 0
    return root


def _last_row(run: Path) -> dict[str, float]:
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: float(v) for k, v in rows[-1].items() if v != ""}


def _runs(root: Path, lr: str) -> list[Path]:
    runs = [d for d in sorted(root.iterdir()) if (d / ".hydra" / "config.yaml").is_file()]
    return [d for d in runs if OmegaConf.load(d / ".hydra" / "config.yaml").algorithm.lr == float(lr)]


def _section(md: str, title: str) -> str:
    start = md.index(title)
    nxt = md.find("\n### ", start + len(title))
    nxt2 = md.find("\n## ", start + len(title))
    ends = [e for e in (nxt, nxt2) if e != -1]
    return md[start : min(ends) if ends else len(md)]


def test_groups_and_means(multirun):
    md = (multirun / "report.md").read_text()
    labels = [f"flocking/dqn/ctde/flocking algorithm.lr={lr}" for lr in LRS]
    for label in labels:
        assert md.count(label) >= 2
    # learning curves: the final reward_mean row of each group equals the mean over its seeds' CSVs
    curve = _section(md, "Final `reward_mean`")
    for lr, label in zip(LRS, labels, strict=True):
        values = [_last_row(r)["reward_mean"] for r in _runs(multirun, lr)]
        row = next(line for line in curve.splitlines() if line.startswith(f"| {label} |"))
        mean, std = (float(x) for x in row.split("|")[2:4])
        assert mean == pytest.approx(np.mean(values), rel=1e-5)
        assert std == pytest.approx(np.std(values, ddof=1), rel=1e-5)
    # evaluation table of the lr=0.0005 group (no eval.json): from the last row's eval_* columns
    section = _section(md, f"### {labels[1]}")
    values = [_last_row(r)["eval_nn_dist_mean"] for r in _runs(multirun, LRS[1])]
    num = r"([-\d.e]+)"
    m = re.search(rf"\| nn_dist_mean \| {num} ± {num} \| \[{num}, {num}\] \| 2 \|", section)
    assert m, section
    assert float(m.group(1)) == pytest.approx(np.mean(values), rel=1e-5)
    half = 12.706 * np.std(values, ddof=1) / np.sqrt(2)
    assert float(m.group(4)) == pytest.approx(np.mean(values) + half, rel=1e-4, abs=1e-6)
    # the lr=0.001 group has eval.json: its table uses each run's mean over eval seeds
    section = _section(md, f"### {labels[0]}")
    ev = [json.loads((r / "eval" / "eval.json").read_text()) for r in _runs(multirun, LRS[0])]
    expected = np.mean([e["summary"]["8"]["nn_dist_mean"]["mean"] for e in ev])
    m = re.search(r"\| nn_dist_mean \| ([-\d.e]+) ±", section)
    assert float(m.group(1)) == pytest.approx(expected, rel=1e-5)
    for title in (
        "## Configuration",
        "What varies",
        "## Wall time and throughput",
        "## Environment",
        "## Commands that regenerate every number",
        "scarlib-eval run_dir=",
        "torchrl",
    ):
        assert title in md
    assert "| algorithm.lr |" in md or "algorithm.lr |" in md
    for png in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (multirun / png).is_file(), png


def test_marl_eval_structure(multirun):
    """marl_eval.json in marl-eval's layout (as BenchMARL writes it): evaluation steps only, the same metric
    names in every step and in absolute_metrics; checked as marl-eval's DiagnoseData/create_matrices_for_rliable
    do (see test_report_stats.marl_eval_layout_problems), and by marl-eval itself where it imports."""
    from test_report_stats import marl_eval_layout_problems, run_marl_eval

    data = json.loads((multirun / "marl_eval.json").read_text())
    assert marl_eval_layout_problems(data) == []
    assert list(data) == ["scarlib"]
    tasks = data["scarlib"]
    assert list(tasks) == ["flocking"]
    algos = tasks["flocking"]
    assert set(algos) == {f"dqn_ctde_algorithm.lr={lr}" for lr in LRS}
    metrics = {"nn_dist_mean", "nn_dist_min", "min_pair_distance", "collision_fraction", "reward_mean"}
    for lr, runs in zip(LRS, (algos[f"dqn_ctde_algorithm.lr={lr}"] for lr in LRS), strict=True):
        assert set(runs) == {"seed_0", "seed_1"}
        for seed, run in runs.items():
            # experiment=tiny evaluates once, at iteration 3: one step, the frames of that row
            assert list(run) == ["step_0", "absolute_metrics"]
            path = next(r for r in _runs(multirun, lr) if f"seed{seed[-1]}" in r.name)
            last = _last_row(path)
            assert run["step_0"]["step_count"] == int(last["frames"])
            assert set(run["step_0"]) - {"step_count"} == metrics == set(run["absolute_metrics"])
            assert run["step_0"]["nn_dist_mean"] == [pytest.approx(last["eval_nn_dist_mean"])]
    # the runs with eval/eval.json: one value per evaluation seed (episode) at the training N; eval.json's
    # `return` is left out (the periodic evaluations do not log it), and the report says so
    with_eval = algos["dqn_ctde_algorithm.lr=0.001"]["seed_0"]["absolute_metrics"]
    ev = json.loads((multirun / "0_flocking_dqn_ctde_seed0" / "eval" / "eval.json").read_text())
    assert with_eval["nn_dist_mean"] == pytest.approx([r["nn_dist_mean"] for r in ev["results"]])
    assert len(with_eval["nn_dist_mean"]) == 2
    assert "return" not in with_eval
    assert "left out: return" in (multirun / "report.md").read_text()
    out = run_marl_eval(data, ["reward_mean"])
    assert all(out["checks"]["scarlib"].values()), out["checks"]


def test_single_run_and_errors(multirun, tmp_path, capsys):
    run = multirun / "2_flocking_dqn_ctde_seed0"
    assert main([f"path={run}", f"out={tmp_path / 'single'}"]) == 0
    assert "1 finished run(s) in 1 group(s)" in (tmp_path / "single" / "report.md").read_text()
    from test_report_stats import marl_eval_layout_problems

    single = json.loads((tmp_path / "single" / "marl_eval.json").read_text())  # a run's own marl_eval.json
    assert list(single["scarlib"]["flocking"]["dqn_ctde"]) == ["seed_0"]
    assert marl_eval_layout_problems(single) == []
    assert main([f"path={tmp_path / 'nothing'}"]) == 2
    assert main(["pth=x"]) == 1  # Hydra: Key 'pth' not in 'ReportConfig'
    assert "Key 'pth' not in 'ReportConfig'" in capsys.readouterr().err


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("report*", "marl_eval.json"))
    return dst


@pytest.fixture(scope="module")
def damaged(multirun, tmp_path_factory) -> tuple[Path, int, str, float]:
    """Finished runs beside failed, unfinished and unreadable ones, and one with a corrupt metrics.csv."""
    root = tmp_path_factory.mktemp("damaged")
    good = [
        _copy(multirun / "0_flocking_dqn_ctde_seed0", root / "a_ok"),
        _copy(multirun / "1_flocking_dqn_ctde_seed1", root / "b_ok"),
    ]
    nosummary = _copy(multirun / "0_flocking_dqn_ctde_seed0", root / "c_killed")
    (nosummary / "summary.json").unlink()
    short = _copy(multirun / "1_flocking_dqn_ctde_seed1", root / "d_short")
    cfg = OmegaConf.load(short / ".hydra" / "config.yaml")
    cfg.trainer.iterations = 5  # the checkpoint is at 3
    OmegaConf.save(cfg, short / ".hydra" / "config.yaml")
    failed = _copy(multirun / "1_flocking_dqn_ctde_seed1", root / "e_failed")
    (failed / "summary.json").unlink()
    (failed / "failure.json").write_text(json.dumps({"status": "failed", "error": "loss_qvalue=nan at iteration 2"}))
    broken = _copy(multirun / "0_flocking_dqn_ctde_seed0", root / "f_badyaml")
    (broken / ".hydra" / "config.yaml").write_text("task: [flocking\n")
    badcsv = _copy(multirun / "0_flocking_dqn_ctde_seed0", root / "g_badcsv")
    # a seed of its own: a copy under seed 0 would repeat a_ok's seed and be counted once (issue 35)
    cfg = OmegaConf.load(badcsv / ".hydra" / "config.yaml")
    cfg.seed = 2
    OmegaConf.save(cfg, badcsv / ".hydra" / "config.yaml")
    text = (badcsv / "metrics.csv").read_text().splitlines()
    header = text[0].split(",")
    row = text[1].split(",")
    row[header.index("frames")] = "x"
    (badcsv / "metrics.csv").write_text("\n".join([text[0], ",".join(row), *text[2:]]) + "\n")
    import io
    from contextlib import redirect_stderr

    err = io.StringIO()
    with redirect_stderr(err):
        rc = main([f"path={root}"])
    expected = np.mean([_last_row(r)["reward_mean"] for r in good])
    return root, rc, err.getvalue(), expected


def test_damaged_runs_are_reported_not_fatal(damaged):
    root, rc, err, expected = damaged
    assert rc == 0
    md = (root / "report.md").read_text()
    left = _section(md, "## Runs left out")
    rows = {line.split("|")[1].strip(): line for line in left.splitlines() if line.startswith("| ")}
    assert set(rows) == {"run", "c_killed", "d_short", "e_failed", "f_badyaml"}
    assert "| unfinished | no summary.json; newest checkpoint at iteration 3 of 3 |" in rows["c_killed"]
    assert "| unfinished | newest checkpoint at iteration 3, trainer.iterations=5 |" in rows["d_short"]
    assert "| failed | loss_qvalue=nan at iteration 2 |" in rows["e_failed"]
    assert "| unreadable |" in rows["f_badyaml"]
    skipped = _section(md, "## Files skipped")
    assert "| f_badyaml/.hydra/config.yaml | cannot parse:" in skipped and "(line 2, column 1)" in skipped
    assert "| g_badcsv/metrics.csv | row 2, column 'frames': 'x' is not a number |" in skipped
    for name in ("c_killed", "d_short", "e_failed", "f_badyaml/.hydra/config.yaml", "g_badcsv/metrics.csv"):
        assert name in err, (name, err)
    assert "g_badcsv/metrics.csv: row 2, column 'frames': 'x' is not a number" in err
    # only finished runs are in the groups; the curves use the readable metrics.csv files only
    groups = _section(md, "## Groups")
    assert "| 0, 1, 2 | a_ok<br>b_ok<br>g_badcsv |" in groups and "c_killed" not in groups and "e_failed" not in groups
    curve = _section(md, "Final `reward_mean`")
    row = next(line for line in curve.splitlines() if line.startswith("| flocking/dqn/ctde/flocking |"))
    assert float(row.split("|")[2]) == pytest.approx(expected, rel=1e-5)
    data = json.loads((root / "report.json").read_text())
    assert {e["run"]: e["status"] for e in data["left_out"]} == {
        "c_killed": "unfinished",
        "d_short": "unfinished",
        "e_failed": "failed",
        "f_badyaml": "unreadable",
    }
    assert [e["file"] for e in data["skipped_files"]] == ["f_badyaml/.hydra/config.yaml", "g_badcsv/metrics.csv"]
    marl = json.loads((root / "marl_eval.json").read_text())
    # g_badcsv (seed 2) has no readable metrics.csv, so no evaluation step: left out, and said
    assert set(marl["scarlib"]["flocking"]["dqn_ctde"]) == {"seed_0", "seed_1"}
    assert "runs without any periodic evaluation in metrics.csv, left out: g_badcsv" in data["marl_eval_notes"]
