"""scarlib-report on a small multirun: groups, means over seeds, marl_eval.json structure."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from scarlib.report.cli import main
from scarlib.runtime.config import compose_config
from scarlib.runtime.eval_run import evaluate_run
from scarlib.runtime.trainer import Trainer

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
    data = json.loads((multirun / "marl_eval.json").read_text())
    assert list(data) == ["scarlib"]
    tasks = data["scarlib"]
    assert list(tasks) == ["flocking/flocking"]
    algos = tasks["flocking/flocking"]
    assert set(algos) == {f"dqn_ctde_algorithm.lr={lr}" for lr in LRS}
    for runs in algos.values():
        assert set(runs) == {"run_0", "run_1"}
        for run in runs.values():
            steps = [k for k in run if k.startswith("step_")]
            assert steps == [f"step_{i}" for i in range(3)]
            counts = [run[s]["step_count"] for s in steps]
            assert counts == sorted(counts) and all(isinstance(c, int) for c in counts)
            assert all(isinstance(run[s]["reward_mean"], list) for s in steps)
            absolute = run["absolute_metrics"]
            assert absolute and all(isinstance(v, list) and v for v in absolute.values())
            assert "nn_dist_mean" in absolute
    with_eval = algos["dqn_ctde_algorithm.lr=0.001"]["run_0"]["absolute_metrics"]
    assert len(with_eval["nn_dist_mean"]) == 2  # one value per evaluation seed (episode)


def test_single_run_and_errors(multirun, tmp_path, capsys):
    run = multirun / "2_flocking_dqn_ctde_seed0"
    assert main([f"path={run}", f"out={tmp_path / 'single'}"]) == 0
    assert "1 run(s) in 1 group(s)" in (tmp_path / "single" / "report.md").read_text()
    assert main([f"path={tmp_path / 'nothing'}"]) == 2
    assert main(["pth=x"]) == 2
    assert "allowed keys: path, out" in capsys.readouterr().err
