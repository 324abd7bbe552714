"""scarlib-report's resilience section: from eval.json's re-convergence figures (scarlib-eval kill_fraction /
message_loss ...), per run and N, then per group over training seeds; checked on run trees written here (no
training) against values worked out by hand from the rules of scarlib.report.resilience."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest
from omegaconf import OmegaConf
from test_report_stats import _fake_run

from scarlib.config.build import compose_config
from scarlib.report.write import build_report

# the groups' labels name the keys that vary (sorted)
PLAIN = "observation.message_loss=0.0 task.fail_at_step=None task.fail_fraction=0.0"
CHURN = "observation.message_loss=0.0 task.fail_at_step=5 task.fail_fraction=0.2"
LOSSY = "observation.message_loss=0.2 task.fail_at_step=None task.fail_fraction=0.0"
FINAL = {"reward_mean": -1.0, "collision_fraction": 0.0}
KILL = {"kill_fraction": 0.2, "kill_step": 50, "step": 50, "main_metric": "nn_dist_mean"}
LOSS = {"message_loss": 0.2, "step": None, "main_metric": "nn_dist_mean"}

# (reconvergence_steps, quality_after, final nn_dist_mean) per evaluation layout, per N
LAYOUTS = {
    ("plain", 0): {8: [(4, 1.0, 1.0), (None, 1.5, 1.5), (6, 1.1, 1.2)], 16: [(10, 1.0, 2.0), (20, 1.2, 3.0)]},
    ("plain", 1): {8: [(2, 0.9, 0.9), (4, 1.0, 1.1), (0, 1.0, 1.0)], 16: [(None, 2.0, 4.0), (None, 3.0, 6.0)]},
    ("churn", 0): {8: [(1, 1.0, 1.0), (1, 1.0, 1.0), (1, 1.0, 1.0)]},
    ("churn", 1): {8: [(3, 1.0, 1.0), (5, 1.04, 1.02), (None, 1.2, 1.3)]},
}


def _eval_json(perturbation: dict[str, Any] | None, layouts: dict[int, list[tuple]]) -> dict[str, Any]:
    results, summary = [], {}
    for n, rows in layouts.items():
        for s, (steps, quality, final) in enumerate(rows):
            entry: dict[str, Any] = {"n_agents": n, "seed": s, "nn_dist_mean": final}
            if perturbation is not None and perturbation["step"] is not None:
                entry["resilience"] = {
                    "metric": "nn_dist_mean",
                    "step": 50,
                    "before": final / quality,
                    "reconvergence_steps": steps,
                    "quality_after": quality,
                }
            results.append(entry)
        summary[str(n)] = {"nn_dist_mean": {"mean": sum(r[2] for r in rows) / len(rows), "std": 0.0}}
    ev: dict[str, Any] = {"task": "flocking", "results": results, "summary": summary}
    if perturbation is not None:
        ev["perturbation"] = perturbation
    return ev


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("resilience")
    base = compose_config(["experiment=tiny", "algorithm=dqn"])
    churn = copy.deepcopy(base)
    OmegaConf.update(churn, "task.fail_at_step", 5)
    OmegaConf.update(churn, "task.fail_fraction", 0.2)
    lossy = copy.deepcopy(base)
    OmegaConf.update(lossy, "observation.message_loss", 0.2)
    for (kind, seed), layouts in LAYOUTS.items():
        cfg = base if kind == "plain" else churn
        _fake_run(root, f"{kind}_seed{seed}", cfg, seed, FINAL, eval_json=_eval_json(KILL, layouts))
    _fake_run(
        root, "lossy_seed0", lossy, 0, FINAL, eval_json=_eval_json(LOSS, {8: [(None, None, 1.0), (None, None, 2.0)]})
    )
    # evaluated with no perturbation: not in the section
    _fake_run(root, "lossy_seed1", lossy, 1, FINAL, eval_json=_eval_json(None, {8: [(None, None, 1.0)]}))
    return root


def _row(md: str, start: str) -> list[str]:
    line = next(x for x in md.splitlines() if x.startswith(start))
    return [c.strip() for c in line.strip("|").split("|")]


def test_resilience_numbers_by_hand(tree):
    data = build_report(tree)
    res = data["resilience"]
    by_run = {(r["run"], r["n_agents"]): r for r in res["runs"]}
    # plain seed 0, N=8: 2 of 3 layouts back, in 4 and 6 steps; quality (1 + 1.5 + 1.1)/3; final (1 + 1.5 + 1.2)/3
    r = by_run[("plain_seed0", "8")]
    assert (r["layouts"], r["reconverged"], r["seed"]) == (3, 2, 0)
    assert r["reconvergence_steps"] == pytest.approx(5.0)
    assert r["quality_after"] == pytest.approx(1.2)
    assert r["final"] == pytest.approx(3.7 / 3)
    assert r["perturbation"] == "kill_fraction=0.2 kill_step=50" and r["metric"] == "nn_dist_mean"
    # plain seed 1, N=16: none back
    r = by_run[("plain_seed1", "16")]
    assert (r["reconverged"], r["reconvergence_steps"], r["quality_after"]) == (0, None, pytest.approx(2.5))
    # the loss-only run: no re-convergence (no step), its final metric only
    r = by_run[("lossy_seed0", "8")]
    assert (r["perturbation"], r["reconverged"], r["reconvergence_steps"], r["quality_after"]) == (
        "message_loss=0.2",
        None,
        None,
        None,
    )
    assert r["final"] == pytest.approx(1.5)
    assert not any(r["run"] == "lossy_seed1" for r in res["runs"])
    # per group over training seeds
    assert [(g["group"].split(" ", 1)[1], g["perturbation"], g["n_agents"]) for g in res["groups"]] == [
        (CHURN, "kill_fraction=0.2 kill_step=50", "8"),
        (LOSSY, "message_loss=0.2", "8"),
        (PLAIN, "kill_fraction=0.2 kill_step=50", "8"),
        (PLAIN, "kill_fraction=0.2 kill_step=50", "16"),
    ]
    plain8, plain16 = res["groups"][2:]
    lossy8 = res["groups"][1]
    assert lossy8["seeds"] == [0] and lossy8["reconvergence_steps"]["n"] == 0 and lossy8["final"]["mean"] == 1.5
    assert plain8["seeds"] == [0, 1]
    assert plain8["reconverged_share"]["mean"] == pytest.approx((2 / 3 + 1) / 2)
    assert plain8["reconverged_share"]["std"] == pytest.approx((1 / 3) / 2**0.5)
    assert plain8["reconvergence_steps"]["mean"] == pytest.approx(3.5)  # (5 + 2) / 2
    assert plain8["reconvergence_steps"]["std"] == pytest.approx(3 / 2**0.5)
    assert plain8["quality_after"]["mean"] == pytest.approx((1.2 + (0.9 + 1 + 1) / 3) / 2)
    assert plain16["reconvergence_steps"]["n"] == 1 and plain16["reconvergence_steps"]["mean"] == pytest.approx(15)
    assert plain16["reconverged_share"]["mean"] == pytest.approx(0.5)
    churn8 = res["groups"][0]
    assert churn8["reconvergence_steps"]["mean"] == pytest.approx((1 + 4) / 2)
    assert churn8["final"]["mean"] == pytest.approx((1.0 + (1 + 1.02 + 1.3) / 3) / 2)


def test_resilience_section_and_figures(tree):
    build_report(tree)
    md = (tree / "report.md").read_text()
    assert "## Resilience (re-convergence after the evaluation's perturbation)" in md
    plain = _row(md, f"| flocking/dqn/ctde/flocking {PLAIN} | kill_fraction=0.2 kill_step=50 | 8 |")
    assert plain[1:5] == ["kill_fraction=0.2 kill_step=50", "8", "nn_dist_mean", "0, 1"]
    assert plain[6] == "3.5 ± 2.12132 (n=2)"
    seed0 = _row(md, f"| flocking/dqn/ctde/flocking {PLAIN} | plain_seed0 |")
    assert seed0[3:] == ["kill_fraction=0.2 kill_step=50", "8", "2/3", "5", "1.2", "1.23333"]
    for n in ("8", "16"):
        assert f"![resilience at N = {n}](report_figures/resilience_n{n}.png)" in md
        assert (tree / "report_figures" / f"resilience_n{n}.png").stat().st_size > 1000
    on_disk = json.loads((tree / "report.json").read_text())
    assert on_disk["resilience"]["runs"][0]["run"] == "churn_seed0"


def test_no_perturbation_no_section(tmp_path):
    base = compose_config(["experiment=tiny", "algorithm=dqn"])
    _fake_run(tmp_path, "run", base, 0, FINAL, eval_json=_eval_json(None, {8: [(None, None, 1.0)]}))
    data = build_report(tmp_path)
    assert data["resilience"] == {"runs": [], "groups": []}
    assert "## Resilience" not in (tmp_path / "report.md").read_text()
    assert not list((tmp_path / "report_figures").glob("resilience_*"))


@pytest.mark.parametrize("bad", [{"reconvergence_steps": "soon"}, {"reconvergence_steps": -1}, [1, 2]])
def test_a_malformed_resilience_entry_skips_the_file(tmp_path, bad):
    base = compose_config(["experiment=tiny", "algorithm=dqn"])
    ev = _eval_json(KILL, {8: [(1, 1.0, 1.0)]})
    ev["results"][0]["resilience"] = bad
    _fake_run(tmp_path, "run", base, 0, FINAL, eval_json=ev)
    data = build_report(tmp_path)
    assert data["resilience"]["runs"] == []
    (skipped,) = data["skipped_files"]
    assert skipped["file"] == "run/eval/eval.json"
    assert "results entry (n_agents=8, seed=0): 'resilience' is not an object" in skipped["reason"]
