"""Every failure of a training command ends with one line and ``failure.json``, and the run's record describes
the process that trained it: a dead collector worker, an unexpected error in a sweep job, two commands started at
once on one directory, a run killed before its first checkpoint, a size the machine cannot hold."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import psutil
import pytest
from _cli import BIN, TINY, assert_clean_error, default_signals, run_cli

pytestmark = pytest.mark.slow

BOOM = '''
from scarlib.tasks.flocking import Flocking


class Boom(Flocking):
    """Flocking whose reward raises an error no handler knows, after the first steps."""

    calls = 0

    def rewards(self, state, topo):
        Boom.calls += 1
        if Boom.calls > 3:
            raise LookupError("boom from a user's task")
        return super().rewards(state, topo)
'''


def _train(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [str(BIN / "scarlib-train"), *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "HYDRA_FULL_ERROR": "0", **(env or {})},
        preexec_fn=default_signals,
    )


def _wait_for(predicate, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def _rows(path: Path) -> int:
    return max(0, len(path.read_text().splitlines()) - 1) if path.is_file() else 0


def test_an_unexpected_error_in_every_sweep_job_is_recorded_and_listed(tmp_path):
    (tmp_path / "boomtask.py").write_text(BOOM)
    sweep = tmp_path / "sweep"
    r = subprocess.run(
        [
            str(BIN / "scarlib-train"),
            "-m",
            *TINY,
            "task._target_=boomtask.Boom",
            "seed=0,1",
            f"hydra.sweep.dir={sweep}",
            "hydra.sweep.subdir=${hydra.job.num}",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": str(tmp_path), "HYDRA_FULL_ERROR": "0"},
    )
    assert_clean_error(r, 1, "2 job(s) of the sweep failed", "LookupError: boom from a user's task")
    for job in ("0", "1"):
        failure = json.loads((sweep / job / "failure.json").read_text())
        assert failure["type"] == "LookupError" and failure["last_checkpoint"].startswith("no checkpoint")


def test_a_killed_collector_worker_ends_the_run_with_one_line_and_failure_json(tmp_path):
    run = tmp_path / "run"
    proc = _train(
        *TINY,
        "trainer.iterations=400",
        "trainer.num_envs=4",
        "trainer.frames_per_batch=40",
        "trainer.eval_every=0",
        "trainer.checkpoint_every=1",
        "trainer.collector_workers=2",
        f"hydra.run.dir={run}",
        cwd=tmp_path,
    )
    try:
        _wait_for(lambda: _rows(run / "metrics.csv") >= 2)
        workers = [c for c in psutil.Process(proc.pid).children() if "resource_tracker" not in " ".join(c.cmdline())]
        assert workers, "no collector worker process found"
        started = time.monotonic()
        workers[0].kill()
        _, stderr = proc.communicate(timeout=120)
        took = time.monotonic() - started
    finally:
        proc.kill()
    result = subprocess.CompletedProcess(proc.args, proc.returncode, "", stderr)
    assert_clean_error(result, 3, "a collector worker stopped during iteration", "checkpoint")
    failure = json.loads((run / "failure.json").read_text())
    assert failure["type"] == "CollectorError" and failure["last_checkpoint"].startswith("the last good checkpoint")
    assert took < 60, took


def test_two_commands_at_once_on_one_directory_leave_the_winners_record(tmp_path):
    for attempt in range(2):
        run = tmp_path / f"run{attempt}"
        procs = [
            _train(*TINY, "trainer.record_eval=false", f"seed={s}", f"hydra.run.dir={run}", cwd=tmp_path)
            for s in (11, 22)
        ]
        outs = [p.communicate(timeout=300) for p in procs]
        codes = sorted(p.returncode for p in procs)
        assert codes == [0, 2], (codes, [o[1][-2000:] for o in outs])
        refused = outs[[p.returncode for p in procs].index(2)][1]
        assert "is in use by" in refused or "already holds a run" in refused, refused
        winner = json.loads((run / "summary.json").read_text())["seed"]
        overrides = (run / ".hydra" / "overrides.yaml").read_text()
        assert f"seed={winner}" in overrides and (run / ".hydra" / "config.yaml").read_text().count(
            f"seed: {winner}"
        ), overrides


def test_a_run_killed_before_its_first_checkpoint_restarts_in_place(tmp_path):
    args = [*TINY, "trainer.record_eval=false", "trainer.iterations=6", "trainer.checkpoint_every=0"]
    reference = tmp_path / "reference"
    assert run_cli("scarlib-train", *args, f"hydra.run.dir={reference}", cwd=tmp_path).returncode == 0
    run = tmp_path / "run"
    proc = _train(*args, f"hydra.run.dir={run}", cwd=tmp_path)
    _wait_for(lambda: _rows(run / "metrics.csv") >= 1 or proc.poll() is not None)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    if (run / "summary.json").exists():
        pytest.skip("the run finished before it could be killed")
    again = run_cli("scarlib-train", *args, f"hydra.run.dir={run}", cwd=tmp_path)
    assert_clean_error(again, 2, "stopped before its first checkpoint", f"resume={run}")
    resumed = run_cli("scarlib-train", f"resume={run}", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert (run / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iteration"] == 6
    assert summary["command"] == json.loads((reference / "summary.json").read_text())["command"]


@pytest.mark.parametrize(
    "override,key",
    [("task.n_agents=100000000", "task.n_agents"), ("trainer.num_envs=20000000", "trainer.num_envs")],
)
def test_a_size_the_machine_cannot_hold_is_refused_before_any_work(tmp_path, override, key):
    run = tmp_path / "run"
    started = time.monotonic()
    r = run_cli("scarlib-train", *TINY, override, "trainer.frames_per_batch=20000000", f"hydra.run.dir={run}")
    assert_clean_error(r, 2, "needs about", key)
    assert time.monotonic() - started < 60 and not run.exists()


def test_federated_with_collector_workers_is_refused_at_load(tmp_path):
    run = tmp_path / "run"
    r = run_cli("scarlib-train", *TINY, "mode=federated", "trainer.collector_workers=2", f"hydra.run.dir={run}")
    assert_clean_error(r, 2, "mode=federated", "trainer.collector_workers")
    assert not run.exists()


def test_sigterm_during_set_up_ends_at_once(tmp_path):
    """A signal that comes while the run is still being built (a long set-up) stops it within seconds."""
    run = tmp_path / "run"
    proc = _train(*TINY, "task.n_agents=200000", "trainer.num_envs=2", f"hydra.run.dir={run}", cwd=tmp_path)
    try:
        _wait_for(lambda: (run / ".hydra").exists() or proc.poll() is not None)
        time.sleep(1.0)
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 143, stderr[-2000:]
    assert time.monotonic() - started < 20
    # stopped in set-up, not at the training loop's first stop point: the metrics files were never opened
    assert not (run / "metrics.csv").exists(), "the signal waited for the training loop"
