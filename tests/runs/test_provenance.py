"""What summary.json says of the code that trained a run: the commit as the run started, and uncommitted edits."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from scarlib.config.build import compose_config
from scarlib.runs.provenance import git_commit, git_modified
from scarlib.train import trainer as trainer_module


def _git(repo: Path, *args: str) -> str:
    who = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}
    env = {**os.environ, **who}  # keep PATH and HOME: only the committer is the test's
    done = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, check=True, env=env)
    return done.stdout.strip()


def test_commit_and_modified_state_of_a_checkout(tmp_path, monkeypatch):
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))  # "plain" stays outside any checkout above it
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    _git(repo, "add", "a.py")
    _git(repo, "commit", "-qm", "one")
    assert git_commit(repo) == _git(repo, "rev-parse", "HEAD")
    assert git_modified(repo) is False
    (repo / "notes.txt").write_text("untracked files are not the code\n")
    assert git_modified(repo) is False
    (repo / "a.py").write_text("x = 2\n")
    assert git_modified(repo) is True
    plain = tmp_path / "plain"
    plain.mkdir()
    assert (git_commit(plain), git_modified(plain)) == ("unknown", None)


def test_summary_records_the_commit_the_run_started_from_not_the_one_it_ended_at(tmp_path, monkeypatch):
    heads = iter(["a" * 40, "b" * 40])
    monkeypatch.setattr(trainer_module, "git_commit", lambda: next(heads))
    monkeypatch.setattr(trainer_module, "git_modified", lambda: True)
    cfg = compose_config(["experiment=tiny", "logger=[csv]", "progress=false", "threads=1", "trainer.iterations=1"])
    cfg.trainer.eval_every = 0
    run = trainer_module.Trainer(cfg, tmp_path / "run")
    assert next(heads) == "b" * 40  # a commit made while it trains is not asked for again
    summary = run.run()
    assert (summary["git_commit"], summary["git_modified"]) == ("a" * 40, True)
