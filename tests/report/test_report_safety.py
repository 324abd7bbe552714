"""Issue 35, "nothing escapes": scarlib-report writes only inside its output directory, reads no file over its
size limit, follows no link out of the reported tree, and counts a repeated seed once.

Run directories are written here (no training); expected paths, names and numbers are worked out by hand
from the documented rules (:mod:`scarlib.report.safety`)."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

import pytest
from test_report_stats import _fake_run, marl_eval_layout_problems

from scarlib.cli import report_main as main
from scarlib.config.build import compose_config
from scarlib.report.safety import DEFAULT_READ_LIMIT, READ_LIMITS, SLUG_MAX, UnsafePath, slug
from scarlib.report.write import build_report

FINAL = {"reward_mean": -1.0, "collision_fraction": 0.0}
HOSTILE = "x/../../../../PWNED_mean"
SAFE_PART = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$")


@pytest.fixture(scope="module")
def cfg() -> Any:
    return compose_config(["experiment=tiny", "algorithm=dqn"])


def _add_column(run: Path, name: str, value: float) -> None:
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    columns = [*rows[0].keys(), name]
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        w.writerows({**r, name: value} for r in rows)


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


# --------------------------------------------------------------------------------------------------------
# names that become paths


def test_slug_by_hand():
    assert slug("reward_mean") == "reward_mean" and slug("8") == "8" and slug("a-b.c") == "a-b.c"
    h = hashlib.sha1(HOSTILE.encode()).hexdigest()[:10]
    assert slug(HOSTILE) == f"x_.._.._.._.._PWNED_mean-{h}"
    assert slug("../etc") == "_etc-" + hashlib.sha1(b"../etc").hexdigest()[:10]
    assert slug(".hidden") == "hidden-" + hashlib.sha1(b".hidden").hexdigest()[:10]
    long = "m" * 500
    assert slug(long) == "m" * (SLUG_MAX - 11) + "-" + hashlib.sha1(long.encode()).hexdigest()[:10]
    # collision-safe: texts that clean to the same characters, and a text shaped like a hashed slug
    texts = ["a/b", "a_b", "a:b", "a b", "a\\b", f"a_b-{hashlib.sha1(b'a/b').hexdigest()[:10]}", "é", "", ".", ".."]
    slugs = [slug(t) for t in texts]
    assert len(set(slugs)) == len(texts), slugs
    assert all(SAFE_PART.match(s) and len(s) <= SLUG_MAX for s in slugs), slugs


def test_hostile_column_name_stays_in_report_figures(cfg, tmp_path, capsys):
    tree = tmp_path / "a" / "b" / "c" / "d" / "tree"
    run = _fake_run(tree, "0_run", cfg, 0, FINAL)
    _add_column(run, HOSTILE, 1.5)
    before = _files(tmp_path)
    assert main([f"path={tree}"]) == 0
    figure = f"curve_x_.._.._.._.._PWNED_mean-{hashlib.sha1(HOSTILE.encode()).hexdigest()[:10]}.png"
    new = _files(tmp_path) - before
    assert new == {
        f"a/b/c/d/tree/{name}"
        for name in (
            "report.md",
            "report.json",
            "marl_eval.json",
            "report_figures/curve_reward_mean.png",
            f"report_figures/{figure}",
            "report_figures/iqm_n8.png",
            "report_figures/profile_flocking_reward_mean_n8.png",
        )
    }, new
    assert not [p for p in tmp_path.rglob("PWNED_mean.png")]
    md = (tree / "report.md").read_text()
    assert f"![{HOSTILE}](report_figures/{figure})" in md
    assert "warning" not in capsys.readouterr().err


def test_output_links_out_of_the_output_directory_are_refused(cfg, tmp_path, capsys):
    tree = tmp_path / "tree"
    _fake_run(tree, "0_run", cfg, 0, FINAL)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tree / "report_figures").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(UnsafePath, match="outside the output directory"):
        build_report(tree)
    assert main([f"path={tree}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: refusing to write {tree / 'report_figures'}"), err
    assert list(elsewhere.iterdir()) == [] and not (tree / "report.md").exists()
    # an existing report.md that links out of the directory is not written through either
    (tree / "report_figures").unlink()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (tree / "report.md").symlink_to(victim)
    assert main([f"path={tree}"]) == 2
    assert victim.read_text() == "keep me" and not (tree / "report_figures").exists()


# --------------------------------------------------------------------------------------------------------
# sizes


def _sparse(path: Path, size: int, head: str = "") -> None:
    """A file of ``size`` bytes (``head``, then a hole: no disk used)."""
    with open(path, "w") as f:
        f.write(head)
        f.truncate(size)


def test_documented_limits():
    assert READ_LIMITS["metrics.csv"] == READ_LIMITS["timings.csv"] == 256 * 2**20
    assert READ_LIMITS["eval.json"] == 64 * 2**20 and DEFAULT_READ_LIMIT == 4 * 2**20


def test_files_over_the_limit_are_skipped_unread(cfg, tmp_path, capsys):
    tree = tmp_path / "tree"
    big = _fake_run(tree, "0_big", cfg, 0, FINAL)
    _fake_run(tree, "1_ok", cfg, 1, FINAL)
    header = (big / "metrics.csv").read_text()
    _sparse(big / "metrics.csv", 3 * 2**30, header)  # 3 GiB
    _sparse(big / "summary.json", 5 * 2**20, '{"command": "x"}')
    assert main([f"path={tree}"]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("warning")]
    assert lines == [
        "warning: skipped 0_big/metrics.csv: not read: 3.0 GiB (3221225472 bytes), over the report's 256.0 MiB "
        "limit for metrics.csv",
        "warning: skipped 0_big/summary.json: not read: 5.0 MiB (5242880 bytes), over the report's 4.0 MiB "
        "limit for summary.json",
    ], err
    data = json.loads((tree / "report.json").read_text())
    assert [e["file"] for e in data["skipped_files"]] == ["0_big/metrics.csv", "0_big/summary.json"]


# --------------------------------------------------------------------------------------------------------
# links


def test_links_out_of_the_tree_are_not_followed(cfg, tmp_path, capsys):
    tree = tmp_path / "tree"
    a = _fake_run(tree, "0_a", cfg, 0, FINAL)
    b = _fake_run(tree, "1_b", cfg, 1, FINAL)
    secret = tmp_path / "secret.json"
    secret.write_text(json.dumps({"command": "SECRET-TOKEN-123"}))
    (a / "summary.json").unlink()
    (a / "summary.json").symlink_to(secret)
    # a link inside the tree is read as usual
    (a / "timings.csv").write_text("iteration,wall_s,agent_steps_per_s\n1,2.5,10\n2,1.5,20\n")
    (b / "timings.csv").symlink_to(a / "timings.csv")
    assert main([f"path={tree}"]) == 0
    err = capsys.readouterr().err
    warned = [line for line in err.splitlines() if line.startswith("warning: skipped")]
    assert warned == [
        f"warning: skipped 0_a/summary.json: a link to {secret.resolve()}, outside the reported tree {tree}: "
        "not followed"
    ], err
    md = (tree / "report.md").read_text()
    assert "SECRET-TOKEN" not in md and "SECRET-TOKEN" not in (tree / "report.json").read_text()
    data = json.loads((tree / "report.json").read_text())
    assert data["groups"][0]["timings"]["wall_s"]["mean"] == pytest.approx(4.0)  # 2.5 + 1.5 in both runs
    assert data["groups"][0]["timings"]["wall_s"]["n"] == 2


# --------------------------------------------------------------------------------------------------------
# duplicate seeds


def test_duplicate_seeds_are_counted_once(cfg, tmp_path, capsys):
    tree = tmp_path / "tree"
    for i in range(7):  # seven copies of seed 0, final reward -1 .. -7
        _fake_run(tree, f"s0_copy{i}", cfg, 0, {"reward_mean": -1.0 - i, "collision_fraction": 0.0})
    _fake_run(tree, "s1", cfg, 1, {"reward_mean": -4.0, "collision_fraction": 0.0})
    assert main([f"path={tree}"]) == 0
    err = capsys.readouterr().err
    left = ", ".join(f"s0_copy{i}" for i in range(1, 7))
    assert [line for line in err.splitlines() if "seed" in line] == [
        f"warning: group flocking/dqn/ctde/flocking: seed 0 in 7 runs, counted once (kept s0_copy0; left out {left})"
    ], err
    md = (tree / "report.md").read_text()
    # scores -1 (s0_copy0) and -4 (s1): mean -2.5, std 1.5·√2 = 2.12132, 95% CI ± 12.706·1.5 = 19.059
    assert "| reward_mean | -2.5 ± 2.12132 | [-21.559, 16.559] | 2 |" in md
    assert "| flocking/dqn/ctde/flocking | 0, 1 | s0_copy0<br>s1 |" in md
    assert f"| flocking/dqn/ctde/flocking | 0 | s0_copy0 | {left.replace(', ', '<br>')} |" in md
    assert "counts each seed once, from the first of its runs by path (kept)" in md
    assert "2 finished run(s) in 1 group(s)" in md and "**6 run(s) repeat a seed of their group**" in md
    data = json.loads((tree / "report.json").read_text())
    assert data["duplicate_seeds"] == [
        {"group": "flocking/dqn/ctde/flocking", "seed": 0, "kept": "s0_copy0", "left_out": left.split(", ")}
    ]
    assert data["groups"][0]["seeds"] == [0, 1]
    assert data["groups"][0]["eval"]["8"]["reward_mean"]["n"] == 2
    marl = json.loads((tree / "marl_eval.json").read_text())
    assert sorted(marl["scarlib"]["flocking"]["dqn_ctde"]) == ["seed_0", "seed_1"]
    assert marl["scarlib"]["flocking"]["dqn_ctde"]["seed_0"]["absolute_metrics"]["reward_mean"] == [-1.0]
    assert marl_eval_layout_problems(marl) == []


def test_no_duplicates_no_section(cfg, tmp_path):
    _fake_run(tmp_path, "s0", cfg, 0, FINAL)
    _fake_run(tmp_path, "s1", cfg, 1, FINAL)
    data = build_report(tmp_path)
    assert data["duplicate_seeds"] == [] and data["groups"][0]["seeds"] == [0, 1]
    assert "Duplicate seeds" not in (tmp_path / "report.md").read_text()
    assert os.path.isfile(tmp_path / "report_figures" / "curve_reward_mean.png")
