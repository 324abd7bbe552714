"""scarlib-eval never loses or mismatches a previous evaluation: every argument is checked before any work,
outputs replace the previous ones only when the whole evaluation succeeded; the heuristic baseline."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from scarlib.cli import evaluate_main as main
from scarlib.config.build import compose_config
from scarlib.evaluate import run as eval_run
from scarlib.evaluate.rollout import EvalError
from scarlib.evaluate.run import evaluate_run
from scarlib.logging.mcap_recorder import read_recording
from scarlib.tasks.flocking import Flocking
from scarlib.train.trainer import Trainer

FAST = ["experiment=tiny", "logger=[csv]", "progress=false", "algorithm.updates_per_iteration=2", "threads=1"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("safety") / "run"
    Trainer(compose_config(FAST), run, command="scarlib-train").run()
    return run


@pytest.fixture
def evaluated(trained, tmp_path) -> Path:
    """A copy of the trained run with one finished evaluation (N=8, 2 seeds, 3 steps)."""
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    evaluate_run(run, n_agents=[8], seeds=2, steps=3, baselines=False)
    return run


def snapshot(run: Path) -> dict[str, str]:
    """Every file of the evaluation outputs (eval/ and recordings/), by content, plus the run's top entries."""
    files = {
        str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
        for d in ("eval", "recordings")
        for p in sorted((run / d).rglob("*"))
        if p.is_file()
    }
    files["<entries>"] = ",".join(sorted(p.name for p in run.iterdir() if p.name != ".scarlib.lock"))
    return files


def assert_consistent(run: Path) -> None:
    """eval.json and the recordings it names describe the same evaluation."""
    ev = json.loads((run / "eval" / "eval.json").read_text())
    for n, rel in ev["recordings"].items():
        rec = read_recording(run / rel)
        assert rec.complete, rec.status
        assert rec.positions.shape[:3] == (ev["steps"] + 1, ev["seeds"], int(n))
        assert rec.metadata["command"] == ev["command"]


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (
            ["n_agents=[8,3]"],
            2,
            "n_agents=[8,3]: 3 is not valid for task=flocking with k=5 neighbours per agent "
            "(task.n_agents must be > k=5 (got 3)); allowed values: integers > 5",
        ),
        (["n_agents=[8,8]"], 2, "n_agents=[8,8] lists 8 more than once; allowed values: distinct positive integers"),
        (["n_agents=[8,0]"], 2, "n_agents=[8,0] is not valid; allowed values: a positive integer or a non-empty list"),
        (["n_agents=[]"], 2, "n_agents=[] is not valid; allowed values"),
        (["seeds=0"], 2, "seeds=0 is not valid; allowed range: [1, inf)"),
        (["steps=-1"], 2, "steps=-1 is not valid; allowed range: [1, inf)"),
        (["env_seed=-3"], 2, "env_seed=-3 is not valid; allowed range: [0, "),
        (["device=tpu"], 2, "device='tpu' is not valid; allowed values: cpu, cuda, cuda:<index>"),
        # refused by Hydra against the schema's types and keys (its own message, exit code 1)
        (["seeds=abc"], 1, "Value 'abc' of type 'str' could not be converted to Integer\n    full_key: seeds"),
        (["steps=2.5"], 1, "Value '2.5' of type 'float' could not be converted to Integer\n    full_key: steps"),
        (["record=maybe"], 1, "Value 'maybe' is not a valid bool (type str)\n    full_key: record"),
        (["sedes=2"], 1, "Key 'sedes' not in 'EvalConfig'"),
    ],
)
def test_bad_arguments_fail_first_and_change_nothing(evaluated, capsys, args, code, message):
    before = snapshot(evaluated)
    assert main([f"run_dir={evaluated}", "seeds=2", "steps=5", *args]) == code
    err = capsys.readouterr().err
    if code == 2:
        assert err.startswith(f"error: {message}"), err
        assert len(err.strip().splitlines()) == 1, err  # one line
    else:
        assert message in err and "Traceback" not in err, err
    assert snapshot(evaluated) == before
    assert_consistent(evaluated)


def test_failure_midway_keeps_previous_evaluation(evaluated, monkeypatch):
    before = snapshot(evaluated)
    real = eval_run.rollout
    calls = []

    def failing(policy, env, steps, recorder=None):
        calls.append(env.task.n_agents)
        if env.task.n_agents == 12:  # N=8 is done (its recording written), then N=12 fails
            raise RuntimeError("out of memory (simulated)")
        return real(policy, env, steps, recorder)

    monkeypatch.setattr(eval_run, "rollout", failing)
    with pytest.raises(RuntimeError, match="simulated"):
        evaluate_run(evaluated, n_agents=[8, 12], seeds=3, steps=5, baselines=False)
    assert calls == [8, 12]
    assert snapshot(evaluated) == before  # no new recording of N=8, no eval_n12.mcap, no temporary directory
    assert_consistent(evaluated)


def test_interrupt_midway_keeps_previous_evaluation(evaluated, monkeypatch):
    before = snapshot(evaluated)
    real = eval_run.rollout

    def interrupted(policy, env, steps, recorder=None):
        if recorder is not None and env.task.n_agents == 12:
            real(policy, env, 2, None)
            recorder.add_step(0, env.state.positions)
            raise KeyboardInterrupt
        return real(policy, env, steps, recorder)

    monkeypatch.setattr(eval_run, "rollout", interrupted)
    assert main([f"run_dir={evaluated}", "n_agents=[8,12]", "seeds=2", "steps=4", "baselines=false"]) == 130
    assert snapshot(evaluated) == before
    assert_consistent(evaluated)


def test_success_replaces_everything_at_once(evaluated):
    stale = evaluated / ".eval-tmp-1-other"  # another (or a killed) evaluation's: not ours to remove
    stale.mkdir()
    (stale / "keep").write_text("x")
    evaluate_run(evaluated, n_agents=[8, 12], seeds=3, steps=4, baselines=False)
    ev = json.loads((evaluated / "eval" / "eval.json").read_text())
    assert ev["steps"] == 4 and set(ev["summary"]) == {"8", "12"}
    assert_consistent(evaluated)
    assert (stale / "keep").read_text() == "x"
    assert sorted(p.name for p in evaluated.glob(".eval-tmp-*")) == [stale.name]


def test_commit_failure_rolls_back(evaluated, monkeypatch):
    before = snapshot(evaluated)
    real_rename = eval_run.os.rename

    def rename(src, dst):
        if Path(dst) == evaluated / "eval" and Path(src).parent.name.startswith(".eval-tmp-"):
            raise OSError(28, "No space left on device")  # the last move of the commit: the new eval/
        return real_rename(src, dst)

    monkeypatch.setattr(eval_run.os, "rename", rename)
    with pytest.raises(OSError, match="No space"):
        evaluate_run(evaluated, n_agents=[8], seeds=2, steps=5, baselines=False)
    assert snapshot(evaluated) == before
    assert_consistent(evaluated)


def test_commit_that_cannot_be_undone_deletes_nothing(evaluated, monkeypatch):
    real_rename = eval_run.os.rename
    previous_eval = (evaluated / "eval" / "eval.json").read_text()

    def rename(src, dst):
        if Path(dst) == evaluated / "eval":
            raise OSError(5, "Input/output error")  # neither the new nor the previous eval/ can go back
        return real_rename(src, dst)

    monkeypatch.setattr(eval_run.os, "rename", rename)
    with pytest.raises(eval_run.EvalCommitError, match="nothing was deleted: move back by hand"):
        evaluate_run(evaluated, n_agents=[8], seeds=2, steps=5, baselines=False)
    [kept] = evaluated.glob(".eval-tmp-*/previous/eval/eval.json")
    assert kept.read_text() == previous_eval


EAST = 2  # MOVES[2] == (1, 0)


def _east(self, observation: torch.Tensor) -> torch.Tensor:
    """Everyone moves east.

    A translation of the whole swarm: every pairwise distance, hence every metric, stays at its spawn value.
    """
    return torch.full(observation.shape[:2], EAST, dtype=torch.long)


def test_heuristic_baseline(trained, tmp_path, monkeypatch):
    monkeypatch.setattr(Flocking, "heuristic_actions", _east, raising=False)
    labels: list[str] = []
    from scarlib.report import plots

    real_finish = plots._finish

    def finish(fig, ax, path, *args, **kwargs):
        labels.extend(line.get_label() for line in ax.get_lines())
        return real_finish(fig, ax, path, *args, **kwargs)

    monkeypatch.setattr(plots, "_finish", finish)
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    evaluate_run(run, n_agents=[8, 12], seeds=3, steps=6, record=False)
    ev = json.loads((run / "eval" / "eval.json").read_text())
    heuristic = ev["baselines"]["heuristic"]
    assert heuristic["description"] == "Everyone moves east."
    for n in ("8", "12"):
        spawn = [r["series"] for r in ev["results"] if r["n_agents"] == int(n)]
        for metric in ("nn_dist_mean", "nn_dist_min", "min_pair_distance"):
            # same layouts as the policy (row 0), then unchanged by the translation
            s0 = np.mean([s[metric][0] for s in spawn])
            got = heuristic["mean_series"][n][metric]["mean"]
            assert got == pytest.approx([s0] * 7, rel=1e-5), metric
        assert heuristic["summary"][n]["nn_dist_mean"]["mean"] == pytest.approx(
            np.mean([s["nn_dist_mean"][0] for s in spawn]), rel=1e-5
        )
    assert labels.count("heuristic: mean $d_i$") == 2 and labels.count("heuristic: min $d_i$") == 2


def test_no_heuristic_is_a_note(trained, tmp_path, monkeypatch):
    monkeypatch.setattr(Flocking, "heuristic_actions", lambda self, observation: None, raising=False)
    ev = evaluate_run(trained, n_agents=[8], seeds=2, steps=2, record=False, write=False)
    assert set(ev["baselines"]) == {"random", "stand_still"}
    assert any(note.startswith("no heuristic baseline: task=flocking") for note in ev["notes"])


def test_bad_heuristic_fails_before_any_work(evaluated, monkeypatch):
    monkeypatch.setattr(Flocking, "heuristic_actions", lambda self, obs: torch.zeros(obs.shape[:2]), raising=False)
    before = snapshot(evaluated)
    with pytest.raises(EvalError, match="heuristic_actions returned dtype torch.float32; expected integer"):
        evaluate_run(evaluated, n_agents=[8], seeds=2, steps=2)
    assert snapshot(evaluated) == before


def test_a_live_client_limit_below_one_is_refused_before_any_work(tmp_path):
    with pytest.raises(EvalError, match=r"live_max_clients=0 is not valid; allowed range: \[1, inf\)"):
        evaluate_run(tmp_path / "no-such-run", live=True, live_max_clients=0)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c["task"].update(swarm_mood=1.0), "task: unknown swarm_mood"),
        (lambda c: c["algorithm"].pop("gamma"), "algorithm: missing gamma"),
    ],
)
def test_a_run_saved_by_another_version_is_refused_in_one_line_naming_the_keys(
    evaluated, capsys, monkeypatch, edit, message
):
    """A checkpoint whose config holds a key this version's task does not take, or lacks one its algorithm needs
    (what another version of scarlib writes), is refused by the constructors' signatures before anything is built,
    naming both commits; the evaluation outputs stay as they were."""
    from scarlib.evaluate import args as eval_args

    last = evaluated / "checkpoints" / "last.pt"
    state = torch.load(last, weights_only=False)
    edit(state["config"])
    torch.save(state, last)
    (evaluated / "summary.json").write_text(json.dumps({"git_commit": "0123456789abcdef"}))
    monkeypatch.setattr(eval_args, "git_commit", lambda: "fedcba9876543210")
    before = snapshot(evaluated)
    assert main([f"run_dir={evaluated}", "seeds=2", "steps=3"]) == 3  # a checkpoint error's exit code
    err = capsys.readouterr().err
    assert message in err and "trained by scarlib at commit 0123456789ab; this is fedcba987654" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert snapshot(evaluated) == before
