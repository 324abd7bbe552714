"""scarlib-eval's resilience benchmark: the re-convergence time on hand-built metric series, the option errors,
and eval.json under a kill (its series and recording against the alive masks)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scarlib.config.build import compose_config
from scarlib.evaluate.resilience import check_perturbation, resilience, summarize_resilience
from scarlib.evaluate.rollout import EvalError
from scarlib.evaluate.run import evaluate_run
from scarlib.logging.mcap_recorder import read_recording
from scarlib.train.trainer import Trainer

FAST = ["experiment=tiny", "logger=[csv]", "progress=false", "algorithm.updates_per_iteration=2", "threads=1"]


# -- re-convergence on hand-built series -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "series, reference, step, back, quality",
    [
        ([1.0, 1.0, 1.0, 2.0, 1.5, 1.05, 0.95, 1.0], [1.0] * 8, 3, 2, 1.0),  # out for 2 rows, then within 10%
        ([1.0, 1.0, 1.0, 1.05, 1.0], [1.0] * 5, 3, 0, 1.0),  # never left the band
        ([1.0, 1.0, 2.0, 1.0, 2.0, 1.0], [1.0] * 6, 2, 3, 1.0),  # back, out again, back: from the last return on
        ([1.0, 1.0, 2.0, 1.5, 1.2], [1.0] * 5, 2, None, 1.2),  # never back within 10%
        # a swarm still converging: the reference keeps falling, and the perturbed one follows it down
        ([4.0, 3.0, 4.5, 2.4, 1.6, 1.05], [4.0, 3.0, 2.5, 2.0, 1.5, 1.0], 2, 2, 1.05),
        ([4.0, 3.0, 4.5, 2.4, 1.6, 1.2], [4.0, 3.0, 2.5, 2.0, 1.5, 1.0], 2, None, 1.2),  # 20% off at the end
    ],
)
def test_reconvergence_time_on_hand_built_series(series, reference, step, back, quality):
    out = resilience(np.array(series), np.array(reference), step)
    assert out["reconvergence_steps"] == back
    assert out["quality_after"] == pytest.approx(quality)


def test_the_before_level_averages_at_most_five_rows():
    series = np.array([9.0, 1, 1, 1, 1, 1, 3, 1])  # row 0 is outside the window of step 6
    out = resilience(series, np.ones(8), 6)
    assert out["before"] == 1.0 and out["reconvergence_steps"] == 1
    with pytest.raises(ValueError, match="differ in length"):
        resilience(series, np.ones(7), 6)


def test_summary_over_seeds():
    flat = np.ones(4)
    entries = [resilience(np.array(s), flat, 2) for s in ([1.0, 1, 2, 1], [1.0, 1, 2, 2], [1.0, 1, 1, 1])]
    out = summarize_resilience(entries)
    assert out["reconverged"] == 2 and out["n_seeds"] == 3
    assert out["reconvergence_steps"]["mean"] == 0.5  # 1 and 0
    assert out["quality_after"]["mean"] == pytest.approx((1 + 2 + 1) / 3)


# -- option errors -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "options, words",
    [
        ({"kill_fraction": 0.2}, ["kill_fraction=0.2 needs kill_step"]),
        ({"kill_step": 5}, ["kill_step=5 perturbs nothing"]),
        ({"add_agents": 3}, ["add_agents=3 needs add_step"]),
        ({"add_step": 3}, ["add_step=3 adds nobody"]),
        ({"kill_fraction": 0.2, "kill_step": 5, "add_agents": 2, "add_step": 5}, ["add_step must be > kill_step=5"]),
        ({"kill_fraction": 0.2, "kill_step": 50}, ["kill_step=50 is after the episode's end", "1..steps=20"]),
    ],
)
def test_perturbations_that_cannot_run_are_refused_in_one_line(options, words):
    with pytest.raises(EvalError) as err:
        check_perturbation(options, steps=20, n_agents=[8])
    assert all(w in str(err.value) for w in words) and "\n" not in str(err.value)


def test_adding_more_agents_than_slots_is_refused():
    with pytest.raises(EvalError, match=r"add_agents=8.*< min\(n_agents\)=8"):
        check_perturbation({"add_agents": 8, "add_step": 3}, steps=20, n_agents=[8, 12])


@pytest.mark.parametrize(
    "options, words",
    [
        ({"kill_fraction": 1.0}, ["kill_fraction=1.0", "[0, 1)"]),
        ({"message_loss": -0.5}, ["message_loss", "[0, 1)"]),
        ({"clock_jitter": -1}, ["clock_jitter", "[0, inf)"]),
        ({"kill_fraction": 0.2, "kill_step": None}, ["needs kill_step"]),
    ],
)
def test_evaluate_run_checks_the_options_before_loading(tmp_path, options, words):
    with pytest.raises(EvalError) as err:
        evaluate_run(tmp_path / "nothing-here", steps=20, **options)
    assert all(w in str(err.value) for w in words), str(err.value)


# -- eval.json under a kill ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("res") / "run"
    Trainer(compose_config(FAST), run, command="scarlib-train").run()
    return run


def test_eval_json_reports_reconvergence_per_n_and_seed(run_dir):
    reference = evaluate_run(run_dir, n_agents=[8, 12], seeds=2, steps=12, baselines=False, write=False)
    out = evaluate_run(run_dir, n_agents=[8, 12], seeds=2, steps=12, kill_fraction=0.25, kill_step=6, baselines=False)

    def key(entry):
        return entry["n_agents"], entry["seed"]

    saved = json.loads((run_dir / "eval" / "eval.json").read_text())
    assert saved["perturbation"] == {
        "kill_fraction": 0.25,
        "kill_step": 6,
        "step": 6,
        "main_metric": "nn_dist_mean",
        "reference": "the same policy and layouts without the kill / arrival",
    }
    assert "kill_fraction=0.25 kill_step=6" in saved["command"]
    assert "alive_fraction" in saved["metrics"]
    for entry in out["results"]:
        alive = np.array(entry["series"]["alive_fraction"])
        n = entry["n_agents"]
        assert np.all(alive[:6] == 1.0) and np.allclose(alive[6:], (n - round(0.25 * n)) / n)
        same = reference["results"][[(e["n_agents"], e["seed"]) for e in reference["results"]].index(key(entry))]
        ref = resilience(np.array(entry["series"]["nn_dist_mean"]), np.array(same["series"]["nn_dist_mean"]), 6)
        assert entry["resilience"] == {"metric": "nn_dist_mean", "step": 6, **ref}
        # until the kill the perturbed episode is the unperturbed one (flocking's moves draw nothing)
        assert entry["series"]["nn_dist_mean"][:6] == pytest.approx(same["series"]["nn_dist_mean"][:6])
    for n in ("8", "12"):
        assert saved["summary"][n]["resilience"]["n_seeds"] == 2
    rec = read_recording(run_dir / "recordings" / "eval_n8.mcap")
    assert rec.alive is not None and rec.alive.shape == (13, 2, 8)
    assert rec.alive[:6].all() and (rec.alive[6:].sum(-1) == 6).all()


def test_without_perturbation_eval_json_is_as_before(run_dir):
    out = evaluate_run(run_dir, n_agents=[8], seeds=2, steps=4, baselines=False, write=False)
    assert "perturbation" not in out and "resilience" not in out["results"][0]
    assert "alive_fraction" not in out["metrics"]


def test_the_training_runs_churn_does_not_carry_into_the_evaluation_world(tmp_path):
    run = tmp_path / "churned"
    Trainer(compose_config([*FAST, "task.fail_at_step=3", "task.fail_fraction=0.5"]), run, command="x").run()
    plain = evaluate_run(run, n_agents=[8], seeds=2, steps=6, baselines=False, write=False)
    assert "alive_fraction" not in plain["metrics"]  # a closed world: nobody died at step 3
    killed = evaluate_run(run, n_agents=[8], seeds=2, steps=6, kill_fraction=0.25, kill_step=4, baselines=False)
    alive = np.array(killed["results"][0]["series"]["alive_fraction"])
    assert np.all(alive[:4] == 1.0) and np.allclose(alive[4:], 6 / 8)  # only the option's kill, not training's


def test_a_run_whose_saved_config_lacks_a_key_of_this_version_is_refused_in_one_line(run_dir, tmp_path):
    import shutil

    import torch

    from scarlib.runs.checkpoint import CheckpointError

    old = tmp_path / "old"
    shutil.copytree(run_dir, old)
    ckpt = old / "checkpoints" / "last.pt"
    state = torch.load(ckpt, weights_only=False)
    del state["config"]["task"]["contact_penalty"]  # as a run trained before the key existed
    torch.save(state, ckpt)
    summary = json.loads((old / "summary.json").read_text())
    (old / "summary.json").write_text(json.dumps({**summary, "git_commit": "0123456789abcdef"}))
    with pytest.raises(CheckpointError) as err:
        evaluate_run(old, n_agents=[8], seeds=1, steps=2, baselines=False, write=False)
    msg = str(err.value)
    assert "commit 0123456789ab" in msg and "contact_penalty" in msg and "\n" not in msg, msg
